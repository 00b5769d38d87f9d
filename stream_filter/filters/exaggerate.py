"""Exaggeration: scale each channel's deviation from a base pose (SPEC §3, ALGORITHMS.md §2).

Theory of operation
-------------------
Positions and curves: ``v' = b + A·(v − b)``. Rotations: ``q' = q_b · exp(A · log(q_b⁻¹ q))`` — the slerp
from the base extrapolated to ``A``, never a per-component scaling of quaternion components. ``A`` is
``amount`` blended per joint by the weights table (``A_j = 1 + w_j (A − 1)``), the root translation has its
own gain ``root``, curves use ``A`` and are clamped to ``[0, 1]``.

**The cap is a smooth saturation** (:func:`~stream_filter.filters.base.saturate`): ``max_angle_deg`` bounds
the angle the *exaggeration* creates, with a C¹ knee, per joint (it scales with the joint's own gain), and
adds nothing at ``A_j = 1`` — so ``amount = 1`` is the identity whatever the cap, and a deviation passing
180° (where the log map's axis flips) goes through without a pop. Joints whose gain is exactly 1 (weight
0) keep their input rotation bit for bit.

**The facing direction is the performer's.** The joints from the skeleton's root down to the pelvis (as
:func:`~stream_filter.rig.map_rig` finds it; the root alone where it finds none) are split into a yaw about
the up axis and a tilt, ``q = yaw ⊗ tilt``. The yaw is exaggerated with the weight ``root_yaw`` (0 by
default: never), the tilt with the joint's own weight; the result is recomposed from the exaggerated yaw and
the swing part of the exaggerated tilt, so the pelvis heading is exactly the input's when ``root_yaw = 0``.

Bases (what the deviation is measured from):

* ``mean``: a centred Hann-window average over ``window_ms`` — exaggerates *motion*, not pose. For rotations
  the mean is built in the increment domain (Lee & Shin): ``q_b = q · exp(Σ c_k w(t+k))``, so
  ``q' = q_b · exp(−A Σ c_k w(t+k))`` costs one matmul per frame.
* ``neutral``: a pose latched from the first frame and replaced by :meth:`Exaggerate.calibrate` (the live
  ``recalibrate`` command, ``apply --neutral``); a new neutral pose slerps in over ``ramp_ms``.
* ``first``: the stream's first frame, latched for good.
* ``rest``/``none``: identity local rotations (the skeleton rest pose, a T-pose on most rigs: it pushes
  relaxed arms through the body, so no preset uses it for limbs). ``rest`` keeps the root translation of
  the first frame as its base; ``none`` uses the origin.
* ``min``/``max``/``center``: sliding extremes over ``[t − W/2, t + W/2]`` of each channel (rotations: each
  component of the continuous rotation vector ``2·log q``), then averaged over the trailing ``W/2`` so the
  base ramps instead of stepping (a base step Δ would give an output step ``(1 − A)·Δ``).

Look-ahead: ``W/2`` for the windowed bases, 0 otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from stream_filter import quat as Q
from stream_filter.rig import heading_chain

from .base import (
    Filter,
    FilterContext,
    Increments,
    RowCache,
    fir,
    frames_for_ms,
    increment_taps,
    saturate,
    saturated_power,
)
from .params import Param, Ramp, column

__all__ = ["Exaggerate"]

F64 = NDArray[np.float64]
WINDOWED = ("mean", "min", "max", "center")


class Exaggerate(Filter):
    name = "exaggerate"
    PARAMS = (
        Param("amount", "float", 1.0, lo=0.0, hi=5.0, doc="gain on each joint's deviation from the base"),
        Param(
            "base", "choice", "neutral", choices=("neutral", "mean", "first", "rest", "min", "max", "center", "none"),
            live=False, doc="what the deviation is measured from: mean = the recent motion, neutral = a pose "
                            "latched at calibration (recalibrate, apply --neutral), rest = identity rotations",
        ),
        Param("root", "float", 1.0, lo=0.0, hi=5.0, doc="gain on the root translation's deviation"),
        Param("root_yaw", "float", 0.0, lo=0.0, hi=1.0,
              doc="weight of the facing direction (root-to-pelvis yaw about up); 0: the input's heading, exactly"),
        Param("window_ms", "float", 500.0, lo=20.0, hi=4000.0, live=False, unit="ms",
              doc="window of the mean/min/max/center bases (half of it is look-ahead)"),
        Param("max_angle_deg", "float", 180.0, lo=1.0, hi=180.0, unit="deg",
              doc="smooth cap on the deviation angle the exaggeration creates (no effect at amount 1)"),
        Param("positions", "bool", False, live=False,
              doc="also exaggerate non-root local positions (changes bone lengths: a rubber look)"),
        Param("joints", "weights", {}, doc="per-joint weight of the effect"),
    )
    RAMPED = ("amount", "root", "max_angle_deg", "root_yaw")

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
        self._lin_base: F64 | None = None
        self._chan_prev: F64 | None = None
        #: the neutral pose (a data row) once latched; during a recalibration it slerps in over ramp_ms
        self.neutral: F64 | None = None
        self._neutral_ramp: Ramp | None = None
        self._neutral_from: F64 | None = None
        #: root-to-pelvis joints whose rotation splits into yaw (root_yaw) and tilt (their own weight)
        self.heading = np.asarray(heading_chain(ctx.skeleton), dtype=np.intp)
        self._up = ctx.skeleton.up_axis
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

    def calibrate(self, row: F64) -> None:
        """Take this pose (a data row) as the ``neutral`` base (live recalibration, ``apply --neutral``).
        Once streaming, the base slerps from the old neutral pose to the new one over ``ramp_ms``."""
        row = np.array(row, dtype=np.float64)
        if self.neutral is None or self.ctx.ramp_frames == 0:
            self.neutral = row
            self._neutral_ramp = None
        else:
            self._neutral_from = self.neutral
            self.neutral = row
            self._neutral_ramp = Ramp(0.0, self.ctx.ramp_frames)
            self._neutral_ramp.set(1.0)
        self._lin_base = None

    def _neutral_rows(self, n: int) -> F64:
        """The neutral base for the next ``n`` frames: ``(1, D)`` while it holds, ``(n, D)`` while a new one
        slerps in (advancing that ramp)."""
        assert self.neutral is not None
        ramp = self._neutral_ramp
        if ramp is None or not ramp.remaining:
            return self.neutral[None]
        assert self._neutral_from is not None
        t = np.broadcast_to(ramp.take(n), (n,))
        lay = self.ctx.layout
        a, b = self._neutral_from[None], self.neutral[None]
        rows = a + t[:, None] * (b - a)
        q = Q.slerp(np.broadcast_to(lay.rot_view(a), (n, lay.n_joints, 4)), lay.rot_view(b), t[:, None])
        rows[:, lay.rot] = q.reshape(n, -1)
        if not ramp.remaining:
            self._lin_base = None
        return rows

    def _gains(self, n: int) -> _Gains:
        """The per-frame gains for the next ``n`` frames (advancing the ramps). While nothing ramps they
        are constants, computed once and kept until the next :meth:`update` (:meth:`Filter.steady`)."""
        return self.steady(n, self._make_gains)

    def _make_gains(self, n: int) -> _Gains:
        ramping = self.ramping()
        amount = self.ramps["amount"].take(n)
        root_gain = self.ramps["root"].take(n)
        max_deg = self.ramps["max_angle_deg"].take(n)
        yaw_w = self.ramps["root_yaw"].take(n)
        wj, wc = self.take_weights(n)
        aj = 1.0 + wj * (column(amount) - 1.0)  # float, (J,) or (n, J)
        identity = not ramping and amount == 1.0 and root_gain == 1.0
        cap_half = np.radians(max_deg) * 0.5
        # the heading joints: tilt by their own gain, yaw by root_yaw (times their weight)
        h = self.heading
        wh = np.full(len(h), wj) if isinstance(wj, float) else wj[..., h]  # (H,) or (n, H) while ramping
        a_tilt = 1.0 + wh * (column(amount) - 1.0)
        a_yaw = 1.0 + wh * column(yaw_w) * (column(amount) - 1.0)
        split = bool(len(h)) and not (np.all(a_tilt == 1.0) and np.all(a_yaw == 1.0))
        return _Gains(identity, root_gain, aj, cap_half, 1.0 + wc * (column(amount) - 1.0), a_tilt, a_yaw, split)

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
        g = self._enter(data, start, n)
        if g is None:
            return self.center(data, n)
        return self._finish(data, start, n, g)

    def _enter(self, data: F64, start: int, n: int) -> _Gains | None:
        """The bookkeeping every call does (latches, caches, gains); ``None`` when the gains are the
        identity (the output is then the input rows)."""
        if self._first is None:
            self._first = data[self.history - start].copy() if start <= 0 else self.center(data, 1)[0].copy()
        if self.base == "neutral" and self.neutral is None:
            self.neutral = self._first.copy()
        if self.base == "mean":
            self._inc.update(data, start - self.history)
        g = self._gains(n)
        if g.identity:
            if self.base == "neutral":
                self._neutral_rows(n)  # a recalibration keeps ramping in while the filter idles
            if self.base == "mean":
                self._inc.trim(start + n - self.half)
            elif self.base in WINDOWED:
                self._extreme_bases(data, start, n)  # keep the windows current
            return None
        return g

    def _finish(self, data: F64, start: int, n: int, g: _Gains) -> F64:
        lay = self.ctx.layout
        root_gain, aj = g.root, g.aj

        x = self.center(data, n)
        out = x.copy()
        rot = lay.rot_view(x)
        j = lay.n_joints

        ext = self._extreme_bases(data, start, n) if self.base in ("min", "max", "center") else None
        neutral = self._neutral_rows(n) if self.base == "neutral" else None

        if not (isinstance(aj, float) and aj == 1.0):
            out[:, lay.rot] = self._rotations(start, n, rot, g, ext, neutral).reshape(n, 4 * j)
        if self.base == "mean":
            self._inc.trim(start + n - self.half)
        if _unity(root_gain) and not self.n_curves and not self.touch_pos:
            return out  # root gain 1 about any base is the identity on the root
        self._linear(out, x, self._linear_base(data, start, n, ext, neutral), g)
        return out

    @classmethod
    def process_rows(cls, filters: Sequence[Filter], windows: Sequence[F64], starts: Sequence[int]) -> Sequence[F64]:
        """One frame of many performers (see :meth:`Filter.process_rows`): the base rotations, the
        saturated power about them and the curves as one computation over ``[P, 1, J, …]``.

        Per row it is :meth:`process` exactly: the latches, caches, ramps and gains are each row's own
        (:meth:`_enter`, per row); the mean base's FIR is per row the ``(K,) @ (K, 3J)`` product; the
        quaternion products keep their per-row ``(J, 4) @ (4, 16)`` shape; everything else is
        elementwise, and a row's float gains broadcast to the same bits as its arrays. The heading split
        (``root_yaw``, rare) and the root and position channels of rows whose root gain is not 1 run per
        row on that row's slices. Idle rows (identity gains) cost their bookkeeping only."""
        rows: list[F64 | None] = [None] * len(filters)
        busy: list[int] = []
        gains: list[_Gains] = []
        for p, f in enumerate(filters):
            assert isinstance(f, Exaggerate)
            g = f._enter(windows[p], starts[p], 1)
            if g is None:
                rows[p] = windows[p][f.history : f.history + 1]
            else:
                busy.append(p)
                gains.append(g)
        if len(busy) < 2:
            for p, g in zip(busy, gains, strict=True):
                f = filters[p]
                assert isinstance(f, Exaggerate)
                rows[p] = f._finish(windows[p], starts[p], 1, g)
            return rows  # type: ignore[return-value]
        f0 = filters[busy[0]]
        assert isinstance(f0, Exaggerate)
        lay = f0.ctx.layout
        j = lay.n_joints
        hist = f0.history
        base = f0.base
        b = len(busy)
        x = np.empty((b, 1, windows[busy[0]].shape[1]))
        aj = np.empty((b, 1, j))
        cap = np.empty((b, 1))
        exts: list[F64 | None] = [None] * b
        neutrals: list[F64 | None] = [None] * b
        qb: F64 | None = None if base in ("rest", "none") else np.empty((b, 1, j, 4))
        v: F64 | None = None
        if base == "mean":
            incs = np.empty((b, 2 * f0.half, 3 * j))
        for r, p in enumerate(busy):
            f = filters[p]
            assert isinstance(f, Exaggerate)
            g = gains[r]
            start = starts[p]
            x[r] = windows[p][hist]
            aj[r] = g.aj
            cap[r] = g.cap_half
            if base == "neutral":
                neutrals[r] = nr = f._neutral_rows(1)
                assert qb is not None
                qb[r] = lay.rot_view(nr)
            elif base == "first":
                assert qb is not None and f._first is not None
                qb[r] = lay.rot_view(f._first[None])
            elif base == "mean":
                incs[r] = f._inc.window(start - f.half, start + f.half)
            elif base in WINDOWED:
                exts[r] = f._extreme_bases(windows[p], start, 1)
        rot = x[..., lay.rot].reshape(b, 1, j, 4)
        out = x.copy()
        k = aj - 1.0
        if base == "mean":
            v = (f0._ctaps @ incs).reshape(b, 1, j, 3)  # per row the (K,) @ (K, 3J) product process() does
            qb = Q.mul(rot, Q.exp(v))
            q = Q.mul(qb, Q.exp(saturate(-v, k, cap)))
        else:
            if base in ("min", "max", "center"):
                e = np.stack([ext for ext in exts if ext is not None])[..., : 3 * j]
                qb = Q.exp(0.5 * e.reshape(b, 1, j, 3))
            if qb is None:
                q = saturated_power(rot, k, cap)
            else:
                q = Q.mul(qb, saturated_power(Q.mul_conj(qb, rot), k, cap))
        q = np.where((aj == 1.0)[..., None], rot, q)  # weight 0 (or a gain of 1): the input, bit for bit
        for r, p in enumerate(busy):
            g = gains[r]
            if g.split:
                f = filters[p]
                assert isinstance(f, Exaggerate)
                q[r][:, f.heading] = f._heading(rot[r], None if qb is None else qb[r], g)
        out[..., lay.rot] = q.reshape(b, 1, 4 * j)
        nc = f0.n_curves
        if base == "mean":
            for p in busy:
                f = filters[p]
                assert isinstance(f, Exaggerate)
                f._inc.trim(starts[p] + 1 - f.half)
        if nc or f0.touch_pos or any(g.root != 1.0 for g in gains):
            lbs: list[F64] = []
            for r, p in enumerate(busy):
                f = filters[p]
                assert isinstance(f, Exaggerate)
                lb = f._linear_base(windows[p], starts[p], 1, exts[r], neutrals[r])
                lbs.append(lb)
                if gains[r].root != 1.0 or f.touch_pos:
                    f._linear(out[r], x[r], lb, gains[r], curves=False)
            if nc:
                curves = lay.curves
                bc = np.empty((b, 1, nc))
                gc = np.empty((b, 1, nc))
                for r in range(b):
                    bc[r] = lbs[r][..., 3 : 3 + nc]
                    gc[r] = gains[r].gc
                cur = bc + gc * (x[..., curves] - bc)
                np.maximum(cur, 0.0, out=cur)
                np.minimum(cur, 1.0, out=out[..., curves])
        for r, p in enumerate(busy):
            rows[p] = out[r]
        return rows  # type: ignore[return-value]

    def _rotations(self, start: int, n: int, rot: F64, g: _Gains, ext: F64 | None, neutral: F64 | None) -> F64:
        """``q' = q_b · exp(saturate(log(q_b⁻¹ q)))`` about the base: ``(n, J, 4)``. Joints at weight 0 keep
        their input bit for bit; the heading joints split yaw from tilt."""
        k = g.aj - 1.0
        q_b: F64 | None
        if self.base == "mean":
            j = self.ctx.layout.n_joints
            v = fir(self._inc.window(start - self.half, start + n + self.half - 1), self._ctaps)
            v = v.reshape(n, j, 3)  # q_b = q · exp(v): the deviation from the base is exp(−v)
            q_b = Q.mul(rot, Q.exp(v))
            q = Q.mul(q_b, Q.exp(saturate(-v, k, g.cap_half)))
        else:
            q_b = self._fixed_base(n, ext, neutral)
            if q_b is None:
                q = saturated_power(rot, k, g.cap_half)
            else:
                q = Q.mul(q_b, saturated_power(Q.mul_conj(q_b, rot), k, g.cap_half))
        if not isinstance(g.aj, float):
            q = np.where((g.aj == 1.0)[..., None], rot, q)  # weight 0: the input, bit for bit
        if g.split:
            q[:, self.heading] = self._heading(rot, q_b, g)
        return q

    def _fixed_base(self, n: int, ext: F64 | None, neutral: F64 | None) -> F64 | None:
        """The base rotations of a base that is a pose, not a trend: ``(n, J, 4)`` or ``(1, J, 4)``, or
        ``None`` for identity rotations (``rest``, ``none``)."""
        lay = self.ctx.layout
        if ext is not None:  # min, max, center
            return Q.exp(0.5 * ext[:, : 3 * lay.n_joints].reshape(n, lay.n_joints, 3))
        if self.base == "neutral":
            assert neutral is not None
            return lay.rot_view(neutral)
        if self.base == "first":
            assert self._first is not None
            return lay.rot_view(self._first[None])
        return None

    def _linear(self, out: F64, x: F64, b: F64, g: _Gains, curves: bool = True) -> None:
        """Root translation, curves (clamped to [0, 1]; unless ``curves`` is false) and optional positions
        about their base ``b``."""
        lay = self.ctx.layout
        n, j = len(x), lay.n_joints
        if not _unity(g.root):
            br = b[..., :3]
            out[:, 0:3] = br + column(g.root) * (x[:, 0:3] - br)
        if self.n_curves and curves:
            bc = b[..., 3 : 3 + self.n_curves]
            cur = bc + g.gc * (x[:, lay.curves] - bc)
            np.maximum(cur, 0.0, out=cur)
            np.minimum(cur, 1.0, out=out[:, lay.curves])
        if self.touch_pos:
            assert lay.pos is not None
            bp = b[..., 3 + self.n_curves :]
            gp = np.repeat(np.broadcast_to(g.aj, (n, j))[:, 1:], 3, axis=1)
            out[:, lay.pos.start + 3 : lay.pos.stop] = bp + gp * (x[:, lay.pos.start + 3 : lay.pos.stop] - bp)

    def _heading(self, rot: F64, q_b: F64 | None, g: _Gains) -> F64:
        """``(n, H, 4)`` rotations of the heading joints: yaw and tilt exaggerated apart, recomposed as the
        exaggerated yaw times the swing of the exaggerated tilt (module docstring)."""
        h = self.heading
        q = rot[:, h]
        yaw, tilt = _split(q, self._up)
        if q_b is None:
            tilt_x = Q.exp(saturate(Q.log_canonical(tilt), g.a_tilt - 1.0, g.cap_half))
            yaw_b = None
        else:
            yaw_b, tilt_b = _split(np.broadcast_to(q_b[:, h], q.shape), self._up)
            tilt_x = Q.mul(tilt_b, Q.exp(saturate(Q.log_canonical(Q.mul_conj(tilt_b, tilt)), g.a_tilt - 1.0,
                                                  g.cap_half)))
        if np.any(g.a_yaw != 1.0):
            dev = Q.log_canonical(yaw if yaw_b is None else Q.mul_conj(yaw_b, yaw))
            yaw_x = Q.exp(saturate(dev, g.a_yaw - 1.0, g.cap_half))
            yaw = yaw_x if yaw_b is None else Q.mul(yaw_b, yaw_x)
        _, swing = _split(tilt_x, self._up)
        out = Q.mul(yaw, swing)
        same = (g.a_tilt == 1.0) & (g.a_yaw == 1.0)
        return np.where(same[..., None], q, out)

    def _linear_base(self, data: F64, start: int, n: int, ext: F64 | None, neutral: F64 | None) -> F64:
        """Base of the linear channels (root, curves, positions): ``(n, L)`` or ``(L,)`` when fixed."""
        if self.base == "mean":
            return fir(data[:, self.lin_cols], self._mask)
        if ext is not None:
            return ext[:, 3 * self.ctx.layout.n_joints :]
        if neutral is not None:
            return neutral[:, self.lin_cols]
        if self._lin_base is None:
            assert self._first is not None
            if self.base == "first":
                b = self._first[self.lin_cols].copy()
            else:
                b = np.zeros(len(self.lin_cols))
                if self.base == "rest":
                    b[:3] = self._first[:3]
                    if self.touch_pos:
                        b[3 + self.n_curves :] = self.ctx.skeleton.offsets[1:].ravel()
            self._lin_base = b
        return self._lin_base


def _unity(gain: Any) -> bool:
    """Whether a gain is 1 on every frame: a float while it holds, a per-frame ``(n,)`` array while it
    ramps (a block of several frames with a ramp in flight: a flush, a rebuild, a measured rate's held
    frames), whose truth value numpy refuses (issue 16 item 2)."""
    return gain == 1.0 if isinstance(gain, float) else bool(np.all(gain == 1.0))


def _split(q: F64, up: int) -> tuple[F64, F64]:
    """``q = yaw ⊗ tilt``: the twist of ``q`` about the ``up`` axis (the swing–twist decomposition the
    heading measure uses) and the remaining swing, whose own twist about ``up`` is zero."""
    t = np.zeros_like(q)
    t[..., up] = q[..., up]
    t[..., 3] = q[..., 3]
    norm = np.sqrt(np.vecdot(t, t))
    ok = norm > 1e-12
    t = np.where(ok[..., None], t / np.where(ok, norm, 1.0)[..., None], Q.IDENTITY)
    return t, Q.mul_conj(t, q)


class _Gains(NamedTuple):
    """What one call of :meth:`Exaggerate.process` scales by (floats, ``(J,)`` or per-frame arrays)."""

    identity: bool
    root: Any
    aj: Any  # per-joint amount
    cap_half: Any  # half of the largest angle the exaggeration may create, radians
    gc: Any  # curve gains
    a_tilt: F64  # (H,) or (n, H) gains of the heading joints' tilt
    a_yaw: F64  # ... and of their yaw
    split: bool  # whether the heading joints need the split at all (else their own gain, 1, applies)
