"""Hostile and broken inputs, made on demand in a folder: the material of test_hostile.py
and test_fuzz.py. Real samples are copied from ../shared/data into the test's own temporary
folder before they are broken (never into the repository)."""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from core.real.safe_pickle import RestrictedUnpickler
from core.scene import Scene
from core.scene_log import write_scene
from tests.conftest import SHARED_DATA, scene

MAGIC = b"\x89MCAP0\r\n"
SN_SAMPLE = SHARED_DATA / "scenarionet/nuscenes/sd_nuscenes_v1.0-mini_scene-0916.pkl"
AV2_F = SHARED_DATA / "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_S = SHARED_DATA / "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
L5 = SHARED_DATA / "l5kit/single_scene.zarr"


def small_scene(frames: int = 30, agents: int = 5) -> Scene:
    """A cut of a synthetic scene, small enough to read hundreds of times."""
    s = scene(3)
    keep = np.arange(min(agents, s.agents.num_objects))

    def cut(tr, index=None):
        tr = tr.select(index) if index is not None else tr
        return dataclasses.replace(
            tr,
            xy=tr.xy[:, :frames].copy(),
            yaw=tr.yaw[:, :frames].copy(),
            velocity=tr.velocity[:, :frames].copy(),
            valid=tr.valid[:, :frames].copy(),
        )

    lights = dataclasses.replace(s.lights, state=s.lights.state[:, :frames].copy())
    return s.replace(sdv=cut(s.sdv), agents=cut(s.agents, keep), lights=lights)


def rewrite(
    src: Path, dst: Path, edit, compression=CompressionType.ZSTD, chunk_size: int = 2**20
) -> Path:
    """Copy an MCAP scene log with `edit(topic, dict)` applied to each message (None drops
    it; a list of dicts writes several)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, compression=compression, enable_data_crcs=True, chunk_size=chunk_size)
        w.start()
        chans = {}
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.topic not in chans:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                chans[channel.topic] = w.register_channel(channel.topic, "json", sid)
            out = edit(channel.topic, json.loads(msg.data))
            for data in out if isinstance(out, list) else [] if out is None else [out]:
                w.add_message(
                    chans[channel.topic], msg.log_time, json.dumps(data).encode(), msg.publish_time
                )
        w.finish()
    return dst


def records(path: Path) -> list:
    """The top-level records of an MCAP file, chunks left whole."""
    with open(path, "rb") as f:
        return list(StreamReader(f, emit_chunks=True).records)


def build(recs: list, path: Path) -> Path:
    """An MCAP file from top-level records (CRCs as the records carry them)."""
    b = RecordBuilder()
    for r in recs:
        r.write(b)
    path.write_bytes(MAGIC + b.end() + MAGIC)
    return path


def zstd_bomb(folder: Path) -> Path:
    """A small file whose one chunk claims (truthfully) 80 MB of records."""
    import zstandard

    src = write_scene(small_scene(), folder / "bomb-src.mcap")
    recs = records(src)
    big = b"\x00" * (80 * 2**20)
    chunk = Chunk(
        message_start_time=0,
        message_end_time=0,
        uncompressed_size=len(big),
        uncompressed_crc=0,
        compression="zstd",
        data=zstandard.ZstdCompressor(level=3).compress(big),
    )
    out = [r for r in recs if not isinstance(r, (Chunk, DataEnd, Footer))]
    out += [chunk, DataEnd(0), Footer(0, 0, 0)]
    return build(out, folder / "bomb.mcap")


def lying_chunk(folder: Path) -> Path:
    """A chunk whose header says 1 kB while its zstd frame holds 50 MB."""
    import zstandard

    src = write_scene(small_scene(), folder / "lie-src.mcap")
    recs = records(src)
    chunk = Chunk(
        message_start_time=0,
        message_end_time=0,
        uncompressed_size=1024,
        uncompressed_crc=0,
        compression="zstd",
        data=zstandard.ZstdCompressor().compress(b"\x00" * 50 * 2**20),
    )
    out = [r for r in recs if not isinstance(r, (Chunk, DataEnd, Footer))]
    out += [chunk, DataEnd(0), Footer(0, 0, 0)]
    return build(out, folder / "lie.mcap")


# --- ScenarioNet ----------------------------------------------------------------------------


def scenarionet_dict() -> dict:
    return RestrictedUnpickler(io.BytesIO(SN_SAMPLE.read_bytes())).load()


def write_pickle(obj, path: Path, protocol: int = 4) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def billion_laughs(path: Path, depth: int = 30) -> Path:
    """A pickle of ~2 KB whose lists, shared level upon level, expand to 10 ** depth items."""
    d = scenarionet_dict()
    x: list = [0.0] * 10
    for _ in range(depth):
        x = [x] * 10
    d["tracks"][next(iter(d["tracks"]))]["state"]["position"] = x
    d["map_features"] = {}
    return write_pickle(d, path)


# --- copies of the real samples to break ----------------------------------------------------


def copy_sample(src: Path, folder: Path) -> Path:
    dst = folder / src.name
    shutil.copytree(src, dst)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


def edit_json(path: Path, edit) -> None:
    d = json.loads(path.read_text())
    path.write_text(json.dumps(edit(d)))
