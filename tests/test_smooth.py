"""One Euro smoothing against the reference implementation (the OneEuroFilter package)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import angles_of, chain, frames_from_angles, run
from OneEuroFilter import OneEuroFilter

from stream_filter.offline.measures import forward_kinematics, jitter

FPS = 120.0


def _reference(x: np.ndarray, t: np.ndarray, mincutoff: float, beta: float, dcutoff: float) -> np.ndarray:
    f = OneEuroFilter(FPS, mincutoff=mincutoff, beta=beta, dcutoff=dcutoff)
    return np.array([f(float(v), float(ts)) for v, ts in zip(x, t, strict=True)])


@pytest.mark.parametrize(("mincutoff", "beta"), [(1.0, 0.0), (2.5, 0.4), (0.5, 3.0)])
def test_linear_channels_match_the_reference_filter(mincutoff: float, beta: float) -> None:
    rng = np.random.default_rng(4)
    n = 600
    t = np.arange(n) / FPS + rng.uniform(0, 0.002, n).cumsum() * 0.1  # uneven but increasing stamps
    root = np.stack([np.sin(t), 0.5 * np.cos(2 * t), 0.1 * t], 1) + rng.normal(0, 0.01, (n, 3))
    frames = frames_from_angles(np.zeros(n), FPS, root=root)
    frames.meta[:, 0] = t
    out = run(frames, chain("smooth.enabled=true", f"smooth.min_cutoff={mincutoff}", f"smooth.beta={beta}"), FPS)
    for axis in range(3):
        ref = _reference(root[:, axis], t, mincutoff, beta, 1.0)
        assert np.allclose(out.root[:, axis], ref, atol=1e-12)


def test_single_axis_rotation_matches_the_reference_on_the_angle() -> None:
    """With β = 0 the rotation filter is the scalar filter on the angle (slerp on one axis is a lerp)."""
    rng = np.random.default_rng(6)
    n = 500
    t = np.arange(n) / FPS
    ang = 0.8 * np.sin(1.7 * t) + rng.normal(0, 0.02, n)
    out = run(frames_from_angles(ang, FPS), chain("smooth.enabled=true", "smooth.min_cutoff=1.5"), FPS)
    ref = _reference(ang, t, 1.5, 0.0, 1.0)
    assert np.allclose(angles_of(out)[:, 0], ref, atol=1e-11)


def test_monotone_rotation_with_beta_matches_the_reference() -> None:
    n = 400
    t = np.arange(n) / FPS
    ang = 0.3 * t + 0.2 * t**2  # always increasing: |dx| is the signed speed
    out = run(frames_from_angles(ang, FPS), chain("smooth.enabled=true", "smooth.beta=0.7"), FPS)
    assert np.allclose(angles_of(out)[:, 0], _reference(ang, t, 1.0, 0.7, 1.0), atol=1e-11)


def test_disabled_is_identity_and_enabled_lowers_jitter() -> None:
    c = clip("cmu_02_05_punch_strike.bvh")
    frames = c.frames[1:]
    assert np.array_equal(run(frames, chain(), c.fps).data, frames.data)
    noisy = frames.copy()
    rng = np.random.default_rng(9)
    noisy.data[:, :3] += rng.normal(0, 0.05, (len(noisy), 3))
    smooth = run(noisy, chain("smooth.enabled=true", "smooth.min_cutoff=2.0", "smooth.beta=0.2"), c.fps)
    sk = frames.layout.skeleton
    assert jitter(forward_kinematics(smooth)[0], c.fps, sk.unit_m) < 0.2 * jitter(
        forward_kinematics(noisy)[0], c.fps, sk.unit_m)
