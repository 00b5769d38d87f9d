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
from collections.abc import Mapping, Sequence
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

    @classmethod
    def process_rows(cls, filters: Sequence[Filter], windows: Sequence[F64], starts: Sequence[int]) -> Sequence[F64]:
        """One frame of many performers (see :meth:`Filter.process_rows`). Rows with no delay (nothing
        ramping) are their centre row, as :meth:`process` returns it, with no numpy call; the rows that
        delay gather their rotations in one ``take`` and one slerp over ``[P, 1, J, 4]`` (each row's own
        cached plan, the same indices and coefficients :meth:`process` uses: elementwise, the same bits)."""
        rows: list[F64 | None] = [None] * len(filters)
        busy: list[int] = []
        for p, f in enumerate(filters):
            assert isinstance(f, Overlap)
            if not f.ramping() and f.ramps["delay_ms"].current == 0.0:
                h = f.history
                rows[p] = windows[p][h : h + 1]
            else:
                busy.append(p)
        if len(busy) < 2:
            for p in busy:
                rows[p] = filters[p].process(windows[p], starts[p], 1)
            return rows  # type: ignore[return-value]
        f0 = filters[busy[0]]
        assert isinstance(f0, Overlap)
        lay = f0.ctx.layout
        j = lay.n_joints
        b = len(busy)
        w0 = windows[busy[0]]
        width = w0.shape[1]
        h = f0.history
        stack = np.empty((b, len(w0), width))
        pairs = np.empty((b, 2, 1, j, 4), dtype=np.intp)
        coef = np.empty((b, 3, 1, j))
        for r, p in enumerate(busy):
            f = filters[p]
            assert isinstance(f, Overlap)
            stack[r] = windows[p]
            plan = f._gather_plan(1, width)
            pairs[r] = plan.pairs
            coef[r] = plan.coef
        pairs += (np.arange(b) * (len(w0) * width)).reshape(b, 1, 1, 1, 1)
        ab = np.take(stack, pairs)  # (b, 2, 1, J, 4)
        q = Q.slerp_pairs(np.moveaxis(ab, 1, 0), np.moveaxis(coef, 1, 0))  # (b, 1, J, 4)
        out = stack[:, h : h + 1].copy()
        out[..., lay.rot] = q.reshape(b, 1, 4 * j)
        for r, p in enumerate(busy):
            rows[p] = out[r]
        return rows  # type: ignore[return-value]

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
