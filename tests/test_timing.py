"""Timing: steps hold exactly N frames; retime keeps its lag bound and zero drift; offline scales."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import angles_of, chain, frames_from_angles, run
from test_slow_in_out import _moves_and_holds

from stream_filter.offline.apply import apply_frames, retime_offline, source_times
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock

FPS = 120.0


@pytest.mark.parametrize("steps", [1, 2, 3, 5])
def test_steps_hold_exactly_n_frames(steps: int) -> None:
    c = clip("cmu_07_01_walk.bvh")
    frames = c.frames[1:]
    out = run(frames, chain("timing.mode='steps'", f"timing.steps={steps}"), c.fps)
    for start in range(0, len(frames), steps):
        block = out.data[start : start + steps]
        assert np.array_equal(block, np.repeat(frames.data[start : start + 1], len(block), axis=0))


def test_steps_count_film_frames_when_base_fps_is_set() -> None:
    """On twos at 24 fps = 12 poses a second: each pose held 10 frames of a 120 Hz stream."""
    c = clip("cmu_07_01_walk.bvh")
    out = run(c.frames, chain("timing.mode='steps'", "timing.steps=2", "timing.base_fps=24"), c.fps)
    held = [len(list(g)) for g in _runs(out.data)]
    assert set(held[:-1]) == {10}


def _runs(rows: np.ndarray):  # type: ignore[no-untyped-def]
    start = 0
    for i in range(1, len(rows) + 1):
        if i == len(rows) or not np.array_equal(rows[i], rows[start]):
            yield rows[start:i]
            start = i


def test_steps_change_takes_effect_at_the_next_hold() -> None:
    c = clip("cmu_07_01_walk.bvh")
    frames = c.frames[1:201]
    pipe = Pipeline(frames.layout.skeleton, chain("timing.mode='steps'", "timing.steps=4", "chain=['timing']"),
                    c.fps)
    a = pipe.push_block(frames[:50])  # holds at 0, 4, ..., 48 (48 still running)
    pipe.update({"timing": {"steps": 3}})
    b = pipe.push_block(frames[50:])
    out = np.concatenate([a.data, b.data])
    lengths = [len(r) for r in _runs(out)]
    assert lengths[:12] == [4] * 12 + [] and lengths[12] == 4  # the hold begun at 48 finishes
    assert set(lengths[13:-1]) == {3}


def _lag(x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
    """t − τ(t) for a retimed signal, found by inverting the input where it is monotone."""
    lag = np.zeros(len(x_out))
    for t in range(len(x_out)):
        lo, hi = max(0, t - 40), min(len(x_in), t + 41)
        err = np.abs(x_in[lo:hi] - x_out[t])
        lag[t] = t - (lo + int(np.argmin(err)))
    return lag


@pytest.mark.parametrize("max_lag_ms", [20.0, 50.0, 80.0])
def test_retime_never_exceeds_its_lag_bound_and_returns_to_nominal(max_lag_ms: float) -> None:
    x = _moves_and_holds()
    frames = frames_from_angles(x, FPS)
    pipe = Pipeline(frames.layout.skeleton, chain("timing.mode='retime'", f"timing.max_lag_ms={max_lag_ms}",
                                                  "timing.max_segment_ms=500", "chain=['timing']"), FPS)
    out = FrameBlock.concat(frames.layout, [pipe.push_block(frames), pipe.flush()])
    segments = list(pipe.filter("timing").tracker.recent)  # type: ignore[union-attr]
    assert len(segments) >= 4
    got = angles_of(out)[:, 0]
    bound = max_lag_ms * FPS / 1000.0
    # inside each segment: the source time is exactly the piecewise-linear map, lag within the bound
    worst = 0.0
    for t0, t1 in segments:
        span = t1 - t0
        hold = min(2 * bound, span * (1 - 1 / 2.0))
        for t in range(t0, t1 + 1):
            since = t - t0
            if since <= hold / 2:
                src = float(t0)
            elif t1 - t <= hold / 2:
                src = float(t1)
            else:
                src = t0 + (since - hold / 2) * span / (span - hold)
            worst = max(worst, abs(t - src))
            lo = int(np.floor(src))
            f = src - lo
            hi = min(lo + 1, len(x) - 1)
            assert got[t] == pytest.approx(x[lo] + f * (x[hi] - x[lo]), abs=1e-9)
        assert got[t0] == x[t0] and got[t1] == x[t1]  # zero drift: back on time at every key pose
    assert 0 < worst <= bound + 1e-9
    # and outside segments it runs at nominal time
    inside = np.zeros(len(x), bool)
    for t0, t1 in segments:
        inside[t0 : t1 + 1] = True
    assert np.allclose(got[~inside], x[~inside], atol=1e-12)


def test_offline_scale_changes_duration_and_inverse_restores() -> None:
    c = clip("cmu_07_01_walk.bvh")
    frames = c.frames[1:]
    longer = apply_frames(frames, chain("timing.scale=2.0"), c.fps).frames
    assert len(longer) == 2 * (len(frames) - 1) + 1
    back = apply_frames(longer, chain("timing.scale=0.5"), c.fps).frames
    assert len(back) == len(frames)
    from stream_filter import quat as Q

    err = np.degrees(Q.angle_between(back.rot, frames.rot))
    assert err.max() < 1e-9  # 2x then 0.5x lands on the original samples
    odd = apply_frames(apply_frames(frames, chain("timing.scale=1.37"), c.fps).frames,
                       chain(f"timing.scale={1 / 1.37}"), c.fps).frames
    assert abs(len(odd) - len(frames)) <= 1
    n = min(len(odd), len(frames))
    err = np.degrees(Q.angle_between(odd.rot[:n], frames.rot[:n]))
    step = np.degrees(Q.angle_between(frames.rot[1:], frames.rot[:-1]))  # motion per frame, per joint
    # interpolation tolerance: well under a degree almost everywhere, never more than the local motion
    assert np.percentile(err, 99) < 1.0
    assert np.all(err[1:n - 1] <= np.maximum(step[: n - 2], step[1 : n - 1]) + 1e-9)
    assert np.abs(odd.root[:n] - frames.root[:n]).max() < 0.05


def test_offline_range_scale_stretches_only_the_range() -> None:
    n, fps = 240, 120.0
    src = source_times(n, fps, 2.0, (0.5, 1.0))
    assert len(src) == n + 60
    assert np.array_equal(src[:60], np.arange(60))  # before the range: untouched
    assert np.allclose(np.diff(src[60:180]), 0.5)  # inside: half speed
    assert np.array_equal(src[180:], np.arange(120, 240))  # after: shifted by the extra duration


def test_retime_offline_samples_exactly_on_integer_times() -> None:
    c = clip("cmu_09_01_run.bvh")
    out = retime_offline(c.frames, c.fps, 3.0, None)
    assert np.array_equal(out.data[::3], c.frames.data)
