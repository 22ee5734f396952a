"""Real-data importers on the samples in ../shared/data (read in place, never copied)."""

import glob
import json
import pickle

import numpy as np
import pytest

from core import SceneError, load_scene
from core.planner import Planner
from core.sim import simulate
from tests.conftest import SHARED_DATA

pytestmark = pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"no real data at {SHARED_DATA}")

AV2_F = SHARED_DATA / "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_S = (
    sorted(str(p) for p in (SHARED_DATA / "av2/sensor").glob("*")) if SHARED_DATA.is_dir() else []
)
L5 = SHARED_DATA / "l5kit/single_scene.zarr"
SN = sorted(glob.glob(str(SHARED_DATA / "scenarionet/nuscenes/*.pkl")))
URIS = [
    f"av2:{AV2_F}",
    *(f"av2:{p}" for p in AV2_S),
    f"l5kit:{L5}",
    *(f"scenarionet:{p}" for p in SN),
]


@pytest.fixture(scope="module")
def planner():
    return Planner.from_pretrained("mincostcc")


@pytest.mark.parametrize("uri", URIS)
def test_imports_validate_and_plan(uri, planner, tmp_path):
    s = load_scene(uri)
    s.validate()
    assert s.dt == 0.1 and s.num_frames > 50 and s.agents.num_objects > 0
    assert np.isfinite(s.agents.xy).all() and s.sdv.valid.all()
    preds = planner.plan_frames(s, [10, s.num_frames // 2])
    assert all(np.isfinite(p.plans_xy).all() and np.isfinite(p.agent_xy).all() for p in preds)
    run = simulate(s, planner, "closed_loop", start=10, end=40)
    assert np.isfinite(run.sdv).all()
    # plans reached 74-119 m/s here before the decoder bounded speed
    assert max(p.plans_speed.max() for p in (*preds, *run.predictions)) <= 40.0 + 1e-9
    from spn_viz.recording import record

    path = record(run, tmp_path / "real.rrd")
    assert path.stat().st_size > 0


def test_av2_forecasting_figures_match_the_source():
    import pyarrow.parquet as pq

    t = pq.read_table(next(AV2_F.glob("scenario_*.parquet"))).to_pydict()
    s = load_scene(f"av2:{AV2_F}")
    av = np.array(t["track_id"]) == "AV"
    assert s.num_frames == int(
        np.array(t["timestep"])[av].max() - np.array(t["timestep"])[av].min() + 1
    )
    assert s.agents.num_objects == len(set(t["track_id"])) - 1
    xy = np.stack([t["position_x"], t["position_y"]], -1)[av]
    length = np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum()
    assert np.linalg.norm(np.diff(s.sdv.xy[0], axis=0), axis=-1).sum() == pytest.approx(
        length, rel=1e-6
    )
    peds = {tid for tid, ty in zip(t["track_id"], t["object_type"]) if ty == "pedestrian"}
    assert int((s.agents.kind == 2).sum()) == len(peds)
    assert (s.map.kind == 0).sum() > 0 and (s.map.kind == 3).sum() > 0  # lanes and crosswalks


def test_av2_sensor_boxes_land_in_the_city_frame():
    s = load_scene(f"av2:{AV2_S[0]}")
    # agents stay within a few hundred metres of the ego's city position
    d = np.linalg.norm(s.agents.xy[s.agents.valid] - s.sdv.xy[0].mean(0), axis=-1)
    assert np.median(d) < 100
    assert s.num_frames >= 140  # ~15 s at 10 Hz


def test_l5kit_scene_figures():
    from core.real.l5kit import read_array

    frames = read_array(L5 / "frames")
    s = load_scene(f"l5kit:{L5}#0")
    assert s.num_frames == len(frames)
    ego = frames["ego_translation"][:, :2]
    assert np.linalg.norm(np.diff(s.sdv.xy[0], axis=0), axis=-1).sum() == pytest.approx(
        np.linalg.norm(np.diff(ego, axis=0), axis=-1).sum(), rel=1e-3
    )
    assert s.map.num_polylines == 0  # the sample ships no map
    assert s.sdv.speed.max() > 1.0  # speeds derived from positions, not the zero velocities
    with pytest.raises(SceneError, match="scene 5 outside"):
        load_scene(f"l5kit:{L5}#5")


def test_scenarionet_figures_match_the_source():
    from core.real.safe_pickle import load_pickle

    d = load_pickle(SN[0])
    s = load_scene(f"scenarionet:{SN[0]}")
    assert s.num_frames == d["length"]
    n_valid = sum(
        1
        for k, tr in d["tracks"].items()
        if k != d["metadata"]["sdc_id"] and tr["state"]["valid"].any()
    )
    assert s.agents.num_objects == n_valid
    ego = d["tracks"][d["metadata"]["sdc_id"]]["state"]["position"][:, :2]
    assert np.linalg.norm(np.diff(s.sdv.xy[0], axis=0), axis=-1).sum() == pytest.approx(
        np.linalg.norm(np.diff(ego, axis=0), axis=-1).sum(), rel=1e-6
    )


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch /tmp/spn_viz_pwned_pkl",))


def test_scenarionet_refuses_a_pickle_that_runs_code(tmp_path):
    import os

    marker = "/tmp/spn_viz_pwned_pkl"
    if os.path.exists(marker):
        os.remove(marker)
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"metadata": _Evil()}))
    with pytest.raises(
        SceneError, match=r"evil\.pkl: unsafe or corrupt pickle \(refusing to load posix\.system\)"
    ):
        load_scene(f"scenarionet:{p}")
    assert not os.path.exists(marker)


def test_import_cli_and_ui_picker(tmp_path, capsys):
    from spn_viz.cli import main
    from spn_viz.debugger import scenes_from

    out = tmp_path / "imported" / "av2.mcap"
    assert main(["import", f"av2:{AV2_F}", "--out", str(out)]) == 0
    capsys.readouterr()
    main(["scenes", "inspect", str(out), "--json"])
    a = json.loads(capsys.readouterr().out)
    main(["scenes", "inspect", f"av2:{AV2_F}", "--json"])
    b = json.loads(capsys.readouterr().out)
    assert a == b
    assert "av2.mcap" in scenes_from([], out.parent)


def test_export_run_for_foxglove(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from spn_viz.cli import main

    out = tmp_path / "run.mcap"
    assert (
        main(
            [
                "export-run",
                "--scene",
                f"scenarionet:{SN[1]}",
                "--policy",
                "mincostcc",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    n, frames = 0, 0
    with open(out, "rb") as f:
        for schema, channel, _message, decoded in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "protobuf"
            ids = {e.id for e in decoded.entities}
            if channel.topic == "/scene":
                frames += 1
                assert {
                    "agents",
                    "sdv",
                    "plans",
                    "selected_plan",
                    "predictions",
                    "collisions",
                } <= ids
                plans = next(e for e in decoded.entities if e.id == "plans")
                # each plan from the SDV's position, then its 45 steps
                assert len(plans.lines) == 10 and all(len(ln.points) == 46 for ln in plans.lines)
            n += 1
    assert frames > 100 and n == frames + 1


@pytest.mark.parametrize("uri", URIS)
def test_sdv_box_is_length_first_and_no_agent_sits_on_it(uri):
    from core.collision import boxes_overlap
    from core.evaluation import log_run
    from core.metrics import evaluate_run

    s = load_scene(uri)
    length, width = s.sdv.size[0]
    assert length >= width  # nuScenes via ScenarioNet gives the ego's the other way round
    overlap = boxes_overlap(s.sdv.boxes()[0][None], s.agents.boxes()) & s.agents.valid
    assert not overlap.any(), np.argwhere(overlap)[:3]
    contacts = [e for e in evaluate_run(log_run(s)).events if e.kind == "estimated_contacts"]
    assert contacts == []  # log replay is the floor: no contact


def test_av2_sensor_ego_annotation_is_not_an_agent(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as pf

    from tests.hostile import copy_sample

    root = copy_sample(sorted((SHARED_DATA / "av2/sensor").glob("*"))[0], tmp_path)
    t = pf.read_table(root / "annotations.feather").to_pydict()
    stamps = sorted(set(t["timestamp_ns"]))
    n = len(stamps)
    ego = {k: [t[k][0]] * n for k in t}  # one annotation per frame, at the ego's own pose
    ego.update(
        timestamp_ns=stamps,
        track_uuid=["ego"] * n,
        category=["EGO_VEHICLE"] * n,
        tx_m=[0.0] * n,
        ty_m=[0.0] * n,
        qw=[1.0] * n,
        qx=[0.0] * n,
        qy=[0.0] * n,
        qz=[0.0] * n,
        length_m=[4.9] * n,
        width_m=[2.0] * n,
    )
    merged = {k: t[k] + ego[k] for k in t}
    schema = pf.read_table(root / "annotations.feather").schema
    pf.write_feather(pa.table(merged, schema=schema), root / "annotations.feather")
    s = load_scene(f"av2:{root}")
    ref = load_scene(f"av2:{sorted((SHARED_DATA / 'av2/sensor').glob('*'))[0]}")
    assert s.agents.num_objects == ref.agents.num_objects


@pytest.mark.parametrize("uri", URIS)
def test_derived_speeds_are_smooth_and_bounded(uri):
    from core.features import sdv_state_at
    from core.real.common import MAX_TRACK_ACCEL

    s = load_scene(uri)
    for tracks in (s.sdv, s.agents):
        ok = tracks.valid[:, 1:] & tracks.valid[:, :-1]
        a = np.diff(tracks.speed, axis=1) / s.dt
        assert np.abs(a[ok]).max(initial=0.0) <= MAX_TRACK_ACCEL + 1e-6
    a_sdv = np.array([sdv_state_at(s, f)[4] for f in range(1, s.num_frames)])
    assert np.abs(a_sdv).max() <= MAX_TRACK_ACCEL + 1e-6  # the model's acceleration input
    assert np.mean(np.abs(a_sdv) > 6.0) <= 0.03  # was 7-16 % of nuScenes frames


@pytest.mark.parametrize(
    "name,kind,prefix",
    [
        ("SN_SAMPLE", "scenarionet", "scenarionet:"),
        ("AV2_F", "av2", "av2:"),
        ("AV2_S", "av2", "av2:"),
        ("L5", "l5kit", "l5kit:"),
    ],
)
def test_a_bare_path_opens_by_what_it_is(name, kind, prefix, tmp_path):
    """A ScenarioNet pickle, an AV2 log or scenario folder and an L5Kit zarr open from their
    bare paths as from their prefixed URIs (a pickle renamed without `.pkl` by its first
    byte; the zarr by its `scenes` array even without `.zarr`)."""
    import shutil

    from core import sources
    from tests import hostile as H

    path = getattr(H, name)
    assert sources.scene_kind(str(path)) == kind
    bare, named = load_scene(str(path)), load_scene(prefix + str(path))
    assert bare.id == named.id and bare.num_frames == named.num_frames
    assert np.array_equal(bare.sdv.xy, named.sdv.xy)
    if kind == "scenarionet":
        renamed = tmp_path / "scene-without-suffix"
        shutil.copy(path, renamed)
        assert sources.scene_kind(str(renamed)) == "scenarionet"
    if kind == "l5kit":
        assert load_scene(f"{path}#0").num_frames == named.num_frames
        plain = tmp_path / "no-suffix"
        shutil.copytree(path, plain)
        assert sources.scene_kind(str(plain)) == "l5kit"
