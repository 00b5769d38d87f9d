"""Slow in and out: time is re-spaced inside segments between key poses; poses themselves are kept."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import angles_of, chain, frames_from_angles

from stream_filter.filters.easing import FUNCTIONS, TYPES, ease
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock

FPS = 120.0


def _moves_and_holds() -> np.ndarray:
    """Min-jerk moves of 36 frames between 12-frame holds: clear key poses in every hold."""
    u = np.linspace(0.0, 1.0, 37)[1:]
    move = 10 * u**3 - 15 * u**4 + 6 * u**5
    parts, level = [np.zeros(12)], 0.0
    for target in (0.8, -0.4, 0.5, 0.0, 0.9, 0.2):
        parts.append(level + (target - level) * move)
        parts.append(np.full(12, target))
        level = target
    return np.concatenate(parts)


def _run_with_tracker(frames: FrameBlock, *sets: str) -> tuple[FrameBlock, list[tuple[int, int]]]:
    pipe = Pipeline(frames.layout.skeleton, chain(*sets, "chain=['slow_in_out']"), FPS)
    out = FrameBlock.concat(frames.layout, [pipe.push_block(frames), pipe.flush()])
    return out, list(pipe.filter("slow_in_out").tracker.recent)  # type: ignore[attr-defined]


def _source_time(x_in: np.ndarray, value: float, lo: int, hi: int) -> float:
    """Where in [lo, hi] the monotone input reaches ``value`` (linear inverse interpolation)."""
    seg = x_in[lo : hi + 1]
    if seg[-1] < seg[0]:
        return float(np.interp(-value, -seg, np.arange(lo, hi + 1)))
    return float(np.interp(value, seg, np.arange(lo, hi + 1)))


def test_amount_zero_is_exact_identity() -> None:
    c = clip("cmu_07_01_walk.bvh")
    frames = c.frames[1:]
    out, _ = _run_with_tracker(frames, "slow_in_out.amount=0.0")
    assert np.array_equal(out.data, frames.data)


@pytest.mark.parametrize("kind", TYPES)
@pytest.mark.parametrize("function", FUNCTIONS)
def test_time_is_respaced_by_the_easing_curve_and_key_poses_stay(kind: str, function: str) -> None:
    x = _moves_and_holds()
    frames = frames_from_angles(np.stack([x, 0.5 * x], axis=1), FPS)
    alpha = 0.7
    out, segments = _run_with_tracker(frames, f"slow_in_out.amount={alpha}", f"slow_in_out.type='{kind}'",
                                      f"slow_in_out.function='{function}'", "slow_in_out.max_segment_ms=500")
    got = angles_of(out)
    assert len(segments) >= 4  # the first and last holds end too late to confirm in time
    warped_any = False
    for t0, t1 in segments:
        # key poses keep their pose and their time
        assert np.array_equal(out.rot[t0], frames.rot[t0]) and np.array_equal(out.rot[t1], frames.rot[t1])
        span = t1 - t0
        for t in range(t0 + 1, t1):
            u = (t - t0) / span
            expected_s = t + span * alpha * (ease(kind, function, [u])[0] - u)
            # only spacing changes: the output pose is the input pose at the warped time, for every joint
            lo, hi = int(np.floor(expected_s)), min(int(np.floor(expected_s)) + 1, len(x) - 1)
            f = expected_s - lo
            assert got[t, 0] == pytest.approx(x[lo] + f * (x[hi] - x[lo]), abs=1e-9)
            assert got[t, 1] == pytest.approx(0.5 * (x[lo] + f * (x[hi] - x[lo])), abs=1e-9)
            warped_any |= abs(expected_s - t) > 0.5
    assert warped_any


def test_a_segment_longer_than_the_look_ahead_passes_through() -> None:
    u = np.linspace(0.0, 1.0, 241)
    x = np.concatenate([np.zeros(30), 10 * u**3 - 15 * u**4 + 6 * u**5, np.ones(30)])  # one 2 s move
    frames = frames_from_angles(x, FPS)
    out, segments = _run_with_tracker(frames, "slow_in_out.amount=1.0", "slow_in_out.max_segment_ms=300")
    assert all(t1 - t0 <= 36 for t0, t1 in segments)
    assert np.max(np.abs(angles_of(out)[:, 0] - x)) < 1e-12


def test_output_stays_on_the_input_path_on_real_capture() -> None:
    """On the walk, every output frame is the input at one source time shared by the whole body: the
    root position gives the fraction between two input frames and every joint matches that same slerp."""
    from stream_filter import quat as Q

    c = clip("cmu_07_01_walk.bvh")
    frames = c.frames[1:]
    out, segments = _run_with_tracker(frames, "slow_in_out.amount=0.8")
    assert len(segments) > 5
    checked = 0
    for t0, t1 in segments:
        for t in range(t0 + 1, t1):
            r = out.root[t]
            found = False
            for k in range(t0, t1):
                d = frames.root[k + 1] - frames.root[k]
                f = float(np.dot(r - frames.root[k], d) / np.dot(d, d))
                if -1e-9 <= f <= 1 + 1e-9 and np.allclose(frames.root[k] + f * d, r, atol=1e-9):
                    expect = Q.slerp(frames.rot[k], frames.rot[k + 1], f)
                    assert np.max(np.abs(np.abs(np.vecdot(out.rot[t], expect)) - 1)) < 1e-12
                    found = True
                    break
            assert found, t
            checked += 1
    assert checked > 100


def test_switching_on_mid_stream_eases_what_follows() -> None:
    """Idle (amount 0) costs no key detection; turned up live, it starts easing the next segments."""
    x = _moves_and_holds()
    frames = frames_from_angles(x, FPS)
    pipe = Pipeline(frames.layout.skeleton, chain("chain=['slow_in_out']", "slow_in_out.max_segment_ms=500",
                                                  "ramp_ms=0"), FPS)
    first = pipe.push_block(frames[:100])
    assert np.array_equal(first.data, frames.data[: len(first)])
    pipe.update({"slow_in_out": {"amount": 0.8}})
    rest = FrameBlock.concat(frames.layout, [pipe.push_block(frames[100:]), pipe.flush()])
    assert not np.array_equal(rest.data, frames.data[len(first):])
    assert len(pipe.filter("slow_in_out").tracker.recent) >= 2  # type: ignore[attr-defined]
