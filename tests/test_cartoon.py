"""Cartoon Animation Filter: frequency response, the min-jerk step vector, causality, rotations."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import angles_of, chain, frames_from_angles, run

from stream_filter.filters.cartoon import cartoon_mask
from stream_filter.offline.measures import anticipation_overshoot, extremum_shift

FPS = 120.0
SIGMA_FRAMES = 6.0
SIGMA_MS = SIGMA_FRAMES / FPS * 1000.0  # 50 ms


def _signal_frames(x: np.ndarray):  # type: ignore[no-untyped-def]
    """The same 1-D signal as a single-axis rotation angle and as the root's x translation."""
    zeros = np.zeros_like(x)
    return frames_from_angles(x, FPS, root=np.stack([x, zeros, zeros], axis=1))


@pytest.mark.parametrize("omega", [0.05, 0.1, 0.2, np.sqrt(2) / SIGMA_FRAMES, 0.3, 0.5])
@pytest.mark.parametrize("s", [0.4, 0.83, 1.5])
def test_peak_gain_on_sines_matches_the_formula(omega: float, s: float) -> None:
    """Gain within 2% of H(ω) = 1 + A·ω²·e^(−σ²ω²/2), A = s·σ² (ALGORITHMS.md §5)."""
    t = np.arange(1400)
    x = 0.1 * np.sin(omega * t)
    out = run(_signal_frames(x), chain(f"cartoon.strength={s}", f"cartoon.sigma_ms={SIGMA_MS}",
                                       "cartoon.anticipation_ms=200"), FPS)
    a = s * SIGMA_FRAMES**2
    expected = 1.0 + a * omega**2 * np.exp(-(SIGMA_FRAMES**2) * omega**2 / 2.0)
    mid = slice(300, 1100)
    assert np.ptp(angles_of(out)[mid, 0]) / np.ptp(x[mid]) == pytest.approx(expected, rel=0.02)
    assert np.ptp(out.root[mid, 0]) / np.ptp(x[mid]) == pytest.approx(expected, rel=0.02)


def test_peak_gain_at_the_peak_is_one_plus_two_s_over_e() -> None:
    s = 0.83
    omega = np.sqrt(2) / SIGMA_FRAMES
    t = np.arange(1400)
    x = 0.1 * np.sin(omega * t)
    out = run(_signal_frames(x), chain(f"cartoon.strength={s}", f"cartoon.sigma_ms={SIGMA_MS}",
                                       "cartoon.anticipation_ms=200"), FPS)
    gain = np.ptp(out.root[300:1100, 0]) / np.ptp(x[300:1100])
    assert gain == pytest.approx(1 + 2 * s / np.e, rel=0.02)


def _min_jerk_step() -> np.ndarray:
    u = np.linspace(0.0, 1.0, 31)  # 0 -> 1 over 30 frames
    return np.concatenate([np.zeros(120), 10 * u**3 - 15 * u**4 + 6 * u**5, np.ones(120)])


def test_min_jerk_step_vector_with_full_look_ahead() -> None:
    """σ = 6 frames, s = 0.83: overshoot ≈ 0.082 (ALGORITHMS.md §5), within 10%.

    With the whole mask (4σ each side) the filter is symmetric and the min-jerk step antisymmetric, so
    anticipation must equal overshoot; ALGORITHMS.md quotes 0.102 for the anticipation, which a symmetric
    mask cannot give. We check both against 0.082 and against each other."""
    x = _min_jerk_step()
    out = run(_signal_frames(x), chain("cartoon.strength=0.83", f"cartoon.sigma_ms={SIGMA_MS}",
                                       "cartoon.anticipation_ms=200"), FPS)
    for got in (out.root[:, 0], angles_of(out)[:, 0]):
        anticipation, overshoot = anticipation_overshoot(x, got)
        assert overshoot == pytest.approx(0.082, rel=0.10)
        assert anticipation == pytest.approx(0.082, rel=0.10)
        assert anticipation == pytest.approx(overshoot, rel=0.01)


def test_no_look_ahead_means_no_anticipation_but_overshoot_stays() -> None:
    x = _min_jerk_step()
    out = run(_signal_frames(x), chain("cartoon.strength=0.83", f"cartoon.sigma_ms={SIGMA_MS}",
                                       "cartoon.anticipation_ms=0"), FPS)
    anticipation, overshoot = anticipation_overshoot(x, out.root[:, 0])
    assert anticipation == 0.0
    assert overshoot == pytest.approx(0.082, rel=0.10)
    assert np.all(out.root[:120, 0] == 0.0)  # nothing moves before the input does


@pytest.mark.parametrize(("look_sigmas", "share"), [(2, 0.40), (3, 0.92)])
def test_anticipation_grows_with_look_ahead(look_sigmas: int, share: float) -> None:
    """2σ of look-ahead gives ≈40% of the anticipation, 3σ ≈92% (ALGORITHMS.md §5)."""
    x = _min_jerk_step()
    full = run(_signal_frames(x), chain("cartoon.strength=0.83", f"cartoon.sigma_ms={SIGMA_MS}",
                                        "cartoon.anticipation_ms=200"), FPS)
    part = run(_signal_frames(x), chain("cartoon.strength=0.83", f"cartoon.sigma_ms={SIGMA_MS}",
                                        f"cartoon.anticipation_ms={look_sigmas * SIGMA_MS}"), FPS)
    ratio = anticipation_overshoot(x, part.root[:, 0])[0] / anticipation_overshoot(x, full.root[:, 0])[0]
    assert ratio == pytest.approx(share, abs=0.05)


def test_single_axis_rotation_equals_the_scalar_filter_on_the_angle() -> None:
    rng = np.random.default_rng(2)
    x = np.cumsum(rng.normal(0, 0.02, 800))  # a wandering angle, well inside ±π
    out = run(_signal_frames(x), chain("cartoon.strength=1.2", "cartoon.sigma_ms=40"), FPS)
    assert np.max(np.abs(angles_of(out)[:, 0] - out.root[:, 0])) < 1e-12


def test_dc_gain_is_one_and_constant_input_is_untouched() -> None:
    mask = cartoon_mask(6.0, 24, 10)
    assert abs(mask.sum()) < 1e-15
    x = np.full(300, 0.7)
    out = run(_signal_frames(x), chain("cartoon.strength=2.0", "cartoon.anticipation_ms=40"), FPS)
    assert np.allclose(out.root[:, 0], 0.7, atol=1e-14)
    assert np.allclose(angles_of(out)[:, 0], 0.7, atol=1e-14)


def test_extrema_do_not_move_with_full_look_ahead() -> None:
    """Zero phase: a sinusoid's extrema stay put (< 0.25 frame, ALGORITHMS.md §7)."""
    t = np.arange(1200)
    for omega in (0.05, 0.13, 0.3):
        x = 0.3 * np.sin(omega * t + 0.4)
        out = run(_signal_frames(x), chain("cartoon.strength=1.0", f"cartoon.sigma_ms={SIGMA_MS}",
                                           "cartoon.anticipation_ms=200"), FPS)
        assert extremum_shift(x[100:-100], out.root[100:-100, 0]) < 0.25
        assert extremum_shift(x[100:-100], angles_of(out)[100:-100, 0]) < 0.25


def test_strength_zero_is_exact_identity() -> None:
    x = _min_jerk_step()
    frames = _signal_frames(x)
    out = run(frames, chain("cartoon.strength=0.0"), FPS)
    assert np.array_equal(out.data, frames.data)
