"""Shared fixtures: synthetic scenes are cached per session (they are deterministic)."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from core.synth import generate

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@functools.cache
def scene(seed: int, family: str | None = None):
    return generate(seed, family)


@pytest.fixture
def small_scene():
    return scene(3)
