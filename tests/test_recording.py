"""Rerun recordings: read back with RrdReader, verified with `rerun rrd verify`.

CI records a fixed set into recordings/ before the tests (see .ci/run); those are checked
too when present. Each test also records a short run of its own.
"""

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from core.metrics import evaluate_run
from core.planner import Planner
from core.sim import simulate
from spn_viz.recording import record
from tests.conftest import scene

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@pytest.fixture(scope="module")
def short_run():
    p = Planner.from_pretrained("mincostcc")
    run = simulate(scene(2), p, "closed_loop", start=10, end=70)
    return dataclasses.replace(run, events=evaluate_run(run).events)


def _rows(path, entity, timeline="frame"):
    return sum(
        c.num_rows
        for c in RrdReader(str(path)).stream()
        if c.entity_path == entity and not c.is_static and timeline in c.timeline_names
    )


def _column(path, entity, component_substring):
    """All rows of one component of an entity, as a list (one entry per row), frame-sorted."""
    rows = []
    for c in RrdReader(str(path)).stream():
        if c.entity_path != entity or c.is_static or "frame" not in c.timeline_names:
            continue
        rb = c.to_record_batch()
        names = rb.schema.names
        col = next(n for n in names if component_substring in n)
        frames = rb.column(names.index("frame")).to_pylist()
        rows += list(zip(frames, rb.column(names.index(col)).to_pylist()))
    return [v for _, v in sorted(rows, key=lambda r: r[0])]


def _verify(path):
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    r = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-1000:]


def check_recording(path, run=None):
    n_frames = _rows(path, "/world/sdv")
    if run is not None:
        assert n_frames == len(run.frames)
    selected = [int(v[0]) for v in _column(path, "/metrics/selected", "scalars")]
    assert len(selected) == n_frames
    if run is not None:
        assert selected == run.selected.tolist()
    markers = _column(path, "/world/collisions/markers", "positions")
    assert len(markers) == n_frames
    if run is not None:
        want = [int((p.first_collision_step < 45).sum()) for p in run.predictions]
        got = [0 if m is None else len(m) for m in markers]
        assert got == want
    assert _rows(path, "/world/plans") == n_frames
    _verify(path)
    return n_frames


def test_recording_holds_the_run(short_run, tmp_path):
    path = record(short_run, tmp_path / "run.rrd")
    check_recording(path, short_run)
    assert path.stat().st_size <= 20e6
    ents = {c.entity_path for c in RrdReader(str(path)).stream()}
    for e in (
        "/world/map/lane_center",
        "/world/agents",
        "/world/sdv_log",
        "/world/predictions",
        *(f"/metrics/plan_prob/expert_{k}" for k in range(10)),  # one legend entry each
        "/metrics/sdv/speed",
    ):
        assert e in ents, e
    assert len(ents) < 60  # a small entity count keeps the viewer fast


def test_collision_markers_are_the_boxes_the_check_used(short_run, tmp_path):
    from core.collision import boxes_overlap
    from spn_viz import look

    path = record(short_run, tmp_path / "run.rrd")
    markers = _column(path, "/world/collisions/markers", "positions")
    for p, m in zip(short_run.predictions, markers):
        hits = look.collisions(short_run.scene, p)
        assert (0 if m is None else len(m)) == len(hits)
        for c in hits:  # the pair really overlaps, and the step is the plan's first
            assert boxes_overlap(c.sdv_box, c.agent_box)
            assert c.step == p.first_collision_step[c.plan]


def test_serve_prints_a_url_that_opens_the_recording():
    from spn_viz.recording import viewer_url

    url = viewer_url(9090, 9877)
    assert url == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy"


def test_viewer_runs_with_analytics_off():
    import subprocess

    from spn_viz.recording import rerun_exe, viewer_env

    env = viewer_env()
    out = subprocess.run(
        [rerun_exe(), "analytics", "details"], env=env, capture_output=True, text=True
    )
    cfg = Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
    assert json.loads(cfg.read_text())["analytics_enabled"] is False, out.stdout


def test_events_are_logged(short_run, tmp_path):
    path = record(short_run, tmp_path / "run.rrd")
    texts = _column(path, "/events", "text")
    assert len(texts) == len(short_run.events)


def test_interrupted_recording_leaves_no_file(short_run, tmp_path, monkeypatch):
    import spn_viz.recording as rec

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(rec, "log_predictions", boom)
    with pytest.raises(KeyboardInterrupt):
        record(short_run, tmp_path / "half.rrd")
    assert list(tmp_path.iterdir()) == []


def test_experts_all_records_every_fixed_expert(tmp_path):
    from spn_viz.cli import main

    out = tmp_path / "experts.rrd"
    assert (
        main(
            [
                "record",
                "--scene",
                "synth:3",
                "--policy",
                "mincost",
                "--experts",
                "all",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    ents = {c.entity_path for c in RrdReader(str(out)).stream()}
    for k in range(10):
        assert f"/runs/fixed_{k}/sdv" in ents
    check_recording(out)


@pytest.mark.skipif(
    not list(RECORDINGS.glob("*.rrd")),
    reason="no CI recordings in recordings/ (.ci/run makes them)",
)
def test_ci_recordings():
    paths = sorted(RECORDINGS.glob("*.rrd"))
    assert len(paths) >= 9
    for p in paths:
        assert check_recording(p) > 100, p


def _properties(path) -> dict:
    """The recording's spn_viz properties (/__properties/spn_viz), one value each."""
    for c in RrdReader(str(path)).stream():
        if c.entity_path == "/__properties/spn_viz":
            row = c.to_record_batch().to_pylist()[0]
            return {k: v[0] for k, v in row.items() if not k.startswith("rerun.")}
    return {}


def test_recordings_name_their_checkpoint(tmp_path):
    """`record --checkpoint` and `record --scenes` name the weights in the recording's
    properties: the path given, the file's SHA-256 and its config."""
    import hashlib

    from core.checkpoint import PRETRAINED
    from spn_viz.cli import main

    twin = tmp_path / "twin.safetensors"
    shutil.copy(PRETRAINED, twin)
    sha = hashlib.sha256(twin.read_bytes()).hexdigest()
    one = tmp_path / "one.rrd"
    args = ["record", "--scene", "synth:300001", "--policy", "mincost", "--checkpoint", str(twin)]
    assert main([*args, "--out", str(one)]) == 0
    props = _properties(one)
    assert props["checkpoint"] == str(twin) and props["sha256"] == sha
    assert props["config"] == "small" and props["policy"] == "mincost"
    assert props["scene"].startswith("synth-300001")
    many = tmp_path / "many"
    assert main(["record", "--scenes", "synth:300001", "--out-dir", str(many)]) == 0
    (rrd,) = many.glob("*.rrd")
    props = _properties(rrd)
    assert props["checkpoint"] == "pretrained"
    assert props["sha256"] == hashlib.sha256(PRETRAINED.read_bytes()).hexdigest()


def test_the_top_down_view_is_sdv_up_and_zoomed_to_the_plans_reach(short_run):
    """The saved layout's top-down view is in the SDV's own frame (`/world/sdv`, a transform
    per frame: heading up the screen), looking straight down at a point ahead, high enough
    for the plans' usual reach to fit top to bottom, the SDV in the lower half."""
    import numpy as np

    from spn_viz.recording import VIEWER_FOV_Y, blueprint, sdv_up_eye

    view = blueprint([], short_run).root_container.contents[0]
    assert view.origin == "/world/sdv" and "SDV up" in view.name
    position, target, up = sdv_up_eye(short_run)
    assert up == [1.0, 0.0, 0.0]  # the SDV's heading (its frame's +x) up the screen
    assert position[:2] == target[:2] and target[2] == 0.0 and position[2] > 0  # straight down
    visible = 2 * position[2] * np.tan(VIEWER_FOV_Y / 2)  # metres top to bottom
    reach = [np.linalg.norm(p.plans_xy[:, -1] - s[:2], axis=-1).max()
             for p, s in zip(short_run.predictions, short_run.sdv, strict=True)]  # fmt: skip
    assert visible >= np.median(reach)  # the plans' usual reach fits
    assert 0 < target[0] < visible / 2  # the view's centre ahead: the SDV in the lower half


def test_explain_logs_each_agents_influence_and_the_input_cut(tmp_path):
    """`record --explain`: per frame, the input's agents coloured by their removal
    influence (the same numbers as `explain.attribute` at that frame), the cut agents, the
    influence series and the why line."""
    import numpy as np

    from core import explain
    from core.sim import run_input
    from spn_viz.cli import main

    out = tmp_path / "explained.rrd"
    args = ["record", "--scene", "synth:3", "--mode", "closed_loop", "--explain", "--out", str(out)]
    assert main(args) == 0
    check_recording(out)
    ents = {c.entity_path for c in RrdReader(str(out)).stream()}
    assert {"/world/influence", "/world/cut", "/explain/why", "/explain/input/agents_in"} <= ents
    series = sorted(e for e in ents if e.startswith("/explain/influence/agent_"))
    assert series
    # the numbers at one frame agree with an attribution made here
    p = Planner.from_pretrained("mincostcc")
    run = simulate(scene(3), p, "closed_loop")
    i = 40
    att = explain.attribute(p, run_input(run, i, p.features.sdv_history))
    labels = _column(out, "/world/influence", "labels")[i]
    got = {int(t.split(":")[0]): float(t.split(":")[1]) for t in labels}
    want = att.agent_influence()
    assert set(got) == set(want)
    for aid, v in want.items():
        assert abs(got[aid] - v) < 1e-3 + 1e-9
    why = _column(out, "/explain/why", "text")[i][0]
    assert f"frame {int(run.frames[i])}" in why and "input:" in why
    agents_in = [v[0] for v in _column(out, "/explain/input/agents_in", "scalars")]
    assert agents_in[i] == len(want) and np.all(np.array(agents_in) >= 0)
