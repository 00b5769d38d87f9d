"""One Euro smoothing (Casiez, Roussel, Vogel 2012), quaternion-aware — ALGORITHMS.md §6.

Runs first in the chain so capture noise is not amplified by the filters after it. Per frame, with
``Te`` the capture-time step (the nominal period when timestamps do not advance)::

    α(fc) = 1 / (1 + τ/Te),  τ = 1/(2π fc)
    dx  = (x − x̂_prev) / Te          (rotations: the angle from x̂_prev to q, per second)
    edx = α(d_cutoff)·dx + (1 − α(d_cutoff))·edx_prev
    fc  = min_cutoff + β·|edx|
    x̂   = x̂_prev + α(fc)·(x − x̂_prev)  (rotations: slerp(x̂_prev, q, α(fc)))

Linear channels (root translation, curves) are filtered per component, like the scalar reference
filter; rotations per joint, with the angular speed driving the cut-off. The recursion is inherently
sequential in time, so a block is a loop over its frames, each vectorised over all joints.

``enabled`` cross-fades between raw and smoothed output over ``ramp_ms`` (switching a low-pass on or off
would otherwise jump by its lag); per-joint weights blend the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter import quat as Q

from .base import Filter, FilterContext
from .params import Param, Ramp, column, per_frame

__all__ = ["Smooth"]

F64 = NDArray[np.float64]


def _alpha(cutoff: F64 | float, te: float) -> Any:
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff))
    return 1.0 / (1.0 + tau / te)


class Smooth(Filter):
    name = "smooth"
    PARAMS = (
        Param("enabled", "bool", False, doc="smoothing on or off (cross-fades over ramp_ms)"),
        Param("min_cutoff", "float", 1.0, lo=0.01, hi=120.0, unit="Hz",
              doc="cut-off at rest; low-speed lag is 1/(2π·min_cutoff)"),
        Param("beta", "float", 0.0, lo=0.0, hi=100.0, doc="how fast the cut-off rises with speed"),
        Param("d_cutoff", "float", 1.0, lo=0.01, hi=120.0, unit="Hz", doc="cut-off of the speed estimate"),
        Param("joints", "weights", {}, doc="per-joint weight of the smoothing"),
    )
    RAMPED = ("min_cutoff", "beta", "d_cutoff")

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.mix = Ramp(1.0 if params["enabled"] else 0.0, ctx.ramp_frames)
        lay = ctx.layout
        self._lin = np.concatenate([np.arange(0, 3), np.arange(lay.curves.start, lay.curves.stop)])
        self._state: tuple[F64, F64, F64, F64, float] | None = None  # q̂, rot speed, x̂, lin speed, t
        self._te = 1.0 / ctx.fps

    def update(self, changes: Mapping[str, Any]) -> None:
        super().update(changes)
        if "enabled" in changes:
            self.mix.set(1.0 if changes["enabled"] else 0.0)

    def _off(self) -> bool:
        return not self.mix.ramping and self.mix.current == 0.0 and not self.ramping()

    @classmethod
    def process_rows(cls, filters: Sequence[Filter], windows: Sequence[F64], starts: Sequence[int]) -> Sequence[F64]:
        """One frame of many performers (see :meth:`Filter.process_rows`). Rows switched off (the usual
        case) are their input, as :meth:`process` returns them, with no numpy call; the recursion of a row
        that smooths is sequential per row and runs as :meth:`process`."""
        out: list[F64] = []
        for f, w, s in zip(filters, windows, starts, strict=True):
            assert isinstance(f, Smooth)
            if f._off():
                f._state = None
                out.append(w)  # no history, no look-ahead: the window is the frame
            else:
                out.append(f.process(w, s, 1))
        return out

    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        if self._off():
            self._state = None  # off: restart from the live input when switched on
            return x
        lay = self.ctx.layout
        j = lay.n_joints
        mix = self.mix.take(n)
        mincut = per_frame(self.ramps["min_cutoff"].take(n), n)
        beta = per_frame(self.ramps["beta"].take(n), n)
        dcut = per_frame(self.ramps["d_cutoff"].take(n), n)
        wj, wc = self.take_weights(n)
        times = self.times(start, start + n)
        rot_in = lay.rot_view(x)
        lin_in = x[:, self._lin]
        out = x.copy()
        rot_out = np.empty_like(rot_in)
        lin_out = np.empty_like(lin_in)
        for i in range(n):
            q = rot_in[i]
            v = lin_in[i]
            t = float(times[i])
            if self._state is None:
                q_hat, rs, x_hat, ls = q.copy(), np.zeros(j), v.copy(), np.zeros(len(v))
            else:
                q_prev, rs_prev, x_prev, ls_prev, t_prev = self._state
                if t > t_prev:
                    self._te = t - t_prev
                te = self._te
                ad = _alpha(float(dcut[i]), te)
                rs = ad * (Q.angle_between(q_prev, q) / te) + (1.0 - ad) * rs_prev
                q_hat = Q.slerp(q_prev, q, _alpha(mincut[i] + beta[i] * rs, te))
                ls = ad * ((v - x_prev) / te) + (1.0 - ad) * ls_prev
                x_hat = x_prev + _alpha(mincut[i] + beta[i] * np.abs(ls), te) * (v - x_prev)
            self._state = (q_hat, rs, x_hat, ls, t)
            rot_out[i] = q_hat
            lin_out[i] = x_hat
        kj = wj * column(mix)
        blended = rot_out if isinstance(kj, float) and kj == 1.0 else Q.slerp(rot_in, rot_out, kj)
        out[:, lay.rot] = blended.reshape(n, 4 * j)
        klin = np.empty((n, len(self._lin)))
        klin[:, :3] = column(mix)
        if lay.n_curves:
            klin[:, 3:] = wc * column(mix)
        out[:, self._lin] = lin_in + klin * (lin_out - lin_in)
        return out
