"""A session's scene nodes: the viser sink of `frame_drawables`, the camera and the picking."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from core.policy import collision_name
from core.prediction import FramePrediction
from core.scene import Scene
from core.sim import Run
from spn_viz import look
from spn_viz.debugger.common import MAX_LABELS, OFF, SDV
from spn_viz.debugger.drawables import (
    LABEL_Z,
    frame_drawables,
    plan_layers,
    prediction_segments,
)
from spn_viz.debugger.geometry import measure_segments, polyline_segments
from spn_viz.debugger.state import State, ViewOptions
from spn_viz.display import line_rgb

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session

MEASURE_Z = 2.6  # a measurement's height: above every box and label anchor


def unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) faces of a unit cube centred at the origin."""
    v = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float32
    )
    f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        np.uint32,
    )  # fmt: skip
    return v, f


class Renderer:
    """A session's scene nodes, all batched, drawn relative to the scene's first SDV position
    (`origin`): world -> scene is `xy - origin`, and every placement (the gizmo included)
    goes through `to_scene` / `to_world`."""

    def __init__(self, session: Session):
        self.s = session
        sc = session.client.scene
        sc.set_up_direction("+z")
        # Boxes show the colours they are given, as lines do. viser's default lighting (an
        # environment map and directional lights on three.js's standard material) washed
        # every box top towards white: vehicle blue (70, 110, 170) showed (214, 226, 238),
        # grey (70, 70, 80) (208, 209, 218), measured in Chromium. Under ambient light of
        # intensity pi alone, a standard material's colour c shows as an unlit line's does
        # (Lambert's 1/pi cancelled), so `line_rgb` inverts the tone curve for boxes too
        # (tests/test_ui_why.py reads the pixels).
        sc.configure_environment_map(None)
        sc.configure_default_lights(enabled=False, cast_shadow=False)
        sc.add_light_ambient("/ambient", intensity=float(np.pi))
        self.origin = np.zeros(2)
        e3, e2 = np.zeros((0, 2, 3), np.float32), np.zeros((0, 3), np.float32)

        def lines(name, thickness):
            # Every line node is created with a per-vertex colour array (empty here), never
            # with one colour: viser's client (Line.tsx) builds a line's LineMaterial once,
            # and one created with a single colour compiles its shader without vertex
            # colours; per-vertex colours given later flip `material.vertexColors` without
            # `needsUpdate`, so three.js keeps the old program and the line draws in its
            # base colour, white (tests/test_ui.py reads the pixels).
            return sc.add_line_segments(
                name, e3, np.zeros((0, 2, 3), np.uint8), thickness=thickness,
                thickness_units="screen",
            )  # fmt: skip

        self.map_node = lines("/map", 1.5)
        self.lights = lines("/lights", 7.0)
        self.predictions = lines("/predictions", 1.5)
        self.plans = lines("/plans", 3.0)
        self.selected_under = lines("/plan_selected_under", 10.0)
        self.selected = lines("/plan_selected", 5.0)
        # collision rings, the inspector's outlines and the heading cues: one node
        self.overlays = lines("/overlays", 2.5)
        self.measure = lines("/measure", 3.0)  # Measure: the points clicked, the line between
        self.measure_label = sc.add_label("/measure_label", "", visible=False)
        # first collisions: a red dot where the two boxes meet
        self.hit_points = sc.add_point_cloud(
            "/collision_points",
            e2,
            e2.astype(np.uint8),
            point_size=0.3,
            point_shape="circle",
            precision="float32",
        )
        self.dots = sc.add_point_cloud(
            "/plan_dots",
            e2,
            e2.astype(np.uint8),
            point_size=0.45,
            point_shape="circle",
            precision="float32",
        )
        v, f = unit_box()
        self.boxes = sc.add_batched_meshes_simple(
            "/boxes", v, f,
            batched_wxyzs=np.zeros((0, 4), np.float32),
            batched_positions=e2, batched_scales=e2,
            batched_colors=np.zeros((0, 3), np.uint8),
            batched_opacities=np.zeros(0, np.float32),
            lod="off", cast_shadow=False, receive_shadow=False,
        )  # fmt: skip
        self.boxes.on_click(self._clicked)
        self.labels = [
            sc.add_label(f"/labels/{i}", "", visible=False, font_screen_scale=0.8)
            for i in range(MAX_LABELS)
        ]
        self.gizmo = None
        self._sent: dict[int, dict[str, np.ndarray]] = {}
        self._label_state: dict[int, tuple] = {}
        self._lights = (np.zeros((0, 2, 2)), np.zeros(0, np.int64))
        self._agent_boxes = np.zeros((0, 5))
        self._agent_ids = np.zeros(0, np.int64)

    def forget(self) -> None:
        """Drop the copies of what was last sent (the tab is closed)."""
        self._sent.clear()
        self._label_state.clear()
        self._agent_boxes, self._agent_ids = np.zeros((0, 5)), np.zeros(0, np.int64)

    def show_measure(self, points_world: np.ndarray, text: str = "") -> None:
        """Draw a measurement: its points (K, 2) world metres, K <= 2 (none: cleared), and
        `text` beside the line's middle."""
        pts = self.to_scene(np.asarray(points_world, np.float64).reshape(-1, 2))
        seg = measure_segments(pts, MEASURE_Z)
        rgb = line_rgb(np.array(look.ROLE_RGB["measure"], np.uint8))
        with self.s.client.atomic():  # colours first: the points then take them
            self.measure.colors = np.broadcast_to(rgb, (*seg.shape[:2], 3)).copy()
            self.measure.points = seg
            self.measure_label.visible = bool(text)
            if text:
                mid = pts.mean(0)
                self.measure_label.text = text
                self.measure_label.position = (float(mid[0]), float(mid[1]), MEASURE_Z)

    def to_scene(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, np.float64) - self.origin

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, np.float64) + self.origin

    def draw_map(self, scene: Scene) -> None:
        self.origin = scene.sdv.xy[0, 0].copy()
        self._lights = look.light_geometry(scene)
        polys, cols = look.map_polylines(scene)
        seg, owner = polyline_segments([self.to_scene(p) for p in polys], 0.0)
        with self.s.client.atomic():  # colours first: the points then take them
            self.map_node.points = seg
            self.map_node.colors = (
                line_rgb(cols)[owner][:, None].repeat(2, 1)
                if len(seg)
                else np.zeros((0, 2, 3), np.uint8)
            )

    # -- per frame --

    def render(self, st: State, pred: FramePrediction, view: ViewOptions, follow: bool):
        """Draw what `frame_drawables` says the frame shows; only what changed is sent."""
        d = frame_drawables(
            st, pred, view, self.origin, self._lights, line_rgb, self.s.shared.drawables
        )
        self._agent_boxes, self._agent_ids = d.agent_boxes, d.agent_ids
        layers = (
            (self.plans, d.plans),
            (self.selected_under, d.selected_under),
            (self.selected, d.selected),
            (self.predictions, d.predictions),
            (self.lights, d.lights),
            (self.overlays, d.overlays),
        )
        with self.s.client.atomic():
            send, f32, u8 = self._send, np.float32, np.uint8
            send(
                self.boxes,
                batched_positions=(d.box_positions, f32), batched_scales=(d.box_scales, f32),
                batched_wxyzs=(d.box_wxyzs, f32), batched_colors=(line_rgb(d.box_rgb), u8),
                batched_opacities=(d.box_opacity, f32),
            )  # fmt: skip
            for node, layer in layers:
                send(node, colors=(layer.colors, u8), points=(layer.points, f32))
            send(self.dots, colors=(d.dot_rgb, u8), points=(d.dots, f32))
            send(self.hit_points, colors=(d.hit_rgb, u8), points=(d.hits, f32))
            self._labels(d.labels)
            if follow:
                self._camera(*d.follow)
        return d

    def prepare(self, run: Run, i: int) -> look.PlansLook:
        """Compute frame `i`'s plan and prediction drawables ahead (0.5 ms a frame; `Session.prepare` does
        a run's, as the run holds every frame's prediction): scrubbing then only assembles
        and sends. Returns the plans as drawn."""
        pred, memo = run.predictions[i], self.s.shared.drawables
        prediction_segments(pred, self.origin, line_rgb, memo)
        return plan_layers(run.scene, pred, run.sdv[i], self.origin, line_rgb, memo)[0]

    def _send(self, handle, **props: tuple[np.ndarray, type]) -> None:
        """Set a node's properties (name=(value, dtype)) when any changed since the last
        frame (unchanged layers, such as the lights between phases, cost nothing), all in
        one update message: the client then never sees a node's colours and points of two
        frames, and a newer frame's update replaces one still queued for the node.

        (Setting the handle's properties one by one sends a message each and spends ~25 us
        each in viser's casts and copies; the message is what those setters send.)"""
        vals = {k: np.ascontiguousarray(v, dt) for k, (v, dt) in props.items()}
        last = self._sent.get(id(handle))
        if last is not None and all(
            last[k].shape == v.shape and np.array_equal(last[k], v) for k, v in vals.items()
        ):
            return
        self._sent[id(handle)] = vals
        impl = getattr(handle, "_impl", None)
        if impl is None or not hasattr(impl, "props") or not hasattr(impl, "api"):
            for k, v in vals.items():  # pragma: no cover - another viser: the setters
                setattr(handle, k, v)
            return
        if impl.removed:
            return
        from viser import _messages as m

        for k, v in vals.items():
            cur = getattr(impl.props, k)
            if v.dtype != cur.dtype:  # the dtype the node was made with (its wire format)
                vals[k] = v = v.astype(cur.dtype)
            setattr(impl.props, k, v)
        impl.api._queue_scene_message(m.SceneNodeUpdateMessage(impl.name, dict(vals)))

    def _labels(self, labels) -> None:
        """The frame's labels on the pool of label nodes (only changes are sent)."""
        for i, lab in enumerate(self.labels):
            if i < len(labels):
                xy = self.to_scene(labels[i].world_xy)
                text, pos = labels[i].text, (float(xy[0]), float(xy[1]), LABEL_Z)
                state = (text, pos, labels[i].anchor)
                if self._label_state.get(i) != state:
                    if lab.anchor != state[2]:
                        lab.anchor = state[2]
                    lab.text, lab.position = text, pos
                    self._label_state[i] = state
                if not lab.visible:
                    lab.visible = True
            elif lab.visible:
                lab.visible = False

    # -- camera --

    def _camera(self, centre_xy: np.ndarray, heading: float, height_m: float) -> None:
        """Look straight down at `centre_xy` from the height that shows `height_m` metres top
        to bottom, `heading` pointing up the screen.

        The pose goes to the browser as viser's three camera messages; the server-side
        camera state follows from the browser's echo. (`CameraHandle`'s setters recompute
        the orientation on the server for each of the three, over 1 ms a frame while
        following; the messages are what those setters send.)"""
        cam = self.s.client.camera
        c = self.to_scene(centre_xy)
        h = height_m / (2 * np.tan(float(cam.fov or 1.0) / 2))
        d = np.array([np.cos(heading), np.sin(heading)])
        up = (float(d[0]), float(d[1]), 0.0)
        pos = (float(c[0] - 0.01 * d[0]), float(c[1] - 0.01 * d[1]), float(h))
        at = (float(c[0]), float(c[1]), 0.0)
        conn = getattr(self.s.client, "_websock_connection", None)
        if conn is None:  # pragma: no cover - another viser: the public setters
            cam.up_direction, cam.position, cam.look_at = up, pos, at
            return
        from viser import _messages as m

        conn.queue_message(m.SetCameraUpDirectionMessage(up))
        conn.queue_message(m.SetCameraPositionMessage(pos))
        conn.queue_message(m.SetCameraLookAtMessage(at))

    def frame_collision(self) -> None:
        """Fit the SDV and the agent of the plan the Inspect tab names (else the chosen
        plan's, else the first colliding plan's first collision). Following the SDV stops,
        or the next frame would move the camera away, and the notification says so."""
        st = self.s.state
        pred = st.prediction()
        if pred is None:
            return
        scene = st.shown_scene()
        hits = look.collisions(scene, pred)
        if not hits:
            self.s.notify("no predicted collision at this frame")
            return
        inspected = self.s.view_options(pred.num_plans).inspect_plan
        c = next(
            (h for want in (inspected, pred.selected) for h in hits if h.plan == want), hits[0]
        )
        sdv = st.shown_sdv()
        pts = np.array([sdv[:2], c.sdv_box[:2], c.agent_box[:2]])
        span = float(np.ptp(pts, axis=0).max())
        self.s.stop_following(
            f"framing plan {c.plan}'s collision with {collision_name(c.agent_id)}: following the SDV "
            "is off (tick Follow the SDV to resume)"
        )
        self._camera(pts.mean(0), float(sdv[2]), max(2.2 * span, 25.0))

    # -- picking and what-if --

    def _clicked(self, event) -> None:
        o, d = np.array(event.ray_origin), np.array(event.ray_direction)
        if abs(d[2]) < 1e-6 or not len(self._agent_boxes):
            return
        hit = o + d * ((1.0 - o[2]) / d[2])  # the ray at 1 m above the ground
        xy = self.to_world(hit[:2])
        dist = np.linalg.norm(self._agent_boxes[:, :2] - xy, axis=-1)
        i = int(np.argmin(dist))
        if dist[i] < max(3.0, float(self._agent_boxes[i, 3])):
            self.s.select_agent(int(self._agent_ids[i]))

    def place_gizmo(self, target: int) -> None:
        """The what-if gizmo on `target` (`OFF`, `SDV` or an agent id) at the current frame;
        the camera stops following so the gizmo stays under the cursor while dragging. An
        agent is selected (highlighted, labelled) and framed with the SDV."""
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        st = self.s.state
        if target == OFF or st.run is None:
            if target == OFF and st.whatif is not None:
                self.s.reset_whatif()
            return
        i = st.index()
        sdv = st.run.sdv[i]
        if target == SDV:
            xy, yaw = sdv[:2], float(sdv[2])
        else:
            a = int(np.flatnonzero(st.run.scene.agents.ids == target)[0])
            xy, yaw = st.run.agents_xy[a, i], float(st.run.agents_yaw[a, i])
            st.selected_agent = target
        p = self.to_scene(xy)
        self.s.stop_following()
        if target != SDV:  # into view: the SDV and the agent, SDV-up
            span = float(np.linalg.norm(xy - sdv[:2]))
            self._camera((xy + sdv[:2]) / 2, float(sdv[2]), max(1.6 * span, 30.0))
        self.gizmo = self.s.client.scene.add_transform_controls(
            "/whatif_gizmo",
            scale=4.0,
            active_axes=(True, True, False),
            disable_sliders=True,
            depth_test=False,
            position=(float(p[0]), float(p[1]), 2.0),
            wxyz=tuple(look.quat_wxyz(yaw).tolist()),
        )

        def moved(e):
            g = e.target
            w = self.to_world(np.array(g.position[:2]))
            self.s.spawn(self.s.drag, target, w, float(2 * np.arctan2(g.wxyz[3], g.wxyz[0])))

        self.gizmo.on_update(moved)
        self.s.redraw()
