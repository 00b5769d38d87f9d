"""The Cartoon Animation Filter (Wang, Drucker, Agrawala, Cohen 2006), ALGORITHMS.md §5.

Theory of operation
-------------------
``x*(t) = x(t) − A·(G_σ'' ⊗ x)(t)``: subtracting a scaled, smoothed second derivative boosts a band of
frequencies (``H(ω) = 1 + A ω² e^(−σ²ω²/2)``, zero phase), which shows up as anticipation before a
movement, overshoot after it and exaggeration in between. ``strength`` is ``s = A/σ²`` so the peak gain is
``1 + 2s/e ≈ 1 + 0.736·s`` whatever ``σ`` is.

The mask is ``G''`` sampled on offsets ``−P … F`` frames: ``P = ⌈4σ⌉`` past taps (follow-through needs no
look-ahead) and ``F = min(anticipation_ms, 4σ)`` future taps (anticipation needs ≈3σ of look-ahead for
≈92% of its effect). Truncation leaves a DC error; it is removed by subtracting a multiple of the truncated
Gaussian itself (not a constant), which keeps the mask's shape: with every future tap cut, anticipation is
exactly zero and the overshoot stays within a few percent of the full filter's.

Rotations use the same mask on the local angular increments (Lee & Shin 2002):
``q*(t) = q(t)·exp(−A Σ_k b_k w(t+k))`` with ``w(i) = log(q_i⁻¹ q_{i+1})`` and ``b`` from
:func:`~stream_filter.filters.base.increment_taps`. For a single-axis rotation this is the scalar filter on
the angle, exactly; in general it is coordinate-invariant and stays a unit quaternion. The root
translation and curves use the mask directly; curves are clamped to ``[0, 1]``; non-root local positions
are left alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter import quat as Q

from .base import Filter, FilterContext, Increments, fir, frames_for_ms, increment_taps
from .params import Param, column

__all__ = ["Cartoon", "cartoon_mask"]

F64 = NDArray[np.float64]


def cartoon_mask(sigma: float, past: int, future: int) -> F64:
    """``G''_σ`` sampled on ``-past … future`` (frames), DC-corrected as described above."""
    m = np.arange(-past, future + 1, dtype=np.float64)
    g = np.exp(-(m**2) / (2.0 * sigma**2)) / (math.sqrt(2.0 * math.pi) * sigma)
    g2 = (m**2 / sigma**4 - 1.0 / sigma**2) * g
    return g2 - g * (g2.sum() / g.sum())


class Cartoon(Filter):
    name = "cartoon"
    PARAMS = (
        Param("strength", "float", 0.0, lo=0.0, hi=4.0,
              doc="peak-gain knob s = A/σ²: the band peak gains 1 + 2s/e ≈ 1 + 0.736·s"),
        Param("sigma_ms", "float", 50.0, lo=4.0, hi=500.0, live=False, unit="ms",
              doc="width of the Gaussian; the boost peaks at ω = √2/σ"),
        Param("anticipation_ms", "float", 150.0, lo=0.0, hi=2000.0, live=False, unit="ms",
              doc="look-ahead granted to anticipation (3σ gives ≈92% of it, 0 gives none)"),
        Param("root", "float", 1.0, lo=0.0, hi=1.0, doc="weight of the effect on the root translation"),
        Param("joints", "weights", {}, doc="per-joint weight of the effect"),
    )
    RAMPED = ("strength", "root")

    @staticmethod
    def _sigma_frames(params: Mapping[str, Any], fps: float) -> float:
        return float(params["sigma_ms"]) * fps / 1000.0

    @classmethod
    def lookahead_for(cls, params: Mapping[str, Any], fps: float) -> int:
        full = math.ceil(4.0 * cls._sigma_frames(params, fps))
        return min(frames_for_ms(params["anticipation_ms"], fps), full)

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.sigma = self._sigma_frames(params, ctx.fps)
        self.history = math.ceil(4.0 * self.sigma)
        self.lookahead = self.lookahead_for(params, ctx.fps)
        self.mask = cartoon_mask(self.sigma, self.history, self.lookahead)
        self.inc_taps = increment_taps(self.mask, self.history)
        self._inc: Increments | None = None
        lay = ctx.layout
        self._lin = np.concatenate([np.arange(0, 3), np.arange(lay.curves.start, lay.curves.stop)])

    def _gains(self, n: int) -> F64:
        """Gain on each FIR output column (``−A`` times the joint, root or curve weight): ``(W,)`` while
        nothing ramps (kept, :meth:`Filter.steady`), ``(n, W)`` during a ramp."""
        return self.steady(n, self._make_gains)

    def _make_gains(self, n: int) -> F64:
        lay = self.ctx.layout
        j = lay.n_joints
        ramping = self.ramping()
        big_a = column(self.ramps["strength"].take(n)) * -(self.sigma**2)  # float or (n, 1)
        root_w = column(self.ramps["root"].take(n))
        wj, wc = self.take_weights(n)
        g = np.empty((n, 3 * j + 3 + lay.n_curves) if ramping else (3 * j + 3 + lay.n_curves,))
        g[..., : 3 * j] = np.repeat(np.broadcast_to(big_a * wj, (n, j) if ramping else (j,)), 3, axis=-1)
        g[..., 3 * j : 3 * j + 3] = big_a * root_w
        g[..., 3 * j + 3 :] = big_a * wc
        return g

    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        if not self.ramping() and self.ramps["strength"].current == 0.0:
            self._inc = None  # idle: the increments are rebuilt from the window when switched on
            return self.center(data, n)
        if self._inc is None:
            self._inc = Increments(lay.n_joints, self.history + self.lookahead + 256, lay, self._lin)
        self._inc.update(data, start - self.history)
        j = lay.n_joints
        x = self.center(data, n)
        out = x.copy()
        # one FIR over the cached increments gives rotations and linear channels alike
        d = fir(self._inc.window(start - self.history, start + n + self.lookahead - 1), self.inc_taps)
        d *= self._gains(n)
        self._inc.trim(start + n - self.history)
        Q.mul(lay.rot_view(x), Q.exp(d[:, : 3 * j].reshape(n, j, 3)), out=lay.rot_view(out))
        out[:, 0:3] += d[:, 3 * j : 3 * j + 3]
        if lay.n_curves:
            curves = lay.curves
            cur = x[:, curves] + d[:, 3 * j + 3 :]
            np.maximum(cur, 0.0, out=cur)
            np.minimum(cur, 1.0, out=out[:, curves])
        return out

    @classmethod
    def process_rows(cls, filters: Sequence[Filter], windows: Sequence[F64], starts: Sequence[int]) -> Sequence[F64]:
        """One frame of many performers (see :meth:`Filter.process_rows`): the FIR, the gains, the
        rotation update and the linear channels as one computation over ``[P, 1, …]``.

        Per row it is :meth:`process` exactly: each row's increments come from its own cache (updated per
        row), the FIR of each row is the same vector-matrix product over the same ``(K, W)`` shape, and
        everything after it is elementwise. Idle rows (strength 0, nothing ramping) take the idle path."""
        rows: list[F64 | None] = [None] * len(filters)
        busy: list[int] = []
        for p, f in enumerate(filters):
            assert isinstance(f, Cartoon)
            if not f.ramping() and f.ramps["strength"].current == 0.0:
                rows[p] = f.process(windows[p], starts[p], 1)  # idle: a view of the input, and forgets the cache
            else:
                busy.append(p)
        if len(busy) < 2:
            for p in busy:
                rows[p] = filters[p].process(windows[p], starts[p], 1)
            return rows  # type: ignore[return-value]
        f0 = filters[busy[0]]
        assert isinstance(f0, Cartoon)
        lay = f0.ctx.layout
        j = lay.n_joints
        h = f0.history
        b = len(busy)
        width = 3 * j + 3 + lay.n_curves
        incs = np.empty((b, h + f0.lookahead, width))
        gains = np.empty((b, 1, width))
        x = np.empty((b, 1, windows[busy[0]].shape[1]))
        for r, p in enumerate(busy):
            f = filters[p]
            assert isinstance(f, Cartoon)
            start = starts[p]
            if f._inc is None:
                f._inc = Increments(j, f.history + f.lookahead + 256, lay, f._lin)
            f._inc.update(windows[p], start - h)
            incs[r] = f._inc.window(start - h, start + f.lookahead)
            gains[r] = f._gains(1)
            f._inc.trim(start + 1 - h)
            x[r] = windows[p][h]
        out = x.copy()
        d = (f0.inc_taps @ incs)[:, None, :]  # per row the (K,) @ (K, W) product process() does
        d *= gains
        Q.mul(x[..., lay.rot].reshape(b, 1, j, 4), Q.exp(d[..., : 3 * j].reshape(b, 1, j, 3)),
              out=out[..., lay.rot].reshape(b, 1, j, 4))
        out[..., 0:3] += d[..., 3 * j : 3 * j + 3]
        if lay.n_curves:
            curves = lay.curves
            cur = x[..., curves] + d[..., 3 * j + 3 :]
            np.maximum(cur, 0.0, out=cur)
            np.minimum(cur, 1.0, out=out[..., curves])
        for r, p in enumerate(busy):
            rows[p] = out[r]
        return rows  # type: ignore[return-value]
