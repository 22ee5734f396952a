"""`spn-viz video`: the run drawn with the debugger's look, encoded as MP4 and GIF, read back
frame by frame (PyAV decodes the MP4, Pillow the GIF) and checked at its pixels."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.metrics import evaluate_run
from core.sim import simulate
from spn_viz import look
from spn_viz.video import BACKGROUND, VideoOptions, _Camera, render_frames, write_video
from tests.conftest import scene


@pytest.fixture(scope="module")
def run():
    from core.planner import Planner

    planner = Planner.from_pretrained("mincostcc", backend="torch")
    r = simulate(scene(0, "signalised_intersection"), planner, "closed_loop", start=10, end=60)
    return replace(r, events=evaluate_run(r).events)


@pytest.fixture(scope="module")
def labelled_run():
    """The stop intersection, whose plans meet its cross traffic: agents labelled."""
    from core.planner import Planner

    planner = Planner.from_pretrained("mincostcc", backend="torch")
    return simulate(scene(1), planner, "closed_loop", start=10, end=90)


def _camera_at(run, options, upto):
    """The video's camera as it stands at frame index `upto` (it eases frame by frame)."""
    from spn_viz.debugger.drawables import frame_drawables
    from spn_viz.debugger.state import State, ViewOptions

    cam = _Camera(options.width, options.height)
    origin = run.scene.sdv.xy[0, 0]
    view = ViewOptions(shown=(True,) * run.predictions[0].num_plans, inspecting=False)
    for i in range(upto + 1):
        st = State(scene=run.scene, run=run, frame=int(run.frames[i]))
        d = frame_drawables(st, run.predictions[i], view, origin, look.light_geometry(run.scene))
        cam.follow(*d.follow)
    return cam


def test_frames_show_the_sdv_the_chosen_plan_and_a_caption(run):
    options = VideoOptions(480, 360)
    frames = list(render_frames(run, options))
    assert len(frames) == len(run.frames) and frames[0].shape == (360, 480, 3)
    for i in (0, 25, len(frames) - 1):
        img = frames[i]
        cam = _camera_at(run, options, i)
        # the SDV's box, white (under its dark heading chevrons) where the run has it
        box = np.r_[run.sdv[i, :3], run.scene.sdv.size[0]]
        inner = look.box_corners(np.r_[box[:3], box[3:] * 0.8][None])[0]
        lo, hi = cam.to_px(inner).min(0).astype(int), cam.to_px(inner).max(0).astype(int)
        white = (img[lo[1] : hi[1], lo[0] : hi[0]] == look.ROLE_RGB["sdv"]).all(-1)
        assert white.mean() > 0.6
        pred = run.predictions[i]
        # the chosen plan in its expert colour, 2 s along (clear of the SDV's box)
        px, py = np.round(cam.to_px(pred.plans_xy[pred.selected, 19])).astype(int)
        want = look.expert_rgb(pred.num_plans)[pred.selected]
        patch = img[py - 2 : py + 3, px - 2 : px + 3].reshape(-1, 3)
        assert (np.abs(patch - want).max(1) <= 2).any()
        assert (img[5:40, 5:200] != BACKGROUND).any()  # the caption
    assert not np.array_equal(frames[0], frames[-1])


def _runs(mask: np.ndarray, length: int) -> np.ndarray:
    """The pixels of `mask` (H, W) in runs of `length` or more along each row."""
    out = np.zeros_like(mask)
    for r, row in enumerate(mask):
        edges = np.diff(np.r_[0, row.astype(int), 0])
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            if b - a >= length:
                out[r, a:b] = True
    return out


def _glyphs(mask: np.ndarray) -> np.ndarray:
    """`mask` without its horizontal (>= 6 px) and vertical (>= 10 px) line runs."""
    return mask & ~_runs(mask, 6) & ~_runs(mask.T, 10).T


def test_labels_sit_on_the_side_the_frame_model_gives_them(labelled_run):
    """The chosen plan's text below its end, an agent's above its box, as in the debugger
    (the video once hung every label below its point, so a plan ending at an agent printed
    the two over each other)."""
    run = labelled_run
    from spn_viz.debugger.drawables import frame_drawables
    from spn_viz.debugger.state import State, ViewOptions
    from spn_viz.video import CAPTION_RGB

    options = VideoOptions(480, 360)
    frames = list(render_frames(run, options))
    view = ViewOptions(shown=(True,) * run.predictions[0].num_plans, inspecting=False)
    seen = set()
    for i in range(len(frames)):
        st = State(scene=run.scene, run=run, frame=int(run.frames[i]))
        d = frame_drawables(
            st, run.predictions[i], view, run.scene.sdv.xy[0, 0], look.light_geometry(run.scene)
        )
        cam = _camera_at(run, options, i)
        # the text's pixels (antialiased at this size: near its colour, not at it)
        text = np.abs(frames[i].astype(int) - CAPTION_RGB).max(-1) <= 40
        for lab in d.labels:
            if any(np.linalg.norm(o.world_xy - lab.world_xy) < 6 for o in d.labels if o is not lab):
                continue  # another label beside it: the rows would mix
            x, y = np.round(cam.to_px(lab.world_xy)).astype(int)
            if not (20 <= y < 340 and 0 <= x < 380):
                continue
            # clear of the lane lines through the point: from 12 px to its right; and the
            # map's lines crossing the window (a stop line, a crosswalk's edge) taken out:
            # runs of 6 px or more across, or of 10 or more down, are lines, not glyphs
            win = _glyphs(text[y - 17 : y + 18, x + 12 : x + 70])
            above, below = win[:17].sum(), win[18:].sum()
            want_below = lab.anchor == "top-left"
            assert (below > 3 * above + 5) if want_below else (above > 3 * below + 5), (
                i, lab.text, lab.anchor, int(below), int(above))  # fmt: skip
            seen.add(lab.anchor)
    assert seen == {"top-left", "bottom-left"}, seen


def test_mp4_and_gif_read_back_frame_for_frame(run, tmp_path):
    import av
    from PIL import Image

    options = VideoOptions(320, 240, speed=2.0)
    mp4 = write_video(run, tmp_path / "run.mp4", options)
    with av.open(str(mp4)) as box:
        stream = box.streams.video[0]
        assert stream.codec_context.name == "h264" and float(stream.average_rate) == 20.0
        decoded = [f.to_ndarray(format="rgb24") for f in box.decode(video=0)]
    drawn = list(render_frames(run, options))
    assert len(decoded) == len(drawn) == len(run.frames)
    for k in (0, len(drawn) // 2, len(drawn) - 1):  # lossy, but the same picture
        assert np.abs(decoded[k].astype(int) - drawn[k]).mean() < 6.0
    gif = write_video(run, tmp_path / "run.gif", VideoOptions(320, 240))
    with Image.open(gif) as im:
        assert im.n_frames == len(run.frames) and im.info["duration"] == 100
        im.seek(10)
        assert np.abs(np.asarray(im.convert("RGB")).astype(int) - drawn[10]).mean() < 6.0
    assert not list(tmp_path.glob(".*tmp"))  # written under a temporary name, renamed


def test_video_command_and_its_one_line_errors(tmp_path, capsys):
    from spn_viz.cli import main

    out = tmp_path / "v.mp4"
    assert main(["video", "--scene", "synth:5", "--planner", "idm", "--out", str(out),
                 "--size", "320x240"]) == 0  # fmt: skip
    assert out.stat().st_size > 10_000 and "wrote" in capsys.readouterr().out
    for args, says in (
        (["--out", str(tmp_path / "v.avi")], "must end in .mp4 or .gif"),
        (["--out", str(out), "--size", "321x240"], "even sizes"),
        (["--out", str(out), "--size", "big"], "WIDTHxHEIGHT"),
        (["--out", str(out), "--speed", "0"], "--speed 0.0"),
    ):
        assert main(["video", "--scene", "synth:5", *args]) == 1
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1
