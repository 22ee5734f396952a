"""MCAP scene logs: exact round trip, atomic writes, and every kind of bad input."""

import json
import math
import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from core import SceneError, load_scene
from core.scene_log import read_scene, write_scene
from tests.conftest import scene
from tests.test_synth import _arrays


@pytest.mark.parametrize("seed", [0, 1, 4, 7])
def test_round_trip_is_exact(tmp_path, seed):
    s = scene(seed)
    path = write_scene(s, tmp_path / "s.mcap")
    r = load_scene(str(path))
    assert (r.id, r.dt, r.source, r.num_frames) == (s.id, s.dt, s.source, s.num_frames)
    a, b = _arrays(s), _arrays(r)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        assert a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k]), k


def test_any_mcap_reader_sees_schemas_and_topics(tmp_path):
    path = write_scene(scene(2), tmp_path / "s.mcap")
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(topics) == {"/scene", "/map", "/frame"}
    for schema in topics.values():
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object"
    assert summary.statistics.channel_message_counts  # indexed, chunked
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)


def test_interrupted_export_leaves_nothing(tmp_path, monkeypatch):
    s = scene(3)
    target = tmp_path / "out.mcap"
    import core.scene_log as sl

    def boom(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(sl.Writer, "finish", boom)
    with pytest.raises(KeyboardInterrupt):
        write_scene(s, target)
    assert list(tmp_path.iterdir()) == []


def test_export_replaces_existing_file_atomically(tmp_path):
    target = tmp_path / "out.mcap"
    write_scene(scene(3), target)
    write_scene(scene(4), target)
    assert read_scene(target).id == scene(4).id
    assert oct(os.stat(target).st_mode & 0o777) == "0o644"


def test_missing_file(tmp_path):
    with pytest.raises(SceneError, match=r"nope\.mcap: no such file$"):
        load_scene(str(tmp_path / "nope.mcap"))


def test_not_an_mcap(tmp_path):
    p = tmp_path / "text.mcap"
    p.write_text("hello, not a log\n")
    with pytest.raises(SceneError, match="not an MCAP file"):
        load_scene(str(p))


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_mcap(tmp_path, keep):
    full = write_scene(scene(5), tmp_path / "full.mcap").read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(full[: int(len(full) * keep)])
    with pytest.raises(
        SceneError, match=r"cut\.mcap: (truncated or corrupt MCAP|.*frames.*truncated)"
    ):
        load_scene(str(p))


def test_mcap_with_another_schema(tmp_path):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.Log", "jsonschema", b'{"type": "object"}')
        ch = w.register_channel("/log", "json", sid)
        w.add_message(ch, 0, b'{"message": "hi"}', 0)
        w.finish()
    with pytest.raises(
        SceneError, match=r"other\.mcap: topic '/log' with schema 'foxglove.Log' is not an spn-viz"
    ):
        load_scene(str(p))


def _rewrite(tmp_path, s, edit):
    """Write `s`, then rewrite it with `edit(topic, dict)` applied to each message."""
    from tests.hostile import rewrite

    return rewrite(write_scene(s, tmp_path / "src.mcap"), tmp_path / "edited.mcap", edit)


def test_nan_positions_in_file(tmp_path):
    def edit(topic, d):
        if topic == "/frame" and d["frame"] == 7:
            d["agents"]["xy"][0][0] = math.nan
        return d

    p = _rewrite(tmp_path, scene(6), edit)
    with pytest.raises(SceneError, match=r"edited\.mcap: agents\.xy: non-finite value"):
        load_scene(str(p))


def test_zero_frames_in_file(tmp_path):
    def edit(topic, d):
        if topic == "/scene":
            d["num_frames"] = 0
        return None if topic == "/frame" else d

    p = _rewrite(tmp_path, scene(6), edit)
    with pytest.raises(SceneError, match=r"edited\.mcap: .*num_frames 0 is not in 1\.\."):
        load_scene(str(p))


def test_unknown_scheme_and_bad_synth_uris():
    with pytest.raises(SceneError, match=r"^waymo:abc: unknown scene source 'waymo'"):
        load_scene("waymo:abc")
    with pytest.raises(SceneError, match="seed must be ASCII digits"):
        load_scene("synth:abc")
    with pytest.raises(SceneError, match="unknown family"):
        load_scene("synth:1?family=highway")
    with pytest.raises(SceneError, match="unknown parameter 'fam'"):
        load_scene("synth:1?fam=cut_in")


def test_synth_uri_with_family():
    s = load_scene("synth:12?family=cut_in")
    assert s.id == "synth-000012-cut_in"
