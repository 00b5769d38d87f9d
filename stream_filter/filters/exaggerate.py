"""Exaggeration: scale each channel's deviation from a base pose (SPEC §3, ALGORITHMS.md §2).

Theory of operation
-------------------
Positions and curves: ``v' = b + A·(v − b)``. Rotations: ``q' = q_b · exp(A · log(q_b⁻¹ q))`` — the slerp
from the base extrapolated to ``A``, never a per-component scaling of quaternion components. ``A`` is
``amount`` blended per joint by the weights table (``A_j = 1 + w_j (A − 1)``), the root translation has its
own gain ``root``, curves use ``A`` and are clamped to ``[0, 1]``, and the deviation angle is clamped to
``max_angle_deg`` (180° at most: beyond it the log map folds over).

Bases:

* ``rest``/``none``: identity local rotations (the skeleton rest pose). ``rest`` keeps the root translation
  of the first frame as its base (a rest pose has no place in the world); ``none`` uses the origin.
* ``first``: the stream's first frame, latched.
* ``mean``: a centred Hann-window average over ``window_ms``. For rotations the mean is built in the
  increment domain (Lee & Shin): ``q_b = q · exp(Σ c_k w(t+k))``, so ``q' = q_b · exp(−A Σ c_k w(t+k))``
  costs one matmul per frame.
* ``min``/``max``/``center``: sliding extremes over ``[t − W/2, t + W/2]`` of each channel (rotations: each
  component of the continuous rotation vector ``2·log q``), then averaged over the trailing ``W/2`` so the
  base ramps instead of stepping (a base step Δ would give an output step ``(1 − A)·Δ``).

Look-ahead: ``W/2`` for the windowed bases, 0 otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from .. import quat as Q
from ..params import Param, column
from .base import (
    Filter,
    FilterContext,
    Increments,
    RowCache,
    clamp_half_angle,
    fir,
    frames_for_ms,
    increment_taps,
)

__all__ = ["Exaggerate"]

F64 = NDArray[np.float64]
WINDOWED = ("mean", "min", "max", "center")


class Exaggerate(Filter):
    name = "exaggerate"
    PARAMS = (
        Param("amount", "float", 1.0, lo=0.0, hi=5.0, doc="gain on each joint's deviation from the base"),
        Param(
            "base", "choice", "rest", choices=("rest", "first", "mean", "min", "max", "center", "none"),
            live=False, doc="what the deviation is measured from",
        ),
        Param("root", "float", 1.0, lo=0.0, hi=5.0, doc="gain on the root translation's deviation"),
        Param("window_ms", "float", 500.0, lo=20.0, hi=4000.0, live=False, unit="ms",
              doc="window of the mean/min/max/center bases (half of it is look-ahead)"),
        Param("max_angle_deg", "float", 180.0, lo=1.0, hi=180.0, unit="deg",
              doc="largest deviation angle from the base after exaggeration"),
        Param("positions", "bool", False, live=False,
              doc="also exaggerate non-root local positions (changes bone lengths: a rubber look)"),
        Param("joints", "weights", {}, doc="per-joint weight of the effect"),
    )
    RAMPED = ("amount", "root", "max_angle_deg")

    @classmethod
    def lookahead_for(cls, params: Mapping[str, Any], fps: float) -> int:
        if params["base"] in WINDOWED:
            return max(frames_for_ms(params["window_ms"] / 2.0, fps), 1)
        return 0

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        lay = ctx.layout
        self.base: str = params["base"]
        self.half = self.lookahead_for(params, ctx.fps)
        self.lookahead = self.half
        self.history = self.half if self.base == "mean" else 2 * self.half if self.base in WINDOWED else 0
        j = lay.n_joints
        # linear channels this filter touches: root, curves, and (optionally) non-root local positions
        cols = [np.arange(0, 3), np.arange(lay.curves.start, lay.curves.stop)]
        self.touch_pos = bool(params["positions"]) and lay.pos is not None
        if self.touch_pos:
            assert lay.pos is not None
            cols.append(np.arange(lay.pos.start + 3, lay.pos.stop))  # skip the root joint's own offset
        self.lin_cols = np.concatenate(cols)
        self.n_curves = lay.n_curves
        self._first: F64 | None = None
        self._steady: _Gains | None = None
        self._lin_base: F64 | None = None
        self._chan_prev: F64 | None = None
        self.rest_rot: F64 | None = None  # calibrated rest rotations (J, 4), or identity
        self.rest_root: F64 | None = None
        if self.base == "mean":
            mask = np.hanning(2 * self.half + 3)[1:-1]
            mask /= mask.sum()
            self._mask = mask
            self._ctaps = increment_taps(mask, self.half)
            self._inc = Increments(j, 2 * self.half + 256, lay)
        elif self.base in WINDOWED:
            width = 3 * j + len(self.lin_cols)
            self._chan = RowCache(self._channels, width, 3 * self.half + 256)
            self._ext = RowCache(None, 2 * width, 2 * self.half + 256)
            self._box = np.full(self.half + 1, 1.0 / (self.half + 1))

    # -- helpers -------------------------------------------------------------------------------------------
    def _channels(self, rows: F64) -> F64:
        """Per-frame channel vector for the extreme bases: rotation vectors of the (made continuous)
        rotations, then the linear channels."""
        lay = self.ctx.layout
        rot, _ = Q.continuous(lay.rot_view(rows), self._chan_prev)
        self._chan_prev = rot[-1].copy()
        rv = 2.0 * Q.log(rot).reshape(len(rows), -1)
        return np.concatenate([rv, rows[:, self.lin_cols]], axis=1)

    def calibrate(self, rot: F64, root: F64) -> None:
        """Use this pose as the ``rest`` base (live recalibration)."""
        self.rest_rot = np.array(rot, dtype=np.float64)
        self.rest_root = np.array(root, dtype=np.float64)
        self._lin_base = None

    def _gains(self, n: int) -> _Gains:
        """The per-frame gains for the next ``n`` frames (advancing the ramps). While nothing ramps they
        are constants, computed once and kept until the next :meth:`update`."""
        if self._steady is not None and not self.ramping():
            return self._steady
        ramping = self.ramping()
        amount = self.ramps["amount"].take(n)
        root_gain = self.ramps["root"].take(n)
        max_deg = self.ramps["max_angle_deg"].take(n)
        wj, wc = self.take_weights(n)
        aj = 1.0 + wj * (column(amount) - 1.0)  # float, (J,) or (n, J)
        if isinstance(max_deg, float) and max_deg >= 180.0:
            max_deg = 180.0
        identity = not ramping and amount == 1.0 and root_gain == 1.0 and max_deg >= 180.0
        g = _Gains(identity, root_gain, aj, aj if isinstance(aj, float) else aj[..., None], max_deg,
                   np.radians(column(max_deg)) * 0.5, 1.0 + wc * (column(amount) - 1.0))
        self._steady = None if ramping else g
        return g

    def update(self, changes: Mapping[str, Any]) -> None:
        super().update(changes)
        self._steady = None

    def _extreme_bases(self, data: F64, start: int, n: int) -> F64:
        """Smoothed min/max/center of every channel for frames ``[start, start+n)``: ``(n, width)``."""
        h = self.half
        self._chan.update(data, start - self.history)
        self._ext.start_at(start - h)
        t_lo = max(self._ext.end, start - h)
        t_hi = start + n
        if t_hi > t_lo:
            chans = self._chan.window(t_lo - h, t_hi + h)
            views = sliding_window_view(chans, 2 * h + 1, axis=0)
            self._ext.append(np.concatenate([views.min(axis=-1), views.max(axis=-1)], axis=1))
        ext = self._ext.window(start - h, start + n)
        width = ext.shape[1] // 2
        if self.base == "min":
            e = ext[:, :width]
        elif self.base == "max":
            e = ext[:, width:]
        else:
            e = 0.5 * (ext[:, :width] + ext[:, width:])
        self._chan.trim(start + n - 2 * h)
        self._ext.trim(start + n - h)
        return fir(np.ascontiguousarray(e), self._box)

    # -- the filter ----------------------------------------------------------------------------------------
    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        if self._first is None:
            self._first = data[self.history - start].copy() if start <= 0 else self.center(data, 1)[0].copy()
        if self.base == "mean":
            self._inc.update(data, start - self.history)
        g = self._gains(n)
        if g.identity:
            if self.base == "mean":
                self._inc.trim(start + n - self.half)
            elif self.base in WINDOWED:
                self._extreme_bases(data, start, n)  # keep the windows current
            return self.center(data, n)
        root_gain, aj, aj3, max_deg = g.root, g.aj, g.aj3, g.max_deg

        x = self.center(data, n)
        out = x.copy()
        rot = lay.rot_view(x)
        j = lay.n_joints

        ext = self._extreme_bases(data, start, n) if self.base in ("min", "max", "center") else None

        # --- rotations
        if isinstance(aj, float) and aj == 1.0 and isinstance(max_deg, float) and max_deg >= 180.0:
            pass  # only the root or curves change: rotations stay exactly as they are
        elif self.base == "mean":
            v = fir(self._inc.window(start - self.half, start + n + self.half - 1), self._ctaps)
            v = v.reshape(n, j, 3)
            d = clamp_half_angle(v * -aj3, max_deg)
            q = Q.mul(Q.mul(rot, Q.exp(v)), Q.exp(d))
            out[:, lay.rot] = q.reshape(n, 4 * j)
        elif ext is not None:
            q_ext = Q.exp(0.5 * ext[:, : 3 * j].reshape(n, j, 3))
            d = clamp_half_angle(Q.log_canonical(Q.mul_conj(q_ext, rot)) * aj3, max_deg)
            q = Q.mul(q_ext, Q.exp(d))
            out[:, lay.rot] = q.reshape(n, 4 * j)
        else:
            # about a fixed pose: q' = q_b · (q_b⁻¹ q)^A, the half angle capped at max_angle/2
            max_half = g.max_half
            if self.base == "first":
                assert self._first is not None
                q_b: F64 | None = lay.rot_view(self._first[None])[0]
            else:
                q_b = self.rest_rot if self.base == "rest" else None
            if q_b is None:
                Q.power(rot, aj, max_half, out=lay.rot_view(out))
            else:
                q = Q.mul(q_b, Q.power(Q.mul_conj(q_b, rot), aj, max_half))
                out[:, lay.rot] = q.reshape(n, 4 * j)
        if self.base == "mean":
            self._inc.trim(start + n - self.half)

        # --- linear channels: root, curves, optional positions (each a slice of the row)
        lay_c = lay.curves
        if root_gain == 1.0 and not self.n_curves and not self.touch_pos:
            return out  # root gain 1 about any base is the identity on the root
        b = self._linear_base(data, start, n, ext)
        if root_gain != 1.0:
            br = b[..., :3]
            out[:, 0:3] = br + column(root_gain) * (x[:, 0:3] - br)
        if self.n_curves:
            bc = b[..., 3 : 3 + self.n_curves]
            cur = bc + g.gc * (x[:, lay_c] - bc)
            np.maximum(cur, 0.0, out=cur)
            np.minimum(cur, 1.0, out=out[:, lay_c])
        if self.touch_pos:
            assert lay.pos is not None
            bp = b[..., 3 + self.n_curves :]
            gp = np.repeat(np.broadcast_to(aj, (n, j))[:, 1:], 3, axis=1)
            out[:, lay.pos.start + 3 : lay.pos.stop] = bp + gp * (x[:, lay.pos.start + 3 : lay.pos.stop] - bp)
        return out

    def _linear_base(self, data: F64, start: int, n: int, ext: F64 | None) -> F64:
        """Base of the linear channels (root, curves, positions): ``(n, L)`` or ``(L,)`` when fixed."""
        if self.base == "mean":
            return fir(data[:, self.lin_cols], self._mask)
        if ext is not None:
            return ext[:, 3 * self.ctx.layout.n_joints :]
        if self._lin_base is None:
            assert self._first is not None
            if self.base == "first":
                b = self._first[self.lin_cols].copy()
            else:
                b = np.zeros(len(self.lin_cols))
                if self.base == "rest":
                    b[:3] = self._first[:3] if self.rest_root is None else self.rest_root
                    if self.touch_pos:
                        b[3 + self.n_curves :] = self.ctx.skeleton.offsets[1:].ravel()
            self._lin_base = b
        return self._lin_base


class _Gains(NamedTuple):
    """What one call of :meth:`Exaggerate.process` scales by (floats, ``(J,)`` or per-frame arrays)."""

    identity: bool
    root: Any
    aj: Any  # per-joint amount
    aj3: Any  # the same, broadcastable over rotation vectors
    max_deg: Any
    max_half: Any  # half of the largest deviation angle, radians
    gc: Any  # curve gains
