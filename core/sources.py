"""`load_scene(uri)`: the one entry point for every scene source.

URIs: `synth:SEED`, `synth:SEED?family=NAME`, `mcap:PATH`, `av2:DIR`,
`l5kit:PATH.zarr[#SCENE]`, `scenarionet:FILE.pkl`; or a bare path, opened by what it is
(`open_path`): an MCAP scene log (by its magic bytes), a ScenarioNet pickle (a pickle's
first byte, or `.pkl`), an Argoverse 2 log or scenario folder (its `annotations.feather` or
`scenario_*.parquet`), an L5Kit `.zarr` folder (its `scenes` array; `#SCENE` picks one).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from urllib.parse import parse_qs

from core.errors import SceneError
from core.scene import Scene


def _synth(rest: str, uri: str) -> Scene:
    from core.synth import generate

    seed_s, _, query = rest.partition("?")
    seed = parse_seed(seed_s, uri)
    try:
        params = parse_qs(query, strict_parsing=True, max_num_fields=4) if query else {}
    except ValueError:
        raise SceneError(f"{uri}: malformed parameters {query!r} (expected family=NAME)") from None
    unknown = set(params) - {"family"}
    if unknown:
        raise SceneError(f"{uri}: unknown parameter {sorted(unknown)[0]!r} (known: family)")
    families = params.get("family", [None])
    if len(families) > 1:
        raise SceneError(f"{uri}: family is given {len(families)} times")
    return generate(seed, families[0])


_SEED = re.compile(r"[0-9]{1,12}")


def parse_seed(text: str, where: str) -> int:
    """A seed written as plain ASCII digits (no sign, spaces or `_`), below 10**12."""
    if not _SEED.fullmatch(text):
        raise SceneError(f"{where}: the seed must be ASCII digits 0-9 (at most 12), got {text!r}")
    return int(text)


def _mcap(rest: str, uri: str) -> Scene:
    from core.scene_log import read_scene

    return read_scene(rest)


def _av2(rest: str, uri: str) -> Scene:
    from core.real.av2 import load

    return load(rest, uri)


def _l5kit(rest: str, uri: str) -> Scene:
    from core.real.l5kit import load

    return load(rest, uri)


def _scenarionet(rest: str, uri: str) -> Scene:
    from core.real.scenarionet import load

    return load(rest, uri)


SOURCES: dict[str, Callable[[str, str], Scene]] = {
    "synth": _synth,
    "mcap": _mcap,
    "av2": _av2,
    "l5kit": _l5kit,
    "scenarionet": _scenarionet,
}
"""Scheme -> loader(rest of the URI, whole URI)."""


MCAP_MAGIC = b"\x89MCAP"
KNOWN_FILES = (
    "an MCAP scene log (.mcap), a ScenarioNet pickle (.pkl), an Argoverse 2 log or scenario "
    "folder, an L5Kit .zarr folder (PATH.zarr#SCENE)"
)


def scene_kind(path: str) -> str:
    """The source a bare path is (`mcap`, `scenarionet`, `av2`, `l5kit`), by what it holds;
    `SceneError` naming the forms known where it is none of them."""
    base = path.partition("#")[0] if ".zarr#" in path else path
    p = Path(base)
    if p.is_dir():
        if (p / "scenes" / ".zarray").exists() or p.suffix == ".zarr":
            return "l5kit"
        if (p / "annotations.feather").exists() or any(p.glob("scenario_*.parquet")):
            return "av2"
        raise SceneError(
            f"{path}: a folder of no scene format spn-viz knows (known: {KNOWN_FILES})"
        )
    if not p.exists():
        raise SceneError(f"{path}: no such file")
    from core import limits
    from core.fileio import open_input

    with open_input(p, limits.MAX_SCENE_LOG_BYTES, "a scene file", SceneError) as f:
        head = f.read(8)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head[:1] == b"\x80" or p.suffix == ".pkl":  # a pickle's protocol opcode (2 and up)
        return "scenarionet"
    if p.suffix == ".mcap":
        return "mcap"  # its reader says what is wrong with it
    raise SceneError(f"{path}: not a scene file spn-viz knows (known: {KNOWN_FILES})")


def load_scene(uri: str) -> Scene:
    """Load and validate the scene at `uri`; raises `SceneError` with a one-line message."""
    uri = str(uri)
    scheme, sep, rest = uri.partition(":")
    if sep and scheme in SOURCES:
        return SOURCES[scheme](rest, uri)
    if sep and len(scheme) > 1 and "/" not in scheme and not Path(uri).exists():
        known = ", ".join(f"{k}:" for k in SOURCES)
        raise SceneError(
            f"{uri}: unknown scene source {scheme!r} (known: {known} or a path to {KNOWN_FILES})"
        )
    return SOURCES[scene_kind(uri)](uri, uri)
