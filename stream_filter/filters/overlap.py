"""Follow-through and overlapping action: children lag their parents along the hierarchy.

Each joint's local rotation is shown as it was ``δ_j`` earlier, with ``δ`` growing with depth: a joint
``d`` bone-levels below the root lags by ``delay_ms · (1 + f + f² + … + f^(d−1))`` (``f = falloff``; with
``f = 1`` every level adds ``delay_ms``, with ``f < 1`` the extra lag per level shrinks), times its weight,
capped at ``max_delay_ms``. Because every level's *local* rotation is older than its parent's, a wrist
keeps turning after the forearm has stopped — the "Offset" tool of the dissertation's GraphKit, made
continuous: fractional delays slerp between the two nearest frames.

Only the past is needed (no look-ahead); the root and positions are not delayed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import quat as Q
from ..params import Param, column
from .base import Filter, FilterContext

__all__ = ["Overlap"]

F64 = NDArray[np.float64]


class Overlap(Filter):
    name = "overlap"
    PARAMS = (
        Param("delay_ms", "float", 0.0, lo=0.0, hi=250.0, unit="ms",
              doc="lag each hierarchy level adds below it"),
        Param("falloff", "float", 1.0, lo=0.0, hi=2.0, doc="factor on the lag added by each deeper level"),
        Param("max_delay_ms", "float", 400.0, lo=0.0, hi=2000.0, live=False, unit="ms",
              doc="longest lag any joint gets (sizes the history kept)"),
        Param("joints", "weights", {}, doc="per-joint weight of the lag"),
    )
    RAMPED = ("delay_ms", "falloff")

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.max_delay = float(params["max_delay_ms"]) * ctx.fps / 1000.0
        self.history = math.ceil(self.max_delay) + 1
        self.depth = ctx.skeleton.depth.astype(np.float64)
        self._cols = np.arange(ctx.layout.n_joints)
        self._plan: tuple[int, tuple[NDArray[np.intp], NDArray[np.intp], F64, NDArray[np.intp]]] | None = None

    def update(self, changes: Mapping[str, Any]) -> None:
        super().update(changes)
        self._plan = None

    def _level_factor(self, falloff: F64) -> F64:
        """``1 + f + … + f^(d−1)`` per frame and joint: ``(n, J)``."""
        f = falloff[:, None]
        d = self.depth[None, :]
        near_one = np.abs(f - 1.0) < 1e-9
        geometric = (1.0 - f**d) / np.where(near_one, 1.0, 1.0 - f)
        return np.where(near_one, d, geometric)

    def _gather_plan(self, n: int) -> tuple[NDArray[np.intp], NDArray[np.intp], F64, NDArray[np.intp]]:
        """Window rows below and above each output joint's source time, the fractions ``(n, J)``, and the
        flat indices of the (frame, joint) pairs that need a slerp (a fraction above zero)."""
        if self._plan is not None and self._plan[0] == n:
            return self._plan[1]
        ramping = self.ramping()
        delay = column(self.ramps["delay_ms"].take(n)) * (self.ctx.fps / 1000.0)
        falloff = np.broadcast_to(self.ramps["falloff"].take(n), (n,))
        wj, _ = self.take_weights(n)
        lag = np.minimum(delay * self._level_factor(falloff) * wj, self.max_delay)  # (n, J) frames
        # source = here - lag = (here - ceil(lag)) + (ceil(lag) - lag): the fraction never depends on
        # where the frame sits in the window, so any chunking gives the same bits
        whole = np.ceil(lag)
        frac = whole - lag
        here = self.history + np.arange(n)[:, None]
        lo_i = (here - whole).astype(np.intp)
        hi_i = np.minimum(lo_i + 1, here)
        plan = (lo_i, hi_i, frac, np.flatnonzero(frac > 0.0))
        self._plan = None if ramping else (n, plan)
        return plan

    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        if not self.ramping() and self.ramps["delay_ms"].current == 0.0:
            return x
        lay = self.ctx.layout
        j = lay.n_joints
        lo_i, hi_i, frac, inter = self._gather_plan(n)
        rot = lay.rot_view(data)
        q = rot[lo_i, self._cols]  # (n, J, 4): each joint's older neighbour
        if len(inter):
            flat = q.reshape(n * j, 4)
            later = rot[hi_i.ravel()[inter], inter % j]
            flat[inter] = Q.slerp(flat[inter], later, frac.ravel()[inter])
        out = x.copy()
        out[:, lay.rot] = q.reshape(n, 4 * j)
        return out
