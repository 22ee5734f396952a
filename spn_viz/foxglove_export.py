"""A run as an MCAP file of Foxglove `SceneUpdate` messages (protobuf schemas embedded), so a
Foxglove user opens it as it is: `/map` once, `/scene` per frame (agents, SDV, plans, the
selected plan, agent predictions, collision markers with labels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from core.fileio import atomic_path
from core.policy import collision_name
from core.scene import AgentKind, PolylineKind
from core.sim import Run
from spn_viz import look
from spn_viz.look import HEIGHT, KIND_RGB, MAP_RGB, ROLE_RGB

FRAME_ID = "world"


def _color(rgb, a: float = 1.0) -> Color:
    return Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)


def _pose(x: float, y: float, z: float, yaw: float) -> Pose:
    qx, qy, qz, qw = (float(v) for v in look.quat_xyzw(yaw))
    return Pose(
        position=Vector3(x=float(x), y=float(y), z=float(z)),
        orientation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


def _line(pts: np.ndarray, rgb, a: float, thickness: float, z: float) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitive.LINE_STRIP,
        pose=_pose(0, 0, 0, 0),
        thickness=thickness,
        scale_invariant=False,
        points=[Point3(x=float(p[0]), y=float(p[1]), z=z) for p in pts],
        color=_color(rgb, a),
    )


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def map_update(run: Run, ns: int) -> SceneUpdate:
    m = run.scene.map
    lines = [
        _line(m.polyline(e), MAP_RGB[PolylineKind(int(m.kind[e]))], 1.0, 0.1, 0.0)
        for e in range(m.num_polylines)
    ]
    return SceneUpdate(
        entities=[SceneEntity(timestamp=_stamp(ns), frame_id=FRAME_ID, id="map", lines=lines)]
    )


def frame_update(run: Run, i: int, ns: int) -> SceneUpdate:
    sc, p = run.scene, run.predictions[i]
    st = _stamp(ns)
    ag = sc.agents
    ok = run.agents_valid[:, i]
    cubes = []
    for a in np.flatnonzero(ok):
        k = AgentKind(int(ag.kind[a]))
        h = HEIGHT[k]
        cubes.append(
            CubePrimitive(
                pose=_pose(*run.agents_xy[a, i], h / 2, run.agents_yaw[a, i]),
                size=Vector3(x=float(ag.size[a, 0]), y=float(ag.size[a, 1]), z=h),
                color=_color(KIND_RGB[k], 0.9),
            )
        )
    sdv = run.sdv[i]
    size = sc.sdv.size[0]
    ents = [
        SceneEntity(timestamp=st, frame_id=FRAME_ID, id="agents", cubes=cubes),
        SceneEntity(
            timestamp=st,
            frame_id=FRAME_ID,
            id="sdv",
            cubes=[
                CubePrimitive(
                    pose=_pose(sdv[0], sdv[1], 0.8, sdv[2]),
                    size=Vector3(x=float(size[0]), y=float(size[1]), z=1.6),
                    color=_color((255, 255, 255), 1.0),
                )
            ],
        ),
    ]
    pl = look.plans_look(sc, p, sdv[:2])
    ents.append(
        SceneEntity(
            timestamp=st,
            frame_id=FRAME_ID,
            id="plans",
            lines=[
                _line(pl.xy[k], pl.rgb[k], float(pl.alpha[k]), 0.1 + 0.3 * float(pl.alpha[k]), 0.15)
                for k in range(p.num_plans)
            ],
            texts=[
                TextPrimitive(
                    pose=_pose(*pl.xy[k, -1], 0.5, 0.0),
                    billboard=True,
                    font_size=12.0,
                    scale_invariant=True,
                    color=_color(pl.rgb[k]),
                    text=pl.labels[k],
                )
                for k in range(p.num_plans)
            ],
        )
    )
    ents.append(
        SceneEntity(
            timestamp=st,
            frame_id=FRAME_ID,
            id="selected_plan",
            lines=[_line(pl.xy[pl.selected], ROLE_RGB["selected_plan"], 1.0, 0.5, 0.2)],
        )
    )
    pr = look.predictions_look(p)
    lines = [
        _line(pr.xy[i], ROLE_RGB["prediction"], float(pr.alpha[i]), 0.08, 0.1)
        for i in range(len(pr.prob))
    ]
    ents.append(SceneEntity(timestamp=st, frame_id=FRAME_ID, id="predictions", lines=lines))
    spheres, texts, boxes = [], [], []
    for c in pl.collisions:  # the boxes the collision check used
        x, y = c.contact  # where the boxes meet, small enough to leave them in view
        spheres.append(
            SpherePrimitive(
                pose=_pose(x, y, 2.2, 0.0),
                size=Vector3(x=0.4, y=0.4, z=0.4),
                color=_color(ROLE_RGB["collision"], 0.9),
            )
        )
        boxes.append(
            CubePrimitive(
                pose=_pose(c.agent_box[0], c.agent_box[1], 0.8, c.agent_box[2]),
                size=Vector3(x=float(c.agent_box[3]), y=float(c.agent_box[4]), z=1.6),
                color=_color(ROLE_RGB["collision"], 0.35),
            )
        )
        texts.append(
            TextPrimitive(
                pose=_pose(x, y, 2.0, 0.0),
                billboard=True,
                font_size=12.0,
                scale_invariant=True,
                color=_color(ROLE_RGB["collision"]),
                text=f"plan {c.plan} t̄={c.step + 1} {collision_name(c.agent_id)}",
            )
        )
    ents.append(
        SceneEntity(
            timestamp=st,
            frame_id=FRAME_ID,
            id="collisions",
            spheres=spheres,
            texts=texts,
            cubes=boxes,
        )
    )
    return SceneUpdate(entities=ents)


def export_run(run: Run, path: str | Path) -> Path:
    """Write `run` as Foxglove SceneUpdates to an MCAP file (atomically)."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f)
        t0 = int(run.frames[0] * run.scene.dt * 1e9)
        w.write_message("/map", map_update(run, t0), log_time=t0, publish_time=t0)
        for i, fr in enumerate(run.frames):
            ns = int(round(fr * run.scene.dt * 1e9))
            w.write_message("/scene", frame_update(run, i, ns), log_time=ns, publish_time=ns)
        w.finish()
    return path
