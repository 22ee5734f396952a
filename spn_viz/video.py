"""A run as a video (MP4 or GIF) with the debugger's look, for a pull request or a bug report.

Each frame is the debugger's own frame model (`spn_viz.debugger.drawables.frame_drawables`:
the same boxes, plans by probability, chosen plan, predictions, lights, collision markers
and labels, in the same colours) drawn top-down with the follow camera's framing (heading
up, the SDV in the lower third; its zoom and turn eased over frames so the picture does not
jump), with a caption of the scene, frame and time, policy, chosen plan and its first
collision. Frames are drawn with Pillow and encoded with PyAV (FFmpeg): H.264 for `.mp4`,
a palette per frame for `.gif`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import SpnVizError
from core.sim import Run
from spn_viz import look

BACKGROUND = (18, 18, 20)
CAPTION_RGB = (235, 235, 235)
FORMATS = (".mp4", ".gif")
# the debugger's line widths (px on a page ~800 px high) and point sizes (m), as
# `spn_viz.debugger.renderer` sets them
LINE_WIDTHS = {"map": 1.5, "lights": 7.0, "predictions": 1.5, "plans": 3.0,
               "selected_under": 10.0, "selected": 5.0, "overlays": 2.5}  # fmt: skip
DOT_M, HIT_M = 0.45, 0.3
EASE = 0.15  # per frame, how far the camera's zoom and turn move towards the follow view


@dataclass(frozen=True)
class VideoOptions:
    """width, height: pixels (even, for H.264); speed: playback speed (1 real time, 2 twice
    as fast: every frame of the run, at the scene's rate times `speed`); predictions: draw
    the agents' predicted trajectories."""

    width: int = 960
    height: int = 720
    speed: float = 1.0
    predictions: bool = True


def _chains(points: np.ndarray, colors: np.ndarray):
    """Segments (S, 2, 2) with colours (S, 3) joined into polylines where one ends where the
    next begins in the same colour: [(K, 2) points, colour], fewer draw calls."""
    if not len(points):
        return []
    joined = np.all(points[1:, 0] == points[:-1, 1], -1) & np.all(colors[1:] == colors[:-1], -1)
    starts = np.flatnonzero(np.r_[True, ~joined])
    ends = np.r_[starts[1:], len(points)]
    return [
        (np.concatenate([points[a:b, 0], points[b - 1 : b, 1]]), tuple(int(c) for c in colors[a]))
        for a, b in zip(starts, ends)
    ]


class _Camera:
    """World metres to pixels: `centre` at the image's centre, `heading` up, `metres`
    top to bottom; eased towards each frame's follow view."""

    def __init__(self, width: int, height: int):
        self.w, self.h = width, height
        self.centre = None
        self.heading = 0.0
        self.metres = 60.0

    def follow(self, centre: np.ndarray, heading: float, metres: float) -> None:
        if self.centre is None:
            self.centre, self.heading, self.metres = np.asarray(centre, float), heading, metres
            return
        k = EASE
        self.centre = np.asarray(centre, float)  # the SDV stays put on the screen
        turn = np.angle(np.exp(1j * (heading - self.heading)))
        self.heading += k * turn if abs(turn) < 1.0 else turn  # a U-turn: at once
        self.metres += k * (metres - self.metres)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world -> (..., 2) pixels (x right, y down)."""
        s = self.h / self.metres
        d = np.asarray(xy, float) - self.centre
        c, si = np.cos(self.heading), np.sin(self.heading)
        ahead = d[..., 0] * c + d[..., 1] * si
        left = -d[..., 0] * si + d[..., 1] * c
        return np.stack([self.w / 2 - left * s, self.h / 2 - ahead * s], -1)


def render_frames(
    run: Run, options: VideoOptions = VideoOptions(), progress: Callable[[int], None] | None = None
) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 images of the run's frames, as the debugger draws them."""
    from PIL import Image, ImageDraw, ImageFont

    from spn_viz.debugger.drawables import frame_drawables
    from spn_viz.debugger.state import State, ViewOptions

    if not run.predictions:
        raise SpnVizError("video: the run has no predictions to draw (log replay)")
    scene = run.scene
    origin = scene.sdv.xy[0, 0].copy()
    lights = look.light_geometry(scene)
    polys, cols = look.map_polylines(scene)
    n = run.predictions[0].num_plans
    view = ViewOptions(shown=(True,) * n, inspecting=False, predictions=options.predictions)
    cam = _Camera(options.width, options.height)
    font = ImageFont.load_default(size=max(12, options.height // 45))
    small = ImageFont.load_default(size=max(10, options.height // 60))
    px = options.height / 800.0  # the debugger's line widths are for a page ~800 px high
    widths = {k: max(1, int(round(w * px))) for k, w in LINE_WIDTHS.items()}
    for i in range(len(run.frames)):
        f = int(run.frames[i])
        st = State(scene=scene, run=run, frame=f)
        pred = run.predictions[i]
        d = frame_drawables(st, pred, view, origin, lights)
        cam.follow(*d.follow)
        img = Image.new("RGB", (options.width, options.height), BACKGROUND)
        draw = ImageDraw.Draw(img, "RGBA")
        reach = cam.metres * max(options.width, options.height) / options.height
        for poly, c in zip(polys, cols):
            if np.abs(poly - cam.centre).min(0).max() > reach:  # off screen
                continue
            draw.line(
                [tuple(p) for p in cam.to_px(poly)],
                fill=tuple(int(x) for x in c),
                width=widths["map"],
            )
        layers = (
            (d.lights, widths["lights"]),
            (d.predictions, widths["predictions"]),
            (d.plans, widths["plans"]),
            (d.selected_under, widths["selected_under"]),
            (d.selected, widths["selected"]),
        )
        for layer, width in layers:
            for pts, c in _chains(layer.points[..., :2] + origin, layer.colors[:, 0]):
                draw.line([tuple(p) for p in cam.to_px(pts)], fill=c, width=width, joint="curve")
        _boxes(draw, cam, d, origin)
        for pts, c in _chains(d.overlays.points[..., :2] + origin, d.overlays.colors[:, 0]):
            draw.line([tuple(p) for p in cam.to_px(pts)], fill=c, width=widths["overlays"])
        per_m = options.height / cam.metres
        for pts, rgb, size in ((d.dots, d.dot_rgb, DOT_M), (d.hits, d.hit_rgb, HIT_M)):
            r = max(1.5, size / 2 * per_m)  # the debugger's point sizes are world metres
            for p, c in zip(cam.to_px(pts[:, :2] + origin), rgb):
                draw.ellipse(
                    [p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=tuple(int(x) for x in c)
                )
        for lab in d.labels:  # on the side of its point the frame model gives it
            p = cam.to_px(lab.world_xy)
            below = lab.anchor.startswith("top")
            draw.text((p[0] + 6, p[1] + (3 if below else -3)), lab.text, fill=CAPTION_RGB,
                      font=small, anchor="lt" if below else "lb", stroke_width=2,
                      stroke_fill=BACKGROUND)  # fmt: skip
        _caption(draw, run, i, pred, font)
        if progress is not None:
            progress(1)
        yield np.asarray(img)


def _boxes(draw, cam: _Camera, d, origin: np.ndarray) -> None:
    """The boxes (agents, SDV, logged SDV, ghost) as filled rectangles, lowest first."""
    if not len(d.box_positions):
        return
    w, z = d.box_wxyzs[:, 0], d.box_wxyzs[:, 3]
    yaw = 2 * np.arctan2(z, w)
    boxes = np.c_[d.box_positions[:, :2] + origin, yaw, d.box_scales[:, :2]]
    corners = cam.to_px(look.box_corners(boxes))  # (K, 4, 2)
    bg = np.array(BACKGROUND, float)
    for k in np.argsort(d.box_positions[:, 2], kind="stable"):
        a = float(d.box_opacity[k])
        rgb = tuple(int(x) for x in np.round(a * d.box_rgb[k] + (1 - a) * bg))
        draw.polygon([tuple(p) for p in corners[k]], fill=rgb, outline=(20, 20, 20))


def _caption(draw, run: Run, i: int, pred, font) -> None:
    scene = run.scene
    f = int(run.frames[i])
    k = pred.selected
    line1 = (
        f"{scene.id}  ·  {run.mode.replace('_', ' ')}  ·  {run.policy}  ·  frame {f}  ·  "
        f"{f * scene.dt:.1f} s"
    )
    step = int(pred.first_collision_step[k]) if pred.first_collision_step is not None else -1
    horizon = pred.plans_xy.shape[1]
    hit = (
        "no predicted collision"
        if step < 0 or step >= horizon
        else f"first predicted collision at {(step + 1) * scene.dt:.1f} s"
    )
    line2 = f"chosen: plan {k}, p {pred.plan_probs[k]:.2f}, {hit}{look.hold_text(scene, pred, k)}"
    events = [e for e in run.events if e.start <= f <= e.end] if run.events else []
    if events:
        line2 += "  ·  " + ", ".join(sorted({e.kind.replace("_", " ") for e in events}))
    pad = 8
    for j, text in enumerate((line1, line2)):
        y = pad + j * (font.size + 6)
        draw.text(
            (pad, y), text, fill=CAPTION_RGB, font=font, stroke_width=3, stroke_fill=BACKGROUND
        )


def write_video(
    run: Run,
    out: str | Path,
    options: VideoOptions = VideoOptions(),
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Render `run` into `out` (.mp4: H.264; .gif), written to a temporary name and renamed."""
    from core.fileio import atomic_path

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise SpnVizError(f"video: {out}: the file must end in .mp4 or .gif")
    if options.width % 2 or options.height % 2 or min(options.width, options.height) < 64:
        raise SpnVizError(
            f"video: {options.width}x{options.height}: need even sizes of 64 px or more"
        )
    if not options.speed > 0:
        raise SpnVizError(f"video: speed {options.speed}: must be above 0")
    fps = options.speed / run.scene.dt  # every frame, `speed` times real time
    frames = render_frames(run, options, progress)
    with atomic_path(out) as tmp:
        if suffix == ".mp4":
            _mp4(frames, tmp, fps, options)
        else:
            _gif(frames, tmp, fps)
    return out


def _mp4(frames, path: Path, fps: float, options: VideoOptions) -> None:
    from fractions import Fraction

    import av

    with av.open(str(path), "w", format="mp4") as box:
        stream = box.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height = options.width, options.height
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "23", "preset": "veryfast", "tune": "animation"}
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                box.mux(packet)
        for packet in stream.encode():
            box.mux(packet)


def _gif(frames, path: Path, fps: float) -> None:
    from PIL import Image

    images = [
        Image.fromarray(img).quantize(
            colors=128, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
        )
        for img in frames
    ]
    if not images:
        raise SpnVizError("video: no frames to write")
    images[0].save(
        path, format="GIF", save_all=True, append_images=images[1:],
        duration=int(round(1000 / fps)), loop=0, optimize=False,
    )  # fmt: skip
