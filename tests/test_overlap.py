"""Overlapping action: each hierarchy level lags the one above it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import angles_of, chain, frames_from_angles, run, run_chunked

from stream_filter.offline.measures import bone_length_error

FPS = 100.0


def _wave(n: int = 400, joints: int = 4) -> np.ndarray:
    t = np.arange(n) / FPS
    return np.stack([0.5 * np.sin(2 * np.pi * 0.8 * t)] * joints, axis=1)


def test_each_level_lags_by_delay() -> None:
    ang = _wave()
    out = run(frames_from_angles(ang, FPS), chain("overlap.delay_ms=30", "overlap.falloff=1.0"), FPS)
    got = angles_of(out)
    for depth in range(4):
        lag = 3 * depth  # 30 ms at 100 fps per level
        assert np.allclose(got[lag:, depth], ang[: len(ang) - lag, depth], atol=1e-12)


def test_falloff_shrinks_the_extra_lag_of_deeper_levels_and_fractions_slerp() -> None:
    ang = _wave()
    out = run(frames_from_angles(ang, FPS), chain("overlap.delay_ms=20", "overlap.falloff=0.5"), FPS)
    got = angles_of(out)
    t = np.arange(len(ang))
    for depth, frames_lag in ((1, 2.0), (2, 3.0), (3, 3.5)):  # 2 + 1 + 0.5 frames
        expected = np.interp(t - frames_lag, t, ang[:, depth])
        assert np.allclose(got[10:, depth], expected[10:], atol=1e-12)


def test_zero_delay_and_zero_weight_are_identity() -> None:
    frames = frames_from_angles(_wave(), FPS)
    assert np.array_equal(run(frames, chain("overlap.delay_ms=0"), FPS).data, frames.data)
    out = run(frames, chain("overlap.delay_ms=40", "overlap.joints={'*'=0}"), FPS)
    assert np.array_equal(out.data, frames.data)


@pytest.mark.parametrize("delay", [8.0, 25.0])
def test_bones_keep_their_length_on_real_capture(delay: float) -> None:
    c = clip("cmu_02_05_punch_strike.bvh")
    out = run(c.frames[1:], chain(f"overlap.delay_ms={delay}"), c.fps)
    assert bone_length_error(out) < 1e-12
    assert not np.array_equal(out.rot, c.frames[1:].rot)


def test_a_long_block_equals_frame_at_a_time() -> None:
    """Offline blocks longer than one gather plan are processed in pieces; the bits do not change."""
    frames = frames_from_angles(_wave(n=1300), FPS)
    cfg = chain("overlap.delay_ms=23", "overlap.falloff=0.7")
    whole = run(frames, cfg, FPS)
    parts = run_chunked(frames, cfg, FPS, [*range(1, 400), 700, 1100])
    assert np.array_equal(whole.data, parts.data)
    assert not np.array_equal(whole.rot, frames.rot)
