"""Key poses and motion segments inside the look-ahead window, shared by the time-warping filters.

Theory of operation
-------------------
A *key pose* is a local minimum of the weighted pose speed ``m(i) = Σ_j w_j ‖ω_j(i)‖ + w_root·|v_root|/h``
(angular speeds in rad/s, root speed in body heights per second). :class:`KeyPoseDetector` finds them
with prominence hysteresis: a minimum is *confirmed* once the speed has risen again by ``hysteresis`` of
the preceding drop, and only if it lies at least ``min_segment`` frames after the previous key. It is a
small sequential state machine fed one speed sample per input frame, so it gives the same keys for any
chunking of the stream. Each key carries the input index at which it was confirmed.

:class:`SegmentTracker` turns keys into warpable segments with a bounded look-ahead ``H``: when output
reaches a key ``t0`` it looks for the next key ``t1`` already confirmed by input ``t0 + H`` (all the input
it has then). If there is one, ``[t0, t1]`` is a segment whose warp is decided once, with both ends fixed;
otherwise output runs at nominal speed until the next key. Only keys confirmed by input ``t + H`` are ever
consulted for output ``t`` — that is what makes block processing equal frame-at-a-time processing — and
every source time a warp asks for lies in ``[t0, t1] ⊂ [t − H, t + H]``, inside the buffer.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter import kquat as K
from stream_filter.jit import kernel
from stream_filter.pose import Layout

__all__ = ["KeyPoseDetector", "SegmentTracker", "Segment", "sample_rows", "pose_speed"]

F64 = NDArray[np.float64]


def pose_speed(rows: F64, layout: Layout, weights: Any, fps: float, root_weight: float, height: float,
               baseline: int = 1) -> F64:
    """Weighted pose speed over ``baseline`` frames: ``(m - baseline,)`` values for ``m`` rows, sample
    ``i`` measuring the motion from row ``i`` to row ``i + baseline``.

    A baseline of a few frames averages out capture jitter, which a frame-to-frame difference at 120 Hz
    amplifies into false minima. The angle comes from ``arccos`` of the quaternion dot product: imprecise
    only below ~1e-7 rad, far under any speed that separates key poses. ``weights``: a float (every joint
    alike) or ``(J,)``."""
    w = np.full(layout.n_joints, float(weights)) if isinstance(weights, float) else np.ascontiguousarray(weights,
                                                                                                      dtype=np.float64)
    out = np.empty(max(len(rows) - baseline, 0))
    _pose_speed(np.ascontiguousarray(rows), w, fps, root_weight, height, baseline, out)
    return out


@kernel("void(float64[:, ::1], float64[::1], float64, float64, float64, int64, float64[::1])")
def _pose_speed(rows: F64, w: F64, fps: float, root_weight: float, height: float, b: int, out: F64) -> None:
    nj = w.shape[0]
    for i in range(out.shape[0]):
        r0 = rows[i]
        r1 = rows[i + b]
        joint = 0.0
        for j in range(nj):
            c = 3 + 4 * j
            d = abs(K.dot(r0[c], r0[c + 1], r0[c + 2], r0[c + 3], r1[c], r1[c + 1], r1[c + 2], r1[c + 3]))
            joint += w[j] * math.acos(min(d, 1.0))
        dx, dy, dz = r1[0] - r0[0], r1[1] - r0[1], r1[2] - r0[2]
        root = math.sqrt(dx * dx + dy * dy + dz * dz) * (fps / (b * height))
        out[i] = (2.0 * fps / b) * joint + root_weight * root


class KeyPoseDetector:
    """Speed minima with multiplicative hysteresis (see the module docstring).

    Rising → falling when the speed drops below ``peak / (1 + h)``; falling → rising, confirming the
    lowest point as a key, when it climbs above ``minimum · (1 + h)``. Both tests also need an absolute
    change of ``floor`` so sensor noise at rest makes no keys. Scale-free: a single huge spike (the CMU
    T-pose frame) does not blind it for the rest of the take.
    """

    __slots__ = (
        "_cand_i",
        "_cand_m",
        "_falling",
        "_last_key",
        "_peak",
        "floor",
        "hysteresis",
        "keys",
        "min_segment",
        "shift",
    )

    def __init__(self, hysteresis: float, min_segment: int, floor: float, first_key: int = 0,
                 shift: int = 0) -> None:
        self.hysteresis = hysteresis
        self.min_segment = min_segment
        self.floor = floor
        self.shift = shift  # speed sample i describes the motion around frame i - shift
        self.keys: deque[tuple[int, int]] = deque([(first_key, first_key)])  # (key index, confirmed at)
        self._falling = False
        self._cand_i = first_key
        self._cand_m = 0.0
        self._peak = 0.0
        self._last_key = first_key

    def feed(self, first_index: int, speeds: F64) -> None:
        """Speeds ``m(i)`` for ``i = first_index, first_index + 1, …`` (in order, no gaps)."""
        grow = 1.0 + self.hysteresis
        floor = self.floor
        for k, m in enumerate(speeds.tolist()):
            i = first_index + k
            if self._falling:
                if m < self._cand_m:
                    self._cand_i, self._cand_m = i, m
                elif m > self._cand_m * grow + floor:
                    key = self._cand_i - self.shift
                    if key - self._last_key >= self.min_segment:
                        self.keys.append((key, i))
                        self._last_key = key
                    self._falling = False
                    self._peak = m
            elif m > self._peak:
                self._peak = m
            elif m * grow + floor < self._peak:
                self._falling = True
                self._cand_i, self._cand_m = i, m


@dataclass(slots=True)
class Segment:
    t0: int
    t1: int
    latched: Any  # warp settings fixed when the segment starts


class SegmentTracker:
    """Decides, output frame by output frame, which segment (if any) is being warped."""

    def __init__(self, detector: KeyPoseDetector, horizon: int, baseline: int = 1) -> None:
        self.detector = detector
        self.horizon = horizon
        self.baseline = baseline
        detector.shift = baseline // 2
        self.active: Segment | None = None
        self.recent: deque[tuple[int, int]] = deque(maxlen=256)  # warped segments, for inspection
        self._fed = baseline  # next speed index to feed (m(i) needs rows i - baseline .. i)

    def feed_window(self, data: F64, a: int, layout: Layout, weights: Any, fps: float, root_weight: float,
                    height: float) -> None:
        """Feed the detector every not-yet-seen row of ``data`` (rows for absolute ``[a, a + len)``)."""
        b = self.baseline
        end = a + len(data)
        lo = max(self._fed, a + b)
        if end <= lo:
            return
        rows = data[lo - b - a : end - a]
        self.detector.feed(lo, pose_speed(rows, layout, weights, fps, root_weight, height, b))
        self._fed = end

    def segment_at(self, t: int, latch: Any) -> Segment | None:
        """The warped segment containing output ``t`` (``None``: nominal speed). Call for t in order."""
        keys = self.detector.keys
        known = t + self.horizon
        if self.active is not None and t >= self.active.t1:
            self.active = None
        while len(keys) > 1 and keys[1][0] <= t:  # forget keys behind us, keep the latest one <= t
            keys.popleft()
        # keys are confirmed in index order, so the next key is the only candidate end
        if self.active is None and len(keys) > 1 and keys[0][0] == t and keys[0][1] <= known:
            k, confirmed = keys[1]
            if confirmed <= known:
                self.active = Segment(t, k, latch)
                self.recent.append((t, k))
        return self.active


def sample_rows(data: F64, rows: NDArray[np.intp], offsets: F64, layout: Layout) -> F64:
    """Rows of ``data`` at ``rows + offsets`` (``(n,)`` ints and fractional offsets): linear columns
    interpolate linearly, rotations by slerp; integral positions are copied exactly.

    The offset is passed apart from the row so its fraction never depends on where the frame sits in
    the window (``(70 - 2.4) - 67 != (49 - 2.4) - 46`` in floating point): any chunking, same bits."""
    out = np.empty((len(rows), data.shape[1]))
    _sample(np.ascontiguousarray(data), np.ascontiguousarray(rows, dtype=np.int64),
            np.ascontiguousarray(offsets, dtype=np.float64), layout.n_joints, out)
    return out


@kernel("void(float64[:, ::1], int64[::1], float64[::1], int64, float64[:, ::1])")
def _sample(data: F64, rows: NDArray[np.int64], offsets: F64, nj: int, out: F64) -> None:
    width = data.shape[1]
    for k in range(rows.shape[0]):
        off = offsets[k]
        step = math.floor(off)
        f = off - step
        i = rows[k] + np.int64(step)
        o = out[k]
        a = data[i]
        if f == 0.0:
            o[:] = a
            continue
        b = data[i + 1]
        for c in range(width):
            o[c] = a[c] + f * (b[c] - a[c])
        for j in range(nj):
            c = 3 + 4 * j
            qx, qy, qz, qw = K.slerp(a[c], a[c + 1], a[c + 2], a[c + 3], b[c], b[c + 1], b[c + 2], b[c + 3], f)
            K.store(o, c, qx, qy, qz, qw)
