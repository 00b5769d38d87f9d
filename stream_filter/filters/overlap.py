"""Follow-through and overlapping action: children lag their parents along the hierarchy.

Each joint's local rotation is shown as it was ``δ_j`` earlier, with ``δ`` growing with depth: a joint
``d`` bone-levels below the root lags by ``delay_ms · (1 + f + f² + … + f^(d−1))`` (``f = falloff``; with
``f = 1`` every level adds ``delay_ms``, with ``f < 1`` the extra lag per level shrinks), times its weight,
capped at ``max_delay_ms``. Because every level's *local* rotation is older than its parent's, a wrist
keeps turning after the forearm has stopped — the "Offset" tool of the dissertation's GraphKit, made
continuous: fractional delays slerp between the two nearest frames.

Only the past is needed (no look-ahead); the root and positions are not delayed. The delay *is* lag —
follow-through by definition comes after — so the filter declares it (:meth:`Overlap.lag_ms_for`: a
wrist-deep joint's), and ``check-config``/``apply`` print it beside the look-ahead: a lag measure finding it
is no surprise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from stream_filter import quat as Q

from .base import Filter, FilterContext
from .params import Param, column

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

    #: the depth its declared lag is stated at: a wrist's below the pelvis on the usual humanoids
    DECLARED_DEPTH = 6

    @classmethod
    def lag_ms_for(cls, params: Mapping[str, Any]) -> float:
        """The lag of a joint ``DECLARED_DEPTH`` levels deep (a wrist): ``delay·(1 + f + … + f⁵)``, capped."""
        f = float(params["falloff"])
        levels = sum(f**k for k in range(cls.DECLARED_DEPTH))
        return min(float(params["delay_ms"]) * levels, float(params["max_delay_ms"]))

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.max_delay = float(params["max_delay_ms"]) * ctx.fps / 1000.0
        self.history = math.ceil(self.max_delay) + 1
        self.depth = ctx.skeleton.depth.astype(np.float64)
        self._plan: tuple[tuple[int, int], _Plan] | None = None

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

    def _gather_plan(self, n: int, width: int) -> _Plan:
        """Where each output joint's rotation comes from, as flat indices into the window.

        The source time of a joint is ``here − lag = (here − ⌈lag⌉) + (⌈lag⌉ − lag)``: the older neighbour
        row ``here − ⌈lag⌉``, the newer one a row later (never past ``here``), and a fraction that never
        depends on where the frame sits in the window, so any chunking gives the same bits. Every joint
        is slerped — a fraction of 0 returns the older neighbour exactly — so the whole gather is one
        ``take`` and one slerp, with the slerp's sine coefficients precomputed. Cached while nothing ramps."""
        if self._plan is not None and self._plan[0] == (n, width):
            return self._plan[1]
        ramping = self.ramping()
        lay = self.ctx.layout
        j = lay.n_joints
        delay = column(self.ramps["delay_ms"].take(n)) * (self.ctx.fps / 1000.0)
        falloff = np.broadcast_to(self.ramps["falloff"].take(n), (n,))
        wj, _ = self.take_weights(n)
        lag = np.minimum(delay * self._level_factor(falloff) * wj, self.max_delay)  # (n, J) frames
        whole = np.ceil(lag)
        here = self.history + np.arange(n)[:, None]
        older = (here - whole).astype(np.intp)  # (n, J) rows
        newer = np.minimum(older + 1, here)
        cols = lay.rot.start + 4 * np.arange(j)[:, None] + np.arange(4)  # (J, 4)
        # flat indices of (row, joint, component) in a C-contiguous window of ``width`` columns
        pairs = np.stack([older, newer])[..., None] * width + cols  # (2, n, J, 4)
        plan = _Plan(pairs, Q.slerp_coefficients(whole - lag))
        self._plan = None if ramping else ((n, width), plan)
        return plan

    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        if not self.ramping() and self.ramps["delay_ms"].current == 0.0:
            return x
        if n > _CHUNK:
            # a long offline block in pieces: the gather plan (8 indices per rotation value) stays small,
            # and each piece reads only its own window, so the result is the same
            h = self.history
            return np.concatenate([self.process(data[i : i + h + min(_CHUNK, n - i)], start + i, min(_CHUNK, n - i))
                                   for i in range(0, n, _CHUNK)])
        lay = self.ctx.layout
        if not data.flags.c_contiguous:
            data = np.ascontiguousarray(data)
        plan = self._gather_plan(n, data.shape[1])
        q = Q.slerp_pairs(np.take(data, plan.pairs), plan.coef)  # (n, J, 4)
        out = x.copy()
        out[:, lay.rot] = q.reshape(n, 4 * lay.n_joints)
        return out


_CHUNK = 512  # frames per gather plan


class _Plan(NamedTuple):
    pairs: NDArray[np.intp]  # (2, n, J, 4) flat window indices of each joint's older and newer neighbour
    coef: F64  # (3, n, J) slerp sine coefficients (1 − t, t, 1)
