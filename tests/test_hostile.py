"""Hostile and broken inputs (issue: no file outside its folder, bounded memory, checked
CRCs, one-line errors everywhere). A test per defect, and every bad input through the CLI:
one `error:` line on stderr, exit 1, within 10 s, nothing written and nothing changed."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import resource
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.writer import CompressionType
from safetensors.torch import save_file

from core import CheckpointError, SceneError, load_scene
from core.checkpoint import OPTIMIZER_PREFIX, PRETRAINED, load_model, read_checkpoint
from core.fileio import STALE_TMP_S, output_file
from core.real.safe_pickle import RestrictedUnpickler, count_elements
from core.scene_log import read_scene, write_scene
from spn_viz.cli import main
from tests import hostile as H
from tests.conftest import SHARED_DATA

needs_data = pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"no real data at {SHARED_DATA}")


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def craft_checkpoint(path: Path, config=None, tensors=None) -> Path:
    """The shipped checkpoint with its config and tensors edited."""
    ts, meta = read_checkpoint(PRETRAINED)
    if config:
        meta["config"].update(config)
    if tensors:
        ts = tensors(ts)
    save_file(ts, str(path), metadata={"spn_viz": json.dumps(meta)})
    return path


# --- 1. paths from untrusted data ----------------------------------------------------------


@pytest.mark.parametrize("bad", ["../x", "/etc/x", "a/b", ".hidden", "", "x" * 129, "a\x00b", "é"])
def test_scene_ids_are_restricted(tmp_path, bad):
    s = H.small_scene().replace(id=bad)
    with pytest.raises(SceneError, match="^id: "):
        s.validate()
    with pytest.raises(SceneError):
        write_scene(s, tmp_path / "s.mcap")
    assert list(tmp_path.iterdir()) == []


def test_a_crafted_scene_id_is_refused_when_read(tmp_path):
    src = write_scene(H.small_scene(), tmp_path / "src.mcap")
    p = H.rewrite(
        src, tmp_path / "evil.mcap", lambda t, d: {**d, "id": "../../evil"} if t == "/scene" else d
    )
    with pytest.raises(SceneError, match=r"evil\.mcap: id: '\.\./\.\./evil' is not a scene id"):
        read_scene(p)


def test_output_names_from_data_stay_in_their_folder(tmp_path):
    for stem in ["../../x", "/abs/path", "a/../../b", "..", "", "ok-name_1.2"]:
        out = output_file(tmp_path / "rec", stem, ".rrd")
        assert (
            out.parent == tmp_path / "rec" and "/" not in out.name and not out.name.startswith(".")
        )
    assert output_file(tmp_path, "ok-name_1.2", ".rrd").name == "ok-name_1.2.rrd"


@needs_data
def test_scenarionet_ids_become_safe_names(tmp_path):
    d = H.scenarionet_dict()
    d["id"] = "../../../tmp/pwned"
    s = load_scene(f"scenarionet:{H.write_pickle(d, tmp_path / 's.pkl')}")
    assert "/" not in s.id and not s.id.startswith(".") and s.validate()


# --- 2. small inputs that would exhaust memory -------------------------------------------


@pytest.mark.parametrize(
    "config, message",
    [
        ({"enc_layers": 10_000_000}, "enc_layers must be an integer in 1..32"),
        ({"d_model": 10**9}, "d_model must be an integer in 1..4096"),
        ({"sdv_horizon": 10**8}, "sdv_horizon must be 45"),
        ({"heads": 0}, "heads must be an integer in 1..64"),
        ({"point_dim": -8}, "point_dim must be an integer in 1..4096"),
        ({"num_plans": 2.5}, "num_plans must be an integer"),
        ({"d_model": 4096, "ffn": 4096, "enc_layers": 32, "dec_layers": 32}, "more than the limit"),
    ],
)
def test_checkpoint_configs_are_bounded_before_building(tmp_path, config, message):
    p = craft_checkpoint(tmp_path / "c.safetensors", config)
    before, t0 = _maxrss_mb(), time.time()
    with pytest.raises(CheckpointError, match=message):
        load_model(p)
    assert time.time() - t0 < 5 and _maxrss_mb() - before < 300


def test_checkpoint_int_weights_are_refused(tmp_path):
    p = craft_checkpoint(
        tmp_path / "c.safetensors", tensors=lambda ts: {k: v.to(torch.int64) for k, v in ts.items()}
    )
    with pytest.raises(CheckpointError, match=r"is torch\.int64, the model needs torch\.float32"):
        load_model(p)


@needs_data
def test_billion_laughs_pickle_is_refused_quickly(tmp_path):
    p = H.billion_laughs(tmp_path / "laughs.pkl")
    assert p.stat().st_size < 3 * 2**20
    before, t0 = _maxrss_mb(), time.time()
    with pytest.raises(SceneError, match=r"laughs\.pkl: more than 10000000 elements reachable"):
        load_scene(f"scenarionet:{p}")
    assert time.time() - t0 < 5 and _maxrss_mb() - before < 300


def test_element_count_counts_shared_objects_each_time_and_stops_at_cycles():
    x = [1.0, 2.0]
    assert count_elements([x, x, [x]], 100) == 3 + 2 + 2 + (1 + 2)
    assert count_elements({"a": np.zeros((3, 4)), "b": (1, 2)}, 100) == 2 + 12 + 2
    loop: list = []
    loop.append(loop)
    assert count_elements(loop, 100) == 101


def test_an_array_reconstructor_cannot_allocate_beyond_the_limit():
    import pickletools  # noqa: F401  (the hand-made opcodes below follow its notation)

    # numpy.core.multiarray._reconstruct(ndarray, (10**12,), b'b')
    evil = (
        b"\x80\x04cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n"
        b"\x8a\x06\x00\x10\xa5\xd4\xe8\x00\x85C\x01b\x87R."
    )
    with pytest.raises(pickle.UnpicklingError, match="beyond the limit"):
        RestrictedUnpickler(__import__("io").BytesIO(evil)).load()


def test_zstd_bomb_and_lying_chunks_are_refused_before_decompressing(tmp_path):
    bomb, lie = H.zstd_bomb(tmp_path), H.lying_chunk(tmp_path)
    assert bomb.stat().st_size < 100_000 and lie.stat().st_size < 100_000
    before = _maxrss_mb()
    with pytest.raises(SceneError, match=r"bomb\.mcap: .*more than the limit of 67108864 bytes"):
        read_scene(bomb)
    with pytest.raises(
        SceneError, match=r"lie\.mcap: .*a chunk holds 1025 bytes, its header says 1024"
    ):
        read_scene(lie)
    assert _maxrss_mb() - before < 100


# --- 3. silent corruption ------------------------------------------------------------------


def _flip_a_digit(data: bytes, number: str) -> bytes:
    i = data.index(number.encode())
    j = i + len(number) - 1
    return data[:j] + (b"7" if data[j : j + 1] != b"7" else b"3") + data[j + 1 :]


def test_one_flipped_digit_is_caught_by_the_crc(tmp_path):
    s = H.small_scene()
    src = write_scene(s, tmp_path / "src.mcap")
    plain = H.rewrite(src, tmp_path / "plain.mcap", lambda t, d: d, CompressionType.NONE)
    assert read_scene(plain).id == s.id
    x = repr(float(s.agents.xy[0, 5, 0]))
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(_flip_a_digit(plain.read_bytes(), x))
    with pytest.raises(SceneError, match=r"flipped\.mcap: .*CRC"):
        read_scene(bad)


def test_flips_in_compressed_chunks_never_load_changed_data(tmp_path):
    s = H.small_scene()
    data = write_scene(s, tmp_path / "src.mcap").read_bytes()
    (chunk,) = [r for r in H.records(tmp_path / "src.mcap") if type(r).__name__ == "Chunk"]
    start = data.index(chunk.data)
    rng = np.random.default_rng(0)
    for k, pos in enumerate(rng.integers(start, start + len(chunk.data), 40)):
        bad = bytearray(data)
        bad[pos] ^= 1 << int(rng.integers(8))
        p = tmp_path / f"f{k}.mcap"
        p.write_bytes(bytes(bad))
        with pytest.raises(SceneError):
            read_scene(p)


# --- 6. training checkpoints are one atomic unit -----------------------------------------


def test_training_checkpoint_is_one_file_and_resume_repairs_a_lagging_json(tmp_path):
    from core.training import TrainConfig, train
    from tests.test_training import TINY

    out = tmp_path / "run"
    train(TrainConfig(**TINY), out, log=lambda *_: None)
    assert sorted(p.name for p in out.iterdir()) == ["last.json", "last.safetensors"]
    tensors, meta = read_checkpoint(out / "last.safetensors")
    assert any(k.startswith(OPTIMIZER_PREFIX) for k in tensors) and "optimizer" in meta
    load_model(out / "last.safetensors")  # a model ignores the optimizer's tensors
    # a kill between the two renames leaves the side JSON one epoch behind the weights
    side = json.loads((out / "last.json").read_text())
    (out / "last.json").write_text(json.dumps({**side, "epoch": 0}))
    logs: list[str] = []
    train(TrainConfig(**dict(TINY, epochs=2)), out, log=logs.append)
    assert any("lagged behind the weights" in m for m in logs)
    assert json.loads((out / "last.json").read_text())["epoch"] == 2


def test_resuming_from_weights_without_optimizer_state_says_so(tmp_path):
    from core.training import TrainConfig, train
    from tests.test_training import TINY

    out = tmp_path / "run"
    out.mkdir()
    model, _ = load_model(PRETRAINED)
    from core.checkpoint import save_checkpoint

    save_checkpoint(out / "last.safetensors", model, {"epoch": 1})
    cfg = TrainConfig(**dict(TINY, config="small"))
    with pytest.raises(CheckpointError, match="holds no optimizer state"):
        train(cfg, out, log=lambda *_: None)


# --- 8. smaller ----------------------------------------------------------------------------


def test_stale_temporary_files_are_swept_on_the_next_write(tmp_path):
    stale = tmp_path / ".s.mcap.spn-viz-ab12cd34.tmp"
    fresh = tmp_path / ".s.mcap.spn-viz-ef56gh78.tmp"
    other = tmp_path / ".notes.tmp"
    theirs = tmp_path / ".budget.2023_Q4x.tmp"  # a user's file of the old pattern
    for p in (stale, fresh, other, theirs):
        p.write_bytes(b"half a file")
    old = time.time() - STALE_TMP_S - 60
    for p in (stale, other, theirs):
        os.utime(p, (old, old))
    write_scene(H.small_scene(), tmp_path / "s.mcap")
    assert not stale.exists() and fresh.exists() and other.exists() and theirs.exists()


@needs_data
@pytest.mark.parametrize("protocol", [2, 3, 5])
def test_numpy_pickles_of_every_protocol_load(tmp_path, protocol):
    d = H.scenarionet_dict()
    ref = load_scene(f"scenarionet:{H.SN_SAMPLE}")
    s = load_scene(f"scenarionet:{H.write_pickle(d, tmp_path / 'p.pkl', protocol)}")
    assert np.array_equal(s.agents.xy, ref.agents.xy) and np.array_equal(s.sdv.xy, ref.sdv.xy)


@needs_data
def test_defaultdicts_load_and_their_factory_is_restricted(tmp_path):
    import collections

    d = H.scenarionet_dict()
    d["tracks"] = collections.defaultdict(dict, d["tracks"])
    s = load_scene(f"scenarionet:{H.write_pickle(d, tmp_path / 'w.pkl')}")
    assert s.agents.num_objects > 0
    evil = pickle.dumps(collections.defaultdict(os.getcwd))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        RestrictedUnpickler(__import__("io").BytesIO(evil)).load()


# --- every bad input through the command line --------------------------------------------


def _mcap_case(edit):
    def make(tmp: Path) -> Path:
        src = write_scene(H.small_scene(), tmp / "src.mcap")
        return H.rewrite(src, tmp / "bad.mcap", edit)

    return make


def _scene_edit(**changes):
    return _mcap_case(lambda t, d: {**d, **changes} if t == "/scene" else d)


def _frame_edit(fn):
    return _mcap_case(lambda t, d: fn(d) if t == "/frame" else d)


def _corrupt_chunk(tmp: Path) -> Path:
    p = write_scene(H.small_scene(), tmp / "src.mcap")
    data = bytearray(p.read_bytes())
    (chunk,) = [r for r in H.records(p) if type(r).__name__ == "Chunk"]
    i = bytes(data).index(chunk.data) + len(chunk.data) // 2
    data[i : i + 8] = b"\xff" * 8
    out = tmp / "bad.mcap"
    out.write_bytes(bytes(data))
    return out


def _dup_frame(d):
    return {**d, "frame": 5} if d["frame"] == 4 else d  # frame 4 lost, frame 5 twice


def _one_frame(tmp: Path) -> Path:
    s = H.small_scene(frames=1)
    return write_scene(s, tmp / "one.mcap")


def _sizes(value):
    def edit(t, d):
        if t == "/scene":
            d["agents"]["size"][0] = [value, value]
        return d

    return _mcap_case(edit)


def _pickle_case(edit):
    def make(tmp: Path) -> Path:
        d = H.scenarionet_dict()
        edit(d)
        return H.write_pickle(d, tmp / "bad.pkl")

    return make


def _first_track(d):
    return d["tracks"][next(iter(d["tracks"]))]


def _sn_neg_size(d):
    st = _first_track(d)["state"]
    st["length"] = -np.abs(np.asarray(st["length"]))


def _evil_pickle(tmp: Path) -> Path:
    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp}/pwned",))

    return H.write_pickle({"metadata": Evil()}, tmp / "evil.pkl")


def _zarr_case(array, edit):
    def make(tmp: Path) -> Path:
        root = H.copy_sample(H.L5, tmp)
        edit(root / array)
        return root

    return make


def _zarray(fn):
    return lambda d: H.edit_json(d / ".zarray", fn)


def _chunk_dir(d: Path):
    (d / "0").unlink()
    (d / "0").mkdir()


def _without(key):
    def fn(m):
        del m[key]
        return m

    return fn


def _missing_field(m):
    m["dtype"] = [["centre", *f[1:]] if f[0] == "centroid" else f for f in m["dtype"]]
    return m


def _av2_case(src, edit):
    def make(tmp: Path) -> Path:
        root = H.copy_sample(src, tmp)
        edit(root)
        return root

    return make


def _av2_map(fn):
    def edit(root: Path):
        (m,) = root.glob("log_map_archive_*.json")
        H.edit_json(m, fn)

    return edit


def _no_lane_id(m):
    for lane in m["lane_segments"].values():
        del lane["id"]
        break
    return m


def _av_nan(root: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    (f,) = root.glob("scenario_*.parquet")
    t = pq.read_table(f).to_pydict()
    x = [float("nan") if tid == "AV" else v for tid, v in zip(t["track_id"], t["position_x"])]
    t["position_x"] = x
    pq.write_table(pa.table(t), f)


def _sensor_missing_column(root: Path):
    import pyarrow.feather as pf

    t = pf.read_table(root / "annotations.feather")
    pf.write_feather(t.drop(["length_m"]), root / "annotations.feather")


def _checkpoint_case(config=None, tensors=None):
    return lambda tmp: craft_checkpoint(tmp / "c.safetensors", config, tensors)


def _a_dir(tmp: Path) -> Path:
    (tmp / "adir").mkdir()
    return tmp / "adir"


def _not_states(tmp: Path) -> Path:
    (tmp / "s.npz").write_bytes(b"PK\x03\x04 not a zip")
    return tmp / "s.npz"


def _a_file(tmp: Path) -> Path:
    (tmp / "afile").write_text("keep me")
    return tmp / "afile"


ERROR_IN = {
    # scene files given to `scenes inspect`
    "corrupt zstd chunk": (_corrupt_chunk, "corrupt"),
    "num_frames not a number": (_scene_edit(num_frames="abc"), "num_frames"),
    "no dtypes": (
        _mcap_case(
            lambda t, d: {k: v for k, v in d.items() if k != "dtypes"} if t == "/scene" else d
        ),
        "dtypes",
    ),
    "id not a string": (_scene_edit(id=42), "id"),
    "frame without sdv": (_frame_edit(lambda d: {k: v for k, v in d.items() if k != "sdv"}), "sdv"),
    "frame index a string": (
        _frame_edit(lambda d: {**d, "frame": str(d["frame"])}),
        "integer frame",
    ),
    "duplicated frame": (
        _mcap_case(lambda t, d: _dup_frame(d) if t == "/frame" else d),
        "repeated",
    ),
    "dt 1e-300": (_scene_edit(dt=1e-300), "dt: must be a float in"),
    "dt negative": (_scene_edit(dt=-0.1), "dt: must be a float in"),
    "size 1e300": (_sizes(1e300), "beyond the limit"),
    "size negative": (_sizes(-2.0), "must be > 0"),
    "position 1e300": (
        _frame_edit(lambda d: {**d, "sdv": {**d["sdv"], "xy": [[1e300, 0.0]]}}),
        "beyond the limit",
    ),
    "zstd bomb": (H.zstd_bomb, "more than the limit"),
    "lying chunk": (H.lying_chunk, "header says"),
    "crafted id": (_scene_edit(id="../../evil"), "is not a scene id"),
}


def _inspect(make):
    return lambda tmp: ["scenes", "inspect", str(make(tmp))]


CASES: dict[str, tuple] = {name: (_inspect(m), msg) for name, (m, msg) in ERROR_IN.items()}
CASES.update(
    {
        # runs need two frames
        "record a one-frame scene": (
            lambda t: ["record", "--scene", str(_one_frame(t))],
            "a run needs at least 2",
        ),
        "eval a one-frame scene": (
            lambda t: ["eval", "--scenes", str(_one_frame(t))],
            "a run needs at least 2",
        ),
        "export-run a one-frame scene": (
            lambda t: ["export-run", "--scene", str(_one_frame(t)), "--out", str(t / "o.mcap")],
            "a run needs at least 2",
        ),
        "record a crafted id": (
            lambda t: ["record", "--scene", str(_scene_edit(id="../../evil")(t))],
            "is not a scene id",
        ),
        # policies
        "fixed:99": (
            lambda t: ["record", "--scene", "synth:1", "--policy", "fixed:99"],
            "there is no 99",
        ),
        "mincostcc:nan": (
            lambda t: ["record", "--scene", "synth:1", "--policy", "mincostcc:nan"],
            "finite number >= 0",
        ),
        "mincostcc:inf": (
            lambda t: ["eval", "--scenes", "synth:1", "--policies", "mincostcc:inf"],
            "finite number >= 0",
        ),
        "mincostcc:-1": (
            lambda t: [
                "export-run",
                "--scene",
                "synth:1",
                "--policy",
                "mincostcc:-1",
                "--out",
                str(t / "o.mcap"),
            ],
            "finite number >= 0",
        ),
        "policies ,,,": (
            lambda t: ["eval", "--scenes", "synth:1", "--policies", ",,,"],
            "names no policy",
        ),
        "scenes ,,,": (lambda t: ["eval", "--scenes", ",,,"], "names no scene"),
        # URIs
        "synth: 42": (lambda t: ["scenes", "inspect", "synth: 42"], "ASCII digits"),
        "synth:4_2": (lambda t: ["scenes", "inspect", "synth:4_2"], "ASCII digits"),
        "synth non-ASCII digits": (lambda t: ["scenes", "inspect", "synth:４２"], "ASCII digits"),
        "family twice": (
            lambda t: ["scenes", "inspect", "synth:1?family=cut_in&family=curved_road"],
            "family is given 2 times",
        ),
        "seeds 4_2..9": (
            lambda t: ["scenes", "generate", "--seeds", "4_2..9", "--out", str(t / "g")],
            "ASCII digits",
        ),
        # training options
        "train --batch-size 0": (
            lambda t: ["train", "--out", str(t / "r"), "--batch-size", "0"],
            "--batch-size 0",
        ),
        "train --lr nan": (lambda t: ["train", "--out", str(t / "r"), "--lr", "nan"], "--lr nan"),
        "train --epochs -1": (
            lambda t: ["train", "--out", str(t / "r"), "--epochs", "-1"],
            "--epochs -1",
        ),
        "train --min-winner-share nan": (
            lambda t: ["train", "--out", str(t / "r"), "--min-winner-share", "nan"],
            "--min-winner-share nan",
        ),
        "train --min-winner-share 0.5": (
            lambda t: ["train", "--out", str(t / "r"), "--min-winner-share", "0.5"],
            "[0, 0.1]",
        ),
        "train --lateral-weight 0": (
            lambda t: ["train", "--out", str(t / "r"), "--lateral-weight", "0"],
            "--lateral-weight 0",
        ),
        "train --dagger-policy bogus": (
            lambda t: [
                "train",
                "--out",
                str(t / "r"),
                "--dagger",
                "pretrained",
                "--dagger-policy",
                "bogus",
            ],
            "unknown policy 'bogus'",
        ),  # fmt: skip
        "train --dagger-policy ''": (
            lambda t: [
                "train",
                "--out",
                str(t / "r"),
                "--dagger",
                "pretrained",
                "--dagger-policy",
                "",
            ],
            "unknown policy ''",
        ),
        "train --real-repeat 0": (
            lambda t: ["train", "--out", str(t / "r"), "--real-repeat", "0"],
            "--real-repeat 0",
        ),
        "train --real-scene of a file that is not there": (
            lambda t: ["train", "--out", str(t / "r"), "--real-scene", f"av2:{t / 'nothing'}"],
            "nothing",
        ),
        "train --family-scenes of an unknown family": (
            lambda t: ["train", "--out", str(t / "r"), "--family-scenes", "car_park:0..10"],
            "--family-scenes car_park:0..10: expected NAME:A..B",
        ),
        "train --family-scenes with seeds backwards": (
            lambda t: ["train", "--out", str(t / "r"), "--family-scenes", "parking_lot:10..2"],
            "--family-scenes 10..2: need 0 <= A < B",
        ),
        "train --dagger-retime without --dagger": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-retime"],
            "needs --dagger",
        ),
        "train --dagger-safe without --dagger": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-safe"],
            "--dagger-safe labels DAgger states: it needs --dagger",
        ),
        "train --dagger-clearance without --dagger-safe": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-clearance", "0.3"],
            "--dagger-clearance holds --dagger-safe's labels: it needs --dagger-safe",
        ),
        "train --dagger-hold without --dagger-safe": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-hold"],
            "--dagger-hold labels as --dagger-safe does: it needs --dagger-safe",
        ),
        "train --dagger-brake without --dagger-safe": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-brake"],
            "--dagger-brake labels as --dagger-safe does: it needs --dagger-safe",
        ),
        "train --dagger-brake-moving without --dagger-brake": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-brake-moving"],
            "--dagger-brake-moving keeps some brake labels: it needs --dagger-brake",
        ),
        "train --dagger-real without --real-scene": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger", "pretrained", "--dagger-real"],
            "--dagger-real drives the real scenes: it needs --dagger and --real-scene",
        ),
        "train --dagger-leave without --dagger-retime": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-leave"],
            "--dagger-leave changes --dagger-retime's labels: it needs --dagger-retime",
        ),
        "train --dagger-ahead without --dagger-safe": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-retime", "--dagger-ahead"],
            "--dagger-ahead labels near and far states with --dagger-retime's drive, held to "
            "--dagger-safe's checks: it needs both",
        ),
        "train --dagger-ahead-keep without --dagger-ahead": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-ahead-keep"],
            "--dagger-ahead-keep changes --dagger-ahead's labels: it needs --dagger-ahead",
        ),
        "train --dagger-also without --dagger": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-also", str(t / "s.npz")],
            "--dagger-also adds to a DAgger round: it needs --dagger CHECKPOINT",
        ),
        "train --dagger-also of a file that is not a states file": (
            lambda t: [
                "train",
                "--out",
                str(t / "r"),
                "--dagger",
                "pretrained",
                "--dagger-also",
                str(_not_states(t)),
            ],
            "s.npz: not a readable DAgger states file",
        ),
        "train --dagger-clearance nan": (
            lambda t: ["train", "--out", str(t / "r"), "--dagger-clearance", "nan"],
            "--dagger-clearance nan: must be in 0..2 m",
        ),
        "mincostcc margin 5 m": (
            lambda t: ["eval", "--scenes", "synth:1", "--policies", "mincostcc:0.05:5"],
            "MARGIN must be",
        ),
        # servers
        "serve --port 70000": (lambda t: ["serve", "--port", "70000"], "1..65535"),
        "serve --port -5": (lambda t: ["serve", "--port", "-5"], "1..65535"),
        "serve --host 999.1.1.1": (lambda t: ["serve", "--host", "999.1.1.1"], "not a valid IPv4"),
        "serve --host a name that does not resolve": (
            lambda t: ["serve", "--host", "no-such-host.invalid"],
            "resolve",
        ),
        "eval --jobs 100000": (
            lambda t: ["eval", "--scenes", "synth:1", "--jobs", "100000"],
            "--jobs 100000: must be in 1..64",
        ),
        "eval a trillion scenes": (
            lambda t: ["eval", "--scenes", "synth:0..100000000000"],
            "more than 1000000",
        ),
        "record --serve --port 99999": (
            lambda t: ["record", "--scene", "synth:1", "--serve", "--port", "99999"],
            "1..65535",
        ),
        # usage errors
        "missing option": (lambda t: ["record"], "give --scene URI or --scenes LIST"),
        "unknown option": (lambda t: ["scenes", "inspect", "synth:1", "--bogus"], "No such option"),
        # checkpoints
        "checkpoint heads=0": (
            lambda t: ["model", "info", "--checkpoint", str(_checkpoint_case({"heads": 0})(t))],
            "heads must be",
        ),
        "checkpoint negative dims": (
            lambda t: [
                "model",
                "info",
                "--checkpoint",
                str(_checkpoint_case({"d_model": -128})(t)),
            ],
            "d_model must be",
        ),
        "checkpoint enc_layers 1e7": (
            lambda t: [
                "eval",
                "--scenes",
                "synth:1",
                "--checkpoint",
                str(_checkpoint_case({"enc_layers": 10**7})(t)),
            ],
            "enc_layers must be",
        ),
        "checkpoint int64": (
            lambda t: [
                "record",
                "--scene",
                "synth:1",
                "--checkpoint",
                str(_checkpoint_case(tensors=lambda ts: {k: v.long() for k, v in ts.items()})(t)),
            ],
            "torch.int64",
        ),
        "checkpoint is a directory": (
            lambda t: ["model", "info", "--checkpoint", str(_a_dir(t))],
            "is a directory",
        ),
        "checkpoint is a pickle": (
            lambda t: ["model", "info", "--checkpoint", str(_evil_pickle(t))],
            "is a pickle",
        ),
    }
)
for cmd in ("export", "import", "record", "eval", "generate", "train"):
    for where, make_out, msg in (
        ("a directory", _a_dir, "is a directory|is a file, not a folder|cannot"),
        ("under a file", lambda t: _a_file(t) / "x.out", "is a file"),
        ("unwritable", lambda t: Path("/proc/spn-viz-test/x.out"), "cannot"),
    ):

        def args(t, cmd=cmd, make_out=make_out):
            out = str(make_out(t))
            return {
                "export": ["scenes", "export", "synth:1", "--out", out],
                "import": ["import", "synth:1", "--out", out],
                "record": ["record", "--scene", "synth:1", "--out", out],
                "eval": ["eval", "--scenes", "synth:1", "--json", out],
                "generate": ["scenes", "generate", "--seeds", "0..1", "--out", out],
                "train": ["train", "--scenes", "synth:0..1", "--out", out],
            }[cmd]

        if cmd in ("generate", "train") and where == "a directory":
            continue  # their --out is a folder
        CASES[f"{cmd} --out {where}"] = (args, msg)

# the real samples' cases: collected always, skipped (with why) without ../shared/data
DATA_CASES = dict(
    {
        "zarr chunks [0]": (
            lambda t: [
                "scenes",
                "inspect",
                f"l5kit:{_zarr_case('frames', _zarray(lambda m: {**m, 'chunks': [0]}))(t)}",
            ],
            "chunks",
        ),
        "zarr missing shape": (
            lambda t: [
                "scenes",
                "inspect",
                f"l5kit:{_zarr_case('frames', _zarray(_without('shape')))(t)}",
            ],
            "malformed",
        ),
        "zarr unknown codec": (
            lambda t: [
                "scenes",
                "inspect",
                f"l5kit:{_zarr_case('frames', _zarray(lambda m: {**m, 'compressor': {'id': 'nope'}}))(t)}",
            ],
            "compressor",
        ),
        "zarr missing field": (
            lambda t: [
                "scenes",
                "inspect",
                f"l5kit:{_zarr_case('agents', _zarray(_missing_field))(t)}",
            ],
            r"missing fields \['centroid'\]",
        ),
        "zarr chunk is a directory": (
            lambda t: ["scenes", "inspect", f"l5kit:{_zarr_case('frames', _chunk_dir)(t)}"],
            "a directory",
        ),
        "zarr header claims twice the rows": (
            lambda t: [
                "scenes",
                "inspect",
                f"l5kit:{_zarr_case('agents', _zarray(lambda m: {**m, 'shape': [m['shape'][0] * 2]}))(t)}",
            ],
            "missing chunk|holds",
        ),
        "av2 lane without id": (
            lambda t: [
                "scenes",
                "inspect",
                f"av2:{_av2_case(H.AV2_F, _av2_map(_no_lane_id))(t)}",
            ],
            "KeyError: 'id'",
        ),
        "av2 map a list": (
            lambda t: [
                "scenes",
                "inspect",
                f"av2:{_av2_case(H.AV2_F, _av2_map(lambda m: list(m)))(t)}",
            ],
            "not an object",
        ),
        "av2 NaN AV positions": (
            lambda t: ["scenes", "inspect", f"av2:{_av2_case(H.AV2_F, _av_nan)(t)}"],
            "the SDV's track: non-finite positions",
        ),
        "av2 sensor missing column": (
            lambda t: [
                "scenes",
                "inspect",
                f"av2:{_av2_case(H.AV2_S, _sensor_missing_column)(t)}",
            ],
            "missing columns",
        ),
        "scenarionet tracks a list": (
            lambda t: [
                "scenes",
                "inspect",
                f"scenarionet:{_pickle_case(lambda d: d.update(tracks=list(d['tracks'])))(t)}",
            ],
            "tracks is a list",
        ),
        "scenarionet map feature a list": (
            lambda t: [
                "scenes",
                "inspect",
                f"scenarionet:{_pickle_case(lambda d: d['map_features'].update(x=[1, 2]))(t)}",
            ],
            "map_features",
        ),
        "scenarionet light states a string": (
            lambda t: [
                "scenes",
                "inspect",
                f"scenarionet:{_pickle_case(lambda d: d.update(dynamic_map_states='x'))(t)}",
            ],
            "dynamic_map_states",
        ),
        "scenarionet negative sample_rate": (
            lambda t: [
                "scenes",
                "inspect",
                f"scenarionet:{_pickle_case(lambda d: d['metadata'].update(sample_rate=-0.1))(t)}",
            ],
            "sample_rate",
        ),
        "scenarionet huge length": (
            lambda t: [
                "scenes",
                "inspect",
                f"scenarionet:{_pickle_case(lambda d: d.update(length=10**12))(t)}",
            ],
            "length",
        ),
        "scenarionet negative size": (
            lambda t: ["scenes", "inspect", f"scenarionet:{_pickle_case(_sn_neg_size)(t)}"],
            "must be two finite numbers >= 0",
        ),
        "scenarionet billion laughs": (
            lambda t: ["scenes", "inspect", f"scenarionet:{H.billion_laughs(t / 'l.pkl')}"],
            "elements reachable",
        ),
        "scenarionet code-running pickle": (
            lambda t: ["import", f"scenarionet:{_evil_pickle(t)}", "--out", str(t / "o.mcap")],
            "refusing to load posix.system",
        ),
    }
)
CASES.update(DATA_CASES)


def _tree(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=needs_data) if n in DATA_CASES else n for n in sorted(CASES)]
)
def test_bad_input_through_the_cli(name, tmp_path, monkeypatch, capsys):
    make_args, message = CASES[name]
    work = tmp_path / "work"
    work.mkdir()
    args = make_args(work)
    monkeypatch.chdir(work)  # default outputs (recordings/) would land here
    before = _tree(tmp_path)
    capsys.readouterr()
    t0 = time.time()
    code = main(args)
    took = time.time() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1, (name, err)
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "unexpected" not in err[0], err[0]
    import re

    assert re.search(message, err[0]), (message, err[0])
    assert took < 10, took
    assert _tree(tmp_path) == before, "a bad input wrote or changed files"
    assert not (work / "pwned").exists()
