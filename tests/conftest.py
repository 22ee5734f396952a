"""Shared fixtures: synthetic scenes are cached per session (they are deterministic)."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest

from core.synth import generate

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
# the ONNX export of the weights under test is made once into an ignored folder of the
# checkout (never the user's cache); subprocesses of the CLI inherit it
os.environ.setdefault(
    "SPN_VIZ_CACHE", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "spn-viz")
)


@functools.cache
def scene(seed: int, family: str | None = None):
    return generate(seed, family)


@pytest.fixture
def small_scene():
    return scene(3)


def delta_e(a, b) -> float:
    """CIEDE2000 between two sRGB colours given as 0-255 triples: how far apart a person
    sees them (about 2 is just noticeable; the palette tests ask 12 to 30)."""
    from coloraide import Color

    lab = [Color("srgb", [int(c) / 255 for c in x]).convert("lab") for x in (a, b)]
    return lab[0].delta_e(lab[1], method="2000")


CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def browser():
    """Debian's Chromium (software WebGL) through Playwright, one per test module."""
    if not os.path.exists(CHROMIUM):
        pytest.skip("no chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        yield b
        b.close()
