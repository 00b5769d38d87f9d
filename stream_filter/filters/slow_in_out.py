"""Slow in and slow out by re-spacing time between key poses (ALGORITHMS.md §3).

The dissertation's add-on offsets curve *values* towards an easing curve; the principle is about the
*spacing* of in-betweens, so here the poses and their path are kept and only time is re-spaced. Inside a
segment ``[t0, t1]`` between key poses (found in the look-ahead window, see
:mod:`~stream_filter.filters.segments`), output frame ``t`` at ``u = (t − t0)/T`` shows the source at::

    s = t + T · α · (E(u) − u)

with ``E`` one of the 15 easing curves and ``α = amount``. ``s(t0) = t0`` and ``s(t1) = t1``: key poses stay
where and when they were, ``α = 0`` is the identity (exactly: the offset is zero), and all joints share
one warp, so the body stays coherent. Rotations are slerped, everything else linear. Segments longer
than ``max_segment_ms`` (the filter's look-ahead, minus the detection delay) pass through unchanged;
``type`` and ``function`` changes take effect at the next segment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter.pose import Layout

from .base import Filter, FilterContext, frames_for_ms
from .easing import FUNCTIONS, TYPES, easing_scalar
from .params import Param, per_frame
from .segments import KeyPoseDetector, SegmentTracker, sample_rows

__all__ = ["SlowInOut", "sample_one_each"]

F64 = NDArray[np.float64]


class SlowInOut(Filter):
    name = "slow_in_out"
    PARAMS = (
        Param("amount", "float", 0.0, lo=0.0, hi=1.0, doc="how far spacing moves towards the easing curve"),
        Param("type", "choice", "both", choices=TYPES,
              doc="in: leave each key slowly and speed up (concave, ease-in); out: arrive slowly (convex, "
                  "ease-out); both: sigmoid"),
        Param("function", "choice", "sine", choices=FUNCTIONS, doc="easing function family"),
        Param("min_segment_ms", "float", 100.0, lo=10.0, hi=5000.0, unit="ms",
              doc="shortest time between two key poses"),
        Param("max_segment_ms", "float", 300.0, lo=0.0, hi=5000.0, live=False, unit="ms",
              doc="longest segment that can be eased: this is the filter's look-ahead"),
        Param("hysteresis", "float", 0.3, lo=0.01, hi=0.99,
              doc="how much the speed must rise again (of its drop) to confirm a key pose"),
        Param("joints", "weights", {}, doc="per-joint weight in the pose speed that finds key poses"),
    )
    RAMPED = ("amount",)

    @classmethod
    def lookahead_for(cls, params: Mapping[str, Any], fps: float) -> int:
        return frames_for_ms(params["max_segment_ms"], fps)

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.lookahead = self.history = self.lookahead_for(params, ctx.fps)
        self.tracker = self._new_tracker(0)
        self._idle = False

    def _new_tracker(self, first_key: int) -> SegmentTracker:
        detector = KeyPoseDetector(
            float(self.params["hysteresis"]), frames_for_ms(self.params["min_segment_ms"], self.ctx.fps),
            floor=0.02 * self.ctx.layout.n_joints, first_key=first_key,
        )
        return SegmentTracker(detector, self.lookahead, max(frames_for_ms(25.0, self.ctx.fps), 1))

    def update(self, changes: Mapping[str, Any]) -> None:
        super().update(changes)
        det = self.tracker.detector
        if "hysteresis" in changes:
            det.hysteresis = float(changes["hysteresis"])
        if "min_segment_ms" in changes:
            det.min_segment = frames_for_ms(changes["min_segment_ms"], self.ctx.fps)

    def _is_idle(self) -> bool:
        return not self.ramping() and self.ramps["amount"].current == 0.0

    def process(self, data: F64, start: int, n: int) -> F64:
        if self._is_idle():
            # idle: no key detection; switching on starts a fresh detector on the buffered window
            self._idle = True
            return self.center(data, n)
        offsets = self._offsets(data, start, n)
        if offsets is None:
            return self.center(data, n)
        return sample_rows(data, self.history + np.arange(n), offsets, self.ctx.layout)

    def _offsets(self, data: F64, start: int, n: int) -> F64 | None:
        """Key detection and the time offset of each output frame (``None``: none moves)."""
        lay = self.ctx.layout
        if self._idle:
            self._idle = False
            self.tracker = self._new_tracker(start)
            self.tracker._fed = start - self.history + self.tracker.baseline
        wj, _ = self.take_weights(n)
        weights = wj if isinstance(wj, float) or wj.ndim == 1 else wj[-1]
        self.tracker.feed_window(data, start - self.history, lay, weights, self.ctx.fps, 1.0,
                                 self.ctx.skeleton.height)
        amount = per_frame(self.ramps["amount"].take(n), n)
        offsets: F64 | None = None
        latch = easing_scalar(self.params["type"], self.params["function"])
        segment_at = self.tracker.segment_at
        for i in range(n):
            t = start + i
            seg = segment_at(t, latch)
            if seg is None or amount[i] == 0.0:
                continue
            span = seg.t1 - seg.t0
            u = (t - seg.t0) / span
            if offsets is None:
                offsets = np.zeros(n)
            offsets[i] = span * amount[i] * (seg.latched(u) - u)
        return offsets

    @classmethod
    def process_rows(cls, filters: Sequence[Filter], windows: Sequence[F64], starts: Sequence[int]) -> Sequence[F64]:
        """One frame of many performers (see :meth:`Filter.process_rows`). Idle rows are their centre
        row with no numpy call; key detection stays per row (each row's own tracker); the re-spaced rows
        are sampled together (:func:`sample_one_each`)."""
        rows: list[F64 | None] = [None] * len(filters)
        want: list[tuple[int, F64, int, float]] = []
        lay: Layout | None = None
        for p, f in enumerate(filters):
            assert isinstance(f, SlowInOut)
            h = f.history
            w = windows[p]
            if f._is_idle():
                f._idle = True
                rows[p] = w[h : h + 1]
                continue
            offsets = f._offsets(w, starts[p], 1)
            if offsets is None:
                rows[p] = w[h : h + 1]
                continue
            want.append((p, w, h, float(offsets[0])))
            lay = f.ctx.layout
        if want:
            assert lay is not None
            for (p, _, _, _), row in zip(want, sample_one_each([(w, h, off) for _, w, h, off in want], lay),
                                         strict=True):
                rows[p] = row
        return rows  # type: ignore[return-value]


def sample_one_each(items: Sequence[tuple[F64, int, float]], layout: Layout) -> list[F64]:
    """:func:`~stream_filter.filters.segments.sample_rows` of one row per window, for many windows at once:
    item ``(data, row, offset)`` gives ``sample_rows(data, [row], [offset], layout)``, bit for bit.

    A whole-frame offset is a copy of that row; fractional ones are mixed together over ``[m, 1, D]``
    with the arithmetic of the one-row path (the slerp's scalar-``t`` form: its three sines as one
    call over ``(1 − t, t, 1)·θ``)."""
    out: list[F64 | None] = [None] * len(items)
    frac: list[int] = []
    fracs: list[float] = []
    for k, (data, row, off) in enumerate(items):
        step = math.floor(off)
        f = off - step
        i = row + step
        if f == 0.0:
            out[k] = data[i : i + 1].copy()
        else:
            frac.append(k)
            fracs.append(f)
    if len(frac) == 1:
        k = frac[0]
        data, row, off = items[k]
        out[k] = sample_rows(data, np.array([row]), np.array([off]), layout)
    elif frac:
        m = len(frac)
        width = items[frac[0]][0].shape[1]
        a = np.empty((m, 1, width))
        b = np.empty((m, 1, width))
        for r, k in enumerate(frac):
            data, row, off = items[k]
            i = row + math.floor(off)
            a[r] = data[i]
            b[r] = data[i + 1]
        t = np.array(fracs).reshape(m, 1, 1)
        mixed = a + t * (b - a)
        j = layout.n_joints
        qa = a[..., layout.rot].reshape(m, 1, j, 4)
        qb = b[..., layout.rot].reshape(m, 1, j, 4)
        d = np.vecdot(qa, qb)
        neg = d < 0.0
        if np.count_nonzero(neg):
            qb = np.where(neg[..., None], -qb, qb)
            d = np.abs(d)
        theta = np.arccos(np.minimum(d, 1.0)) + 1e-300
        coef = np.stack([1.0 - t, t, np.ones_like(t)])  # (3, m, 1, 1): per row (1 − t, t, 1)
        sines = np.sin(coef * theta)
        k0 = sines[0] / sines[2]
        k1 = sines[1] / sines[2]
        mixed[..., layout.rot] = (qa * k0[..., None] + qb * k1[..., None]).reshape(m, 1, 4 * j)
        for r, k in enumerate(frac):
            out[k] = mixed[r]
    return out  # type: ignore[return-value]
