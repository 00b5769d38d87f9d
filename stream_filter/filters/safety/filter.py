"""The safety pass as a filter: its parameters and their live values in Python, its state in preallocated
arrays (the input frames' cache rows, the running sums and ranges, scratch), one kernel call a block."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter.rig import Rig, rig_of

from ..base import Filter, FilterContext, RowCache, frames_for_ms
from ..params import Param
from .contact import THIGH_M, TORSO_M
from .feet import SPREAD_MS, UNCROSS_M
from .kernel import F_NAMES, P_NAMES, safety_pass
from .plan import PARTS, S_AXIS, S_FLOOR, S_HI, S_LO, STATE, WIDTH, Plan

__all__ = ["Safety"]

F64 = NDArray[np.float64]
_F = {name: i for i, name in enumerate(F_NAMES)}
_P = {name: i for i, name in enumerate(P_NAMES)}


class Safety(Filter):
    name = "safety"
    WANTS_SOURCE = True
    PARAMS = (
        Param("enabled", "bool", False, live=False, doc="the body-safety pass on or off"),
        Param("lookahead_ms", "float", 0.0, lo=0.0, hi=1000.0, live=False, unit="ms",
              doc="its own look-ahead: more of the input's future for contact detection (the stages before "
                  "it lend theirs anyway)"),
        Param("heading", "bool", True, doc="keep the input's facing direction (pelvis yaw)"),
        Param("hinges", "bool", True, doc="keep knee and elbow flexion inside the input's range (+ margin)"),
        Param("hinge_margin_deg", "float", 10.0, lo=0.0, hi=45.0, unit="deg",
              doc="how far past the input's own flexion range a knee or elbow may go"),
        Param("feet", "bool", True, doc="pin feet where the input plants them (two-bone IK); uncross ankles"),
        Param("contact_m", "float", 0.06, lo=0.01, hi=0.3, unit="m",
              doc="a foot point this close to the input's floor is in contact, pinned (scaled by leg length)"),
        Param("release_m", "float", 0.12, lo=0.02, hi=0.5, unit="m",
              doc="height above the floor where the pin has faded out (scaled by leg length)"),
        Param("self_contact", "bool", True, doc="keep forearms and hands out of the torso and the opposite thigh"),
        Param("clearance_m", "float", 0.02, lo=0.0, hi=0.2, unit="m",
              doc="clearance beyond the measures' radii (0.12 torso, 0.07 thigh; scaled by leg length)"),
    )

    @classmethod
    def lookahead_for(cls, params: Mapping[str, Any], fps: float) -> int:
        return frames_for_ms(params["lookahead_ms"], fps) if params["enabled"] else 0

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.enabled = bool(params["enabled"])
        self.wants_source = self.enabled
        self.lookahead = self.lookahead_for(params, ctx.fps)
        self.spread = frames_for_ms(SPREAD_MS, ctx.fps)
        self.history = self.spread if self.enabled else 0
        sk = ctx.skeleton
        self.rig: Rig = rig_of(sk)
        self.plan: Plan | None = None  # decided once (for a skeleton with positions, on the first frame)
        self._taper_for: tuple[int, F64] | None = None
        if self.enabled and not sk.has_positions:
            self._setup(None)

    @property
    def off(self) -> dict[str, str]:
        return {} if self.plan is None else self.plan.off

    def _setup(self, positions: F64 | None) -> None:
        sk = self.ctx.skeleton
        plan = Plan(sk, self.rig, positions)
        self.plan = plan
        self._cache = RowCache(None, WIDTH, self.history + self.spread + self.lookahead + 512)
        st = np.empty(STATE)
        st[S_AXIS : S_AXIS + 12] = np.tile(plan.left, 4) * 1e-6  # running Σ upper × lower, a faint prior
        st[S_LO : S_LO + 4] = np.inf
        st[S_HI : S_HI + 4] = -np.inf
        st[S_FLOOR : S_FLOOR + 6] = np.inf
        self._state = st
        lay = self.ctx.layout
        fl = np.zeros(len(F_NAMES), dtype=np.int64)
        for part, key in zip(PARTS, ("has_heading", "has_hinges", "has_feet", "has_contact"), strict=True):
            fl[_F[key]] = plan.has[part]
        fl[_F["hinge_local"]] = plan.hinge_local
        fl[_F["same_chain"]] = plan.par_chain_same
        fl[_F["rigid"]] = plan.rigid
        fl[_F["up"]] = plan.up_axis
        fl[_F["pos_col"]] = -1 if lay.pos is None else lay.pos.start
        fl[_F["need_heading"]] = plan.has["heading"] or plan.has["feet"]
        self._flags = fl
        self._prm = np.zeros(len(P_NAMES))
        self._prm[_P["scale"]] = plan.scale
        self._prm[_P["goal_cap"]] = UNCROSS_M * plan.s
        self._tmp = np.zeros(8)
        self._wq = np.zeros((sk.n_joints, 4))
        self._wp = np.zeros((sk.n_joints, 3))
        self._cq = np.zeros((max(plan.arm.shape[1], 1), 4))

    def quiescent(self) -> bool:
        return not self.enabled

    def describe(self) -> dict[str, Any]:
        """What is on, and what is off on this rig and why (the flag the operator sees)."""
        pending = self.enabled and self.plan is None  # a skeleton with positions, before its first frame
        off = self.off
        return {"enabled": self.enabled,
                "on": [p for p in PARTS if self.enabled and not pending and self.params[p] and p not in off],
                "off": dict(off), "pending": pending}

    def _taper(self, ahead: int) -> F64:
        if self._taper_for is None or self._taper_for[0] != ahead:
            k = np.arange(-self.spread, min(self.spread, ahead) + 1)
            self._taper_for = (ahead, np.ascontiguousarray(1.0 - np.abs(k) / (self.spread + 1.0)))
        return self._taper_for[1]

    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        if not self.enabled:
            return x
        if self.plan is None:  # the first frame of a skeleton with positions: what it sends is the body
            first = self.source(start, start + 1) if self.source is not None else x[:1]
            pos = self.ctx.layout.pos_view(first)
            self._setup(None if pos is None else pos[0])
        plan = self.plan
        assert plan is not None
        p = self.params
        has = plan.has
        fl = self._flags
        on = [bool(p[part] and has[part]) for part in PARTS]
        if not any(on):
            return x
        fl[4:8] = on
        prm = self._prm
        s = plan.s
        prm[_P["margin"]] = math.radians(p["hinge_margin_deg"])
        c0 = p["contact_m"] * s
        c1 = max(p["release_m"], p["contact_m"] + 1e-3) * s
        prm[_P["c0"]] = c0
        prm[_P["inv"]] = 1.0 / (c1 - c0)
        prm[_P["r_t"]] = TORSO_M * s
        prm[_P["r_h"]] = THIGH_M * s
        prm[_P["clearance"]] = p["clearance_m"] * s
        rc = self._cache
        ahead = self.source_ahead if self.source is not None else self.lookahead
        lo_f = start - self.history
        src = np.ascontiguousarray(self.source(lo_f, start + n + ahead) if self.source is not None else data)
        out = np.array(x, order="C")
        rc.start_at(lo_f)  # the first call: the cache starts with the copies before frame 0
        f0 = rc.end - lo_f  # the input rows not cached yet
        rc.extend(len(src) - f0)
        win = rc.window(lo_f, start + n + ahead)  # the kernel fills the new rows in place: a view, rows contiguous
        assert win.flags.c_contiguous
        safety_pass(src, f0, win, out, self.history, ahead, fl, prm, self._state, self._taper(ahead), self._tmp,
                    plan.fkj, plan.parents, plan.offsets, plan.off_m, plan.hchain,
                    plan.hinge, plan.hpar,
                    plan.legs, plan.legpar, plan.footj, plan.footoff, plan.toes, plan.toe_of, plan.legf, plan.fv,
                    plan.arm, plan.armpar, plan.elbow_at, plan.endj, plan.endoff, plan.spine, plan.thopp, plan.invl,
                    self._wq, self._wp, self._cq)
        rc.trim(start + n - self.history)
        return out
