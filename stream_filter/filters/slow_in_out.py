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

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import Filter, FilterContext, frames_for_ms
from .easing import FUNCTIONS, TYPES, easing_scalar
from .params import Param, per_frame
from .segments import KeyPoseDetector, SegmentTracker, sample_rows

__all__ = ["SlowInOut"]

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

    def quiescent(self) -> bool:
        return self._is_idle()  # switched on, it starts a fresh key detector on the window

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
