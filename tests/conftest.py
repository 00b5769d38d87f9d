"""Shared fixtures: the CMU clips from ../shared/data/mocap (never copied into the repository)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import pytest

from bench.data import mocap_dir
from stream_filter.bvh import BvhClip, read_bvh

ROOT = Path(__file__).resolve().parent.parent
MOCAP = mocap_dir()
CLIP_FILES = sorted(MOCAP.glob("*.bvh"))
PRESETS = ("neutral", "subtle", "cartoony", "anime-on-twos", "live")

if not CLIP_FILES:  # pragma: no cover - a broken checkout, not a skipped test
    raise RuntimeError(f"no BVH clips found in {MOCAP}; tests read the shared CMU data")


@cache
def clip(name: str) -> BvhClip:
    """A CMU clip by file name (read once per test session)."""
    return read_bvh(MOCAP / name)


@pytest.fixture(params=[p.name for p in CLIP_FILES], ids=[p.stem for p in CLIP_FILES])
def any_clip(request: pytest.FixtureRequest) -> BvhClip:
    return clip(request.param)


@pytest.fixture
def walk() -> BvhClip:
    return clip("cmu_07_01_walk.bvh")
