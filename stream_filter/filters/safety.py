"""The body-safety pass: the last stage, which keeps a stylised pose a body the input could have made.

Theory of operation
-------------------
Every other filter changes rotations per joint, blind to what the joints add up to. This stage compares
its input — the stylised pose — with the pipeline's own input (the performance, ``Filter.source``) frame
by frame, in world space, and pulls the styled pose back only where it breaks the body in a way the
performance did not. The tests of ``../shared/docs/QUALITY-MEASURES.md`` are the contract: every part
below answers one of its measures, with the same thresholds and a small clearance.

1. **Heading.** The pelvis's facing direction (its twist about up) is set to the input's: the styled
   rotation of the pelvis is turned about up by ``yaw_in ⊗ yaw_styled⁻¹``. Turns stay the performer's
   whatever exaggeration, anticipation or re-spacing did to the root (``heading``).
2. **Hinges.** Knee and elbow flexion — the signed angle between upper and lower bone about the hinge
   axis, as the measure defines it — is kept inside the input's own range plus ``hinge_margin_deg``: the
   running minimum and maximum of the input's flexion (and never more than 5° short of the fold-over and
   hyperextension thresholds the input itself does not cross). The hinge axis is the input's running
   mean of ``upper × lower`` in the upper bone's frame. A flexion outside is rotated back about that axis
   to the bound, a correction of the middle joint's local rotation (``hinges``).
3. **Feet.** A foot point of the input within ``contact_m`` of the input's floor (the running minimum of
   that point's height) is in contact; the pin weight fades to 0 at ``release_m`` and, with look-ahead,
   spreads over the frames around a contact (so it rises before touch-down instead of at it). Where the
   weight is 1 the foot is where the input put it: the ankle by analytic two-bone IK of the leg (law of
   cosines in the plane of the styled knee), the foot's world rotation and the toe's local rotation the
   input's. Between, the target and rotations blend. A hip too far from its target lowers the root by
   the shortfall, so a pinned foot is reached rather than floating (``feet``).
4. **Self-contact.** Forearm and hand points (elbow, 1/3, 2/3, wrist, and 1/3, 2/3 and the end of the
   hand) are kept ``0.12·s + clearance`` from the styled torso polyline (pelvis → spine → neck) and hand
   points ``0.07·s + clearance`` from the opposite thigh. Where a styled arm comes closer and the input's
   did not, the arm's joints (clavicle to hand) are slerped towards the input's local rotations by the
   smallest of ``1/8, 2/8, … 1`` that clears it — found for all offending frames and arms at once
   (``self_contact``).

Forward kinematics is a pointer-doubling product of 4×4 transforms (``⌈log₂ depth⌉`` batched matmuls for
all joints and frames), so a frame costs the same few dozen numpy calls whatever the skeleton. The input's
kinematics and its running statistics are computed once per arriving frame (by absolute index), so any
chunking of the stream gives the same bits.

Rigs: the roles come from :func:`~stream_filter.rig.map_rig`. A part whose roles the rig lacks is turned
off, logged once when the stage is built and listed in :attr:`Safety.off` (a flag the pipeline's
description carries), never guessed. Lengths scale with the leg length (``s`` of the measures).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from .. import quat as Q
from ..logs import get_logger
from ..params import Param
from ..rig import SIDES, Rig, rig_of
from .base import Filter, FilterContext, RowCache, frames_for_ms

__all__ = ["Safety", "fk_transforms", "FkPlan", "two_bone_ik"]

F64 = NDArray[np.float64]
log = get_logger("safety")

TORSO_M: Final = 0.12  # QUALITY-MEASURES.md: self-contact, torso
THIGH_M: Final = 0.07  # ... opposite thigh
HYPER_DEG: Final = -10.0
FOLD_DEG: Final = 150.0
MEASURE_MARGIN_DEG: Final = 5.0  # stay this far inside the measures' thresholds
CANDIDATES: Final = 8  # arm blend factors tried: 1/8 ... 1
SPREAD_MS: Final = 80.0  # a contact's pin weight spreads this far into the look-ahead and the past
_FORE: Final = np.array([0.0, 1 / 3, 2 / 3, 1.0])
_HAND: Final = np.array([1 / 3, 2 / 3, 1.0])
_HINGES: Final = (("left", ("thigh", "shin", "foot")), ("right", ("thigh", "shin", "foot")),
                  ("left", ("upper_arm", "forearm", "hand")), ("right", ("upper_arm", "forearm", "hand")))

# the homogeneous rotation matrix of a unit quaternion as one matmul of the outer product q qᵀ (16) → (9)
_R: Final = np.zeros((16, 9))
for _i, _terms in enumerate((
    ((3, 3, 1), (0, 0, 1), (1, 1, -1), (2, 2, -1)), ((0, 1, 2), (2, 3, -2)), ((0, 2, 2), (1, 3, 2)),
    ((0, 1, 2), (2, 3, 2)), ((3, 3, 1), (0, 0, -1), (1, 1, 1), (2, 2, -1)), ((1, 2, 2), (0, 3, -2)),
    ((0, 2, 2), (1, 3, -2)), ((1, 2, 2), (0, 3, 2)), ((3, 3, 1), (0, 0, -1), (1, 1, -1), (2, 2, 1)),
)):
    for _a, _b, _v in _terms:
        _R[_a * 4 + _b, _i] += _v


_EPS: Final = np.zeros((9, 3))  # a × b = vec(a bᵀ) @ _EPS (the Levi-Civita symbol as a matrix)
for (_a, _b, _c), _v in (((1, 2, 0), 1), ((2, 1, 0), -1), ((2, 0, 1), 1), ((0, 2, 1), -1), ((0, 1, 2), 1),
                         ((1, 0, 2), -1)):
    _EPS[_a * 3 + _b, _c] = _v


def cross(a: F64, b: F64) -> F64:
    """``a × b`` for ``(..., 3)`` arrays, broadcast: one outer product and one matmul (``np.cross`` costs
    several times more per call on small arrays)."""
    outer = a[..., :, None] * b[..., None, :]
    return (outer.reshape(*outer.shape[:-2], 9) @ _EPS)


def rotmats(q: F64) -> F64:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` (xyzw)."""
    outer = (q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 16)
    return (outer @ _R).reshape(*q.shape[:-1], 3, 3)


def quat_of(m: F64) -> F64:
    """Unit quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)`` (the largest-component method,
    accurate over the whole sphere)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    d01, s01 = m[..., 0, 1] + m[..., 1, 0], m[..., 2, 1] - m[..., 1, 2]
    d02, s02 = m[..., 0, 2] + m[..., 2, 0], m[..., 0, 2] - m[..., 2, 0]
    d12, s12 = m[..., 1, 2] + m[..., 2, 1], m[..., 1, 0] - m[..., 0, 1]
    rows = np.stack([
        np.stack([cand[..., 0], d01, d02, s01], -1),
        np.stack([d01, cand[..., 1], d12, s02], -1),
        np.stack([d02, d12, cand[..., 2], s12], -1),
        np.stack([s01, s02, s12, cand[..., 3]], -1),
    ], -2)
    q = np.take_along_axis(rows, k[..., None, None], axis=-2)[..., 0, :]
    return q / np.sqrt(np.vecdot(q, q))[..., None]


class FkPlan:
    """The static part of :func:`fk_transforms` for one skeleton: the pointer-doubling steps."""

    def __init__(self, parents: tuple[int, ...], offsets: F64, scale: float) -> None:
        j = len(parents)
        self.n = j
        self.offsets = np.asarray(offsets, dtype=np.float64) * scale
        self.scale = scale
        ptr = np.array([p if p >= 0 else j for p in parents] + [j], dtype=np.intp)
        depth = np.zeros(j, dtype=np.intp)
        for i, p in enumerate(parents):
            depth[i] = depth[p] + 1 if p >= 0 else 0
        self.steps: list[NDArray[np.intp]] = []
        for _ in range(max(1, math.ceil(math.log2(int(depth.max()) + 1))) if j > 1 else 0):
            self.steps.append(ptr[:j].copy())
            ptr = ptr[ptr]
        self.roots = np.array([i for i, p in enumerate(parents) if p < 0], dtype=np.intp)


def fk_transforms(rot: F64, root: F64, plan: FkPlan, pos: F64 | None = None) -> F64:
    """World transforms ``(n, J, 4, 4)`` (metres) of every joint from local rotations ``(n, J, 4)``, the root
    translation ``(n, 3)`` and (where the skeleton carries them) local positions ``(n, J, 3)``.

    Each joint's local transform is ``[R(q_j) | offset_j]`` (the root's translation is the root's); the
    world transform is the product along the chain to the root, formed by pointer doubling: after step
    ``k`` every joint holds the product of its ``2^k`` nearest links, so ``⌈log₂(depth + 1)⌉`` batched
    matmuls cover every joint of every frame."""
    n = len(rot)
    j = plan.n
    a = np.zeros((n, j + 1, 4, 4))
    a[:, :j, :3, :3] = rotmats(rot)
    t = a[..., :3, 3]  # (n, J + 1, 3), a view
    t[:, :j] = plan.offsets if pos is None else pos * plan.scale
    t[:, plan.roots] = root[:, None] * plan.scale
    a[:, :, 3, 3] = 1.0
    a[:, j, 0, 0] = a[:, j, 1, 1] = a[:, j, 2, 2] = 1.0
    body = a[:, :j]
    for ptr in plan.steps:
        body[:] = a[:, ptr] @ body
    return body


def _unit(v: F64) -> F64:
    n = np.sqrt(np.vecdot(v, v))
    return v / np.maximum(n, 1e-12)[..., None]


def _axis_angle_quat(axis: F64, angle: F64) -> F64:
    """Quaternions rotating by ``angle`` about unit ``axis``."""
    out = np.empty((*angle.shape, 4))
    out[..., :3] = axis * np.sin(0.5 * angle)[..., None]
    out[..., 3] = np.cos(0.5 * angle)
    return out


def _between(u: F64, v: F64) -> tuple[F64, F64]:
    """Axis and angle of the shortest rotation turning direction ``u`` into ``v``."""
    c = cross(u, v)
    s = np.sqrt(np.vecdot(c, c))
    return c / np.maximum(s, 1e-18)[..., None], np.arctan2(s, np.vecdot(u, v))


def two_bone_ik(hip: F64, knee: F64, ankle: F64, target: F64, bend: F64) -> tuple[F64, F64]:
    """Analytic two-bone IK: the new knee position and the new ankle position for a hip → knee → ankle
    chain reaching for ``target`` (all ``(..., 3)``), keeping bone lengths: the knee in the plane normal to ``bend``, the hinge axis (the knee goes where its flexion about it is positive). The ankle reaches
    the target where it is within reach, else the chain points at it, straight (or folded, if too near)."""
    a = np.sqrt(np.vecdot(knee - hip, knee - hip))
    b = np.sqrt(np.vecdot(ankle - knee, ankle - knee))
    to = target - hip
    dist = np.sqrt(np.vecdot(to, to))
    d = np.clip(dist, np.abs(a - b) + 1e-9, a + b - 1e-9)
    along = to / np.maximum(dist, 1e-12)[..., None]
    # the knee goes to the side that makes the flexion about ``bend`` positive: u × l = d·a·sin α·(m × along)
    side = _unit(cross(along, bend))
    cos_a = np.clip((a * a + d * d - b * b) / (2.0 * a * d), -1.0, 1.0)
    new_knee = hip + a[..., None] * (cos_a[..., None] * along + np.sqrt(1.0 - cos_a * cos_a)[..., None] * side)
    new_ankle = hip + d[..., None] * along
    return new_knee, new_ankle


class Safety(Filter):
    name = "safety"
    WANTS_SOURCE = True
    PARAMS = (
        Param("enabled", "bool", False, live=False, doc="the body-safety pass on or off"),
        Param("lookahead_ms", "float", 0.0, lo=0.0, hi=1000.0, live=False, unit="ms",
              doc="its own look-ahead: more of the input's future for contact detection (the stages before "
                  "it already lend theirs)"),
        Param("heading", "bool", True, doc="keep the input's facing direction (pelvis yaw)"),
        Param("hinges", "bool", True, doc="keep knee and elbow flexion inside the input's range (+ margin)"),
        Param("hinge_margin_deg", "float", 10.0, lo=0.0, hi=45.0, unit="deg",
              doc="how far past the input's own flexion range a knee or elbow may go"),
        Param("feet", "bool", True, doc="pin the feet where the input plants them (two-bone IK of the legs)"),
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
        self.lookahead = self.lookahead_for(params, ctx.fps)
        self.spread = frames_for_ms(SPREAD_MS, ctx.fps)
        self.history = self.spread if self.enabled else 0
        sk = ctx.skeleton
        self.rig: Rig = rig_of(sk)
        self.off: dict[str, str] = {}
        self._plan = FkPlan(sk.parents, sk.offsets, sk.unit_m)
        self._cache: RowCache | None = None
        if self.enabled:
            self._setup()

    # -- mapping -------------------------------------------------------------------------------------------
    def _setup(self) -> None:
        rig = self.rig
        sk = self.ctx.skeleton
        self.s = rig.scale
        up = np.zeros(3)
        up[sk.up_axis] = 1.0
        self.up = up
        needs = {
            "heading": ("pelvis",),
            "hinges": tuple(f"{s}_{r}" for s in SIDES for r in ("thigh", "shin", "foot", "upper_arm", "forearm",
                                                                 "hand")),
            "feet": tuple(f"{s}_{r}" for s in SIDES for r in ("thigh", "shin", "foot")),
            "self_contact": ("pelvis", "neck", *(f"{s}_{r}" for s in SIDES
                                                 for r in ("upper_arm", "forearm", "hand", "hand_end", "thigh",
                                                           "shin"))),
        }
        for part, roles in needs.items():
            lacks = rig.lacks(*roles)
            if lacks:
                self.off[part] = "the rig has no " + ", ".join(lacks)
        if "self_contact" not in self.off and len(rig.spine) < 2:
            self.off["self_contact"] = "the rig has no torso polyline (pelvis to neck)"
        for part, why in self.off.items():
            log.info("safety: %s off on this skeleton (%d joints): %s", part, sk.n_joints, why)
        j = sk.n_joints
        if "hinges" not in self.off:
            self.hinge = np.array([[rig[f"{s}_{r}"] for r in roles] for s, roles in _HINGES], dtype=np.intp)
            self.hinge_parent = np.array([sk.parents[m] for m in self.hinge[:, 1]], dtype=np.intp)
            prior = np.tile(rig.left, (4, 1)) * 1e-6
            self._axis_sum = prior
        if "feet" not in self.off:
            legs = np.array([[rig[f"{s}_{r}"] for r in ("thigh", "shin", "foot")] for s in SIDES], dtype=np.intp)
            self.legs = legs
            self.leg_parents = np.array([[sk.parents[k] for k in row] for row in legs], dtype=np.intp)
            toes = [rig.roles.get(f"{s}_toe") for s in SIDES]
            self.toes = np.array([t if t is not None else -1 for t in toes], dtype=np.intp)
            # the foot points: ankle, toe, toe end (as end points on their joints)
            pts = []
            for s in SIDES:
                row = [rig.point(f"{s}_foot")]
                for r in ("toe", "toe_end"):
                    if f"{s}_{r}" in rig:
                        row.append(rig.point(f"{s}_{r}"))
                while len(row) < 3:
                    row.append(row[-1])
                pts.append(row)
            self.foot_joint = np.array([[p.joint for p in row] for row in pts], dtype=np.intp)
            self.foot_off = np.array([[p.offset * sk.unit_m for p in row] for row in pts])
        if "self_contact" not in self.off:
            self.spine = np.array(rig.spine, dtype=np.intp)
            chains = []
            for s in SIDES:
                top = rig.roles.get(f"{s}_clavicle", rig[f"{s}_upper_arm"])
                hand = rig[f"{s}_hand"]
                path = [hand]
                while path[-1] != top:
                    path.append(sk.parents[path[-1]])
                chains.append(list(reversed(path)))
            depth = max(len(c) for c in chains)
            self.arm_chain = np.array([[c[0]] * (depth - len(c)) + c for c in chains], dtype=np.intp)
            self.arm_pad = np.array([[k < depth - len(c) for k in range(depth)] for c in chains])
            self.arm_top_parent = np.array([sk.parents[c[0]] for c in chains], dtype=np.intp)
            self.hand_end = [rig.point(f"{s}_hand_end") for s in SIDES]
            self.elbows = np.array([rig[f"{s}_forearm"] for s in SIDES], dtype=np.intp)
            self.elbow_at = np.array([list(c).index(e) for c, e in zip(self.arm_chain, self.elbows, strict=True)],
                                     dtype=np.intp)
            self.wrists = np.array([rig[f"{s}_hand"] for s in SIDES], dtype=np.intp)
            self.wrist_at = np.full(2, self.arm_chain.shape[1] - 1, dtype=np.intp)
            self.thigh_opp = np.array([[rig[f"{s}_thigh"], rig[f"{s}_shin"]] for s in reversed(SIDES)],
                                      dtype=np.intp)
        if "heading" not in self.off:
            chain = [rig["pelvis"]]
            while sk.parents[chain[-1]] >= 0:
                chain.append(sk.parents[chain[-1]])
            self.heading_chain = np.array(list(reversed(chain)), dtype=np.intp)
        # the input's kinematics and running statistics, once per arriving frame
        self._nj = j
        # cache columns: world transforms (16 J) | flexion, running min, running max (3 × 4) | hinge axis
        # (4 × 3) | foot-point heights (6) | their running floor (6)
        self._c_flex = 16 * j
        self._c_axis = self._c_flex + 12
        self._c_feet = self._c_axis + 12
        self._width = self._c_feet + 12
        self._cache = RowCache(self._input_rows, self._width, self.history + 2 * self.spread + self.lookahead + 512)
        self._floor: F64 | None = None
        self._yaw_in: F64 | None = None
        self._flex_lo: F64 | None = None
        self._flex_hi: F64 | None = None

    def describe(self) -> dict[str, Any]:
        """What is on, and what is off on this rig and why (the flag the operator sees)."""
        parts = ("heading", "hinges", "feet", "self_contact")
        return {"enabled": self.enabled,
                "on": [p for p in parts if self.enabled and self.params[p] and p not in self.off],
                "off": dict(self.off)}

    # -- the input, per arriving frame --------------------------------------------------------------------
    def _input_rows(self, rows: F64) -> F64:
        """For input rows: world transforms, the hinge flexions with their running range, the foot-point
        heights with their running floor and the hinge axis state. In stream order (running state)."""
        lay = self.ctx.layout
        n = len(rows)
        m = fk_transforms(lay.rot_view(rows), rows[:, 0:3], self._plan, lay.pos_view(rows))
        out = np.empty((n, self._width))
        j = self._nj
        out[:, : 16 * j] = m.reshape(n, 16 * j)
        at = self._c_flex
        if "hinges" not in self.off:
            u, low = self._hinge_vectors(m)
            c = cross(u, low)
            acc = self._axis_sum + np.cumsum(c, axis=0)  # (n, 4, 3): running sum of upper × lower
            self._axis_sum = acc[-1].copy()
            axis = _unit(acc)
            flex = np.arctan2(np.vecdot(c, axis), np.vecdot(u, low))
            lo = np.minimum.accumulate(flex, axis=0)
            hi = np.maximum.accumulate(flex, axis=0)
            if self._flex_lo is not None and self._flex_hi is not None:
                lo = np.minimum(lo, self._flex_lo)
                hi = np.maximum(hi, self._flex_hi)
            self._flex_lo, self._flex_hi = lo[-1].copy(), hi[-1].copy()
            out[:, at : at + 4] = flex
            out[:, at + 4 : at + 8] = lo
            out[:, at + 8 : at + 12] = hi
            out[:, self._c_axis : self._c_axis + 12] = axis.reshape(n, 12)
        at = self._c_feet
        if "feet" not in self.off:
            h = self._foot_points(m) @ self.up  # (n, 2, 3)
            h = h.reshape(n, 6)
            fl = np.minimum.accumulate(h, axis=0)
            if self._floor is not None:
                fl = np.minimum(fl, self._floor)
            self._floor = fl[-1].copy()
            out[:, at : at + 6] = h
            out[:, at + 6 : at + 12] = fl
        return out

    def _hinge_vectors(self, m: F64) -> tuple[F64, F64]:
        """Upper and lower bone of each hinge in the upper bone's frame: ``(n, 4, 3)`` each."""
        p = m[..., :3, 3]
        up, mid, low = p[:, self.hinge[:, 0]], p[:, self.hinge[:, 1]], p[:, self.hinge[:, 2]]
        r = m[:, self.hinge[:, 0], :3, :3]
        rt = np.swapaxes(r, -1, -2)
        return (rt @ (mid - up)[..., None])[..., 0], (rt @ (low - mid)[..., None])[..., 0]

    def _foot_points(self, m: F64) -> F64:
        """World positions ``(n, 2, 3, 3)`` of each foot's ankle, toe and toe end."""
        mj = m[:, self.foot_joint]  # (n, 2, 3, 4, 4)
        return mj[..., :3, 3] + (mj[..., :3, :3] @ self.foot_off[..., None])[..., 0]

    # -- the pass ------------------------------------------------------------------------------------------
    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        if not self.enabled:
            return x
        assert self._cache is not None
        lay = self.ctx.layout
        ahead = self.source_ahead if self.source is not None else self.lookahead
        lo_f = start - self.history
        src = self.source(lo_f, start + n + ahead) if self.source is not None else data
        self._cache.update(src, lo_f)
        cache = self._cache.window(lo_f, start + n + ahead)
        self._cache.trim(start + n - self.history)
        here = cache[self.history : self.history + n]
        raw = src[self.history : self.history + n]
        j = self._nj
        m_in = here[:, : 16 * j].reshape(n, j, 4, 4)
        out = x.copy()
        rot = lay.rot_view(out)
        root = out[:, 0:3]
        raw_rot = lay.rot_view(raw)
        p = self.params
        self._yaw_in = None
        if p["heading"] and "heading" not in self.off:
            self._keep_heading(rot, raw_rot)
        m = fk_transforms(rot, root, self._plan, lay.pos_view(out))
        if p["hinges"] and "hinges" not in self.off and self._limit_hinges(m, here, rot):
            m = fk_transforms(rot, root, self._plan, lay.pos_view(out))
        if p["feet"] and "feet" not in self.off:
            pin = self._pin_weights(cache, n)
            for full in (False, True):  # the estimated share, then the input's legs where that fell short
                if not self._uncross(m, m_in, rot, raw_rot, pin, full):
                    break
                m = fk_transforms(rot, root, self._plan, lay.pos_view(out))
            self._pin_feet(m, m_in, pin, cache, n, rot, root, raw_rot)  # keeps m's positions current
        if p["self_contact"] and "self_contact" not in self.off:
            self._guard_arms(m, m_in, rot, raw_rot)
        return out

    # 1. heading ---------------------------------------------------------------------------------------------
    def _keep_heading(self, rot: F64, raw_rot: F64) -> None:
        """Turn the pelvis about up so that its world yaw is the input's."""
        up = self.ctx.skeleton.up_axis
        chain = self.heading_chain
        w_s = rot[:, chain[0]]
        w_i = raw_rot[:, chain[0]]
        for k in chain[1:]:  # the root-to-pelvis path: one or two joints
            w_s = Q.mul(w_s, rot[:, k])
            w_i = Q.mul(w_i, raw_rot[:, k])
        t_s, t_i = _twist(w_s, up), _twist(w_i, up)
        self._yaw_in = t_i  # the input's heading, for the ankles' frame
        corr = Q.mul(t_i, Q.conj(t_s))  # about up: commutes with the yaw-only parents of the pelvis
        pel = chain[-1]
        rot[:, pel] = Q.mul(corr, rot[:, pel])

    # 2. hinges ----------------------------------------------------------------------------------------------
    def _limit_hinges(self, m: F64, here: F64, rot: F64) -> bool:
        at = self._c_flex
        flex_in, run_lo, run_hi = here[:, at : at + 4], here[:, at + 4 : at + 8], here[:, at + 8 : at + 12]
        axis = here[:, self._c_axis : self._c_axis + 12].reshape(len(here), 4, 3)  # the input's, so far
        u, low = self._hinge_vectors(m)
        c = cross(u, low)
        flex = np.arctan2(np.vecdot(c, axis), np.vecdot(u, low))
        margin = math.radians(self.params["hinge_margin_deg"])
        inner = math.radians(MEASURE_MARGIN_DEG)
        lo = np.minimum(flex_in, np.maximum(run_lo - margin, math.radians(HYPER_DEG) + inner))
        hi_cap = np.maximum(run_hi, math.radians(FOLD_DEG)) + math.radians(10.0) - inner
        hi = np.maximum(flex_in, np.minimum(run_hi + margin, hi_cap))
        want = np.clip(flex, lo, hi)
        delta = want - flex
        if not np.count_nonzero(delta):
            return False
        # rotate the lower bone about the hinge axis: a correction of the middle joint's local rotation,
        # the axis carried from the upper bone's frame into the middle joint's parent frame
        r_up = m[:, self.hinge[:, 0], :3, :3]
        r_par = m[:, self.hinge_parent, :3, :3]
        a_world = (r_up @ axis[..., None])[..., 0]
        a_par = (np.swapaxes(r_par, -1, -2) @ a_world[..., None])[..., 0]
        corr = _axis_angle_quat(a_par, delta)
        mids = self.hinge[:, 1]
        rot[:, mids] = Q.mul(corr, rot[:, mids])
        return True

    # 3. feet ------------------------------------------------------------------------------------------------
    def _pin_weights(self, cache: F64, n: int) -> F64:
        """Pin weight ``(n, 2)`` of each foot: 1 in contact, fading to 0 at ``release_m``, spread over the
        frames around a contact that the look-ahead and the history show."""
        at = self._c_feet
        h = cache[:, at : at + 6]
        ahead = len(cache) - self.history - n  # input frames past the last output frame
        s = self.s
        c0, c1 = self.params["contact_m"] * s, max(self.params["release_m"], self.params["contact_m"] + 1e-3) * s
        # each output frame judges heights against the floor as known when it is output (streaming: the
        # input ``ahead`` frames later), so any chunking gives the same weights
        rows = self.history + np.arange(n)
        floor = cache[rows + ahead, at + 6 : at + 12]  # (n, 6)
        back, fwd = self.spread, min(self.spread, ahead)
        k = np.arange(-back, fwd + 1)
        idx = rows[:, None] + k[None, :]  # (n, K)
        u = np.clip((h[idx] - floor[:, None] - c0) / (c1 - c0), 0.0, 1.0)
        w = 1.0 - u * u * (3.0 - 2.0 * u)  # smoothstep fade
        w = w.reshape(n, len(k), 2, 3).max(axis=3)  # a foot is pinned as much as its lowest point
        # a contact's pin reaches out in time, tapered with distance: it rises before touch-down
        taper = 1.0 - np.abs(k) / (self.spread + 1.0)
        return (w * taper[None, :, None]).max(axis=1)

    def _pin_feet(self, m: F64, m_in: F64, c: F64, cache: F64, n: int, rot: F64, root: F64,
                  raw_rot: F64) -> bool:
        if not np.count_nonzero(c):
            return False
        legs = self.legs
        p = m[..., :3, 3]
        pi = m_in[..., :3, 3]
        hip, knee, ankle = p[:, legs[:, 0]], p[:, legs[:, 1]], p[:, legs[:, 2]]  # (n, 2, 3)
        target = ankle + c[..., None] * (pi[:, legs[:, 2]] - ankle)
        # a hip out of reach lowers (moves) the root by the shortfall, weighted by the pin
        reach = np.sqrt(np.vecdot(knee - hip, knee - hip)) + np.sqrt(np.vecdot(ankle - knee, ankle - knee))
        to = target - hip
        dist = np.sqrt(np.vecdot(to, to))
        short = np.maximum(dist - 0.999 * reach, 0.0) * c
        if np.count_nonzero(short):
            shift = (to / np.maximum(dist, 1e-12)[..., None] * short[..., None]).sum(axis=1)  # (n, 3)
            root += shift / self._plan.scale
            hip = hip + shift[:, None]
            knee = knee + shift[:, None]
            ankle = ankle + shift[:, None]
            m[..., :3, 3] += shift[:, None]
        r = m[..., :3, :3]
        if "hinges" not in self.off:
            axis = cache[self.history : self.history + n, self._c_axis : self._c_axis + 6].reshape(n, 2, 3)
            bend = (r[:, legs[:, 0]] @ axis[..., None])[..., 0]
        else:
            bend = cross(ankle - hip, knee - hip)
        new_knee, new_ankle = two_bone_ik(hip, knee, ankle, target, _unit(bend))
        # thigh: turn (knee − hip) onto (new_knee − hip); shin: then turn the carried shin onto the target
        ax1, an1 = _between(_unit(knee - hip), _unit(new_knee - hip))
        d1 = _axis_angle_quat(ax1, an1)  # world
        carried = new_knee + Q.rotate(d1, ankle - knee)
        ax2, an2 = _between(_unit(carried - new_knee), _unit(new_ankle - new_knee))
        d2 = _axis_angle_quat(ax2, an2)
        pin = c > 0.0
        r_thigh_par = r[:, self.leg_parents[:, 0]]
        r_shin_par = r[:, self.leg_parents[:, 1]]
        t_loc = _axis_angle_quat(_local_axis(r_thigh_par, ax1), an1)
        s_par_new = rotmats(d1) @ r_shin_par  # the shin's parent frame after the thigh turned
        s_loc = _axis_angle_quat(_local_axis(s_par_new, ax2), an2)
        th, sh, ft = legs[:, 0], legs[:, 1], legs[:, 2]
        rot[:, th] = np.where(pin[..., None], Q.mul(t_loc, rot[:, th]), rot[:, th])
        # the knees where the IK put them (the self-contact guard reads the thighs; the root shift is in)
        pos = m[..., :3, 3]
        pos[:, sh] = np.where(pin[..., None], new_knee, knee)
        rot[:, sh] = np.where(pin[..., None], Q.mul(s_loc, rot[:, sh]), rot[:, sh])
        # the foot's world rotation goes towards the input's: L' = (d2 d1 W_par)⁻¹ W_f (W_f⁻¹ W_in)^c, where
        # the first factor is d1⁻¹ d2⁻¹ written in the parent's frame and W_f⁻¹ W_in is one matrix → quaternion
        r_fpar = r[:, self.leg_parents[:, 2]]
        undo = Q.mul(_axis_angle_quat(_local_axis(r_fpar, ax1), -an1), _axis_angle_quat(_local_axis(r_fpar, ax2), -an2))
        rel = quat_of(np.swapaxes(r[:, ft], -1, -2) @ m_in[:, ft, :3, :3])  # (n, 2, 4)
        rel = np.where((c >= 1.0)[..., None], rel, Q.power(rel, c))
        f_loc = Q.mul(Q.mul(undo, rot[:, ft]), rel)
        rot[:, ft] = np.where(pin[..., None], f_loc, rot[:, ft])
        has_toe = self.toes >= 0
        if np.any(has_toe):
            toes = self.toes[has_toe]
            ct = c[:, has_toe]
            rot[:, toes] = np.where((ct > 0)[..., None], Q.slerp(rot[:, toes], raw_rot[:, toes], ct), rot[:, toes])
        return True

    def _uncross(self, m: F64, m_in: F64, rot: F64, raw_rot: F64, pin: F64, full: bool,
                 free: NDArray[np.bool_] | None = None) -> bool:
        """Where the styled ankles cross (left right of right in the pelvis heading frame) and the input's do
        not, slerp both legs towards the input's by the share that uncrosses them (the separation taken as
        linear in the share, with a fifth more for what it is not; ``full``: all the way). The ankles are
        judged where the pin will put them (``pin``: the weights of :meth:`_pin_weights`). ``free`` ``(n, 2)``
        limits the change to those legs."""
        ft = self.legs[:, 2]
        yaw = self._yaw_in if self._yaw_in is not None and len(self._yaw_in) == len(m) else \
            _twist(quat_of(m_in[:, self.rig["pelvis"], :3, :3]), self.ctx.skeleton.up_axis)
        left = Q.rotate(yaw, np.broadcast_to(self.rig.left, (len(m), 3)))
        a_s, a_i = m[..., :3, 3][:, ft], m_in[..., :3, 3][:, ft]  # (n, 2, 3)
        a_s = a_s + pin[..., None] * (a_i - a_s)
        sep_s = np.vecdot(a_s[:, 0] - a_s[:, 1], left)
        sep_i = np.vecdot(m_in[:, ft[0], :3, 3] - m_in[:, ft[1], :3, 3], left)
        goal = np.minimum(0.04 * self.s, sep_i)
        need = (sep_s < goal) & (sep_i >= 0.0)
        if not np.count_nonzero(need):
            return False
        f = np.flatnonzero(need)
        share = np.ones(len(f)) if full else \
            np.clip(1.2 * (goal[f] - sep_s[f]) / np.maximum(sep_i[f] - sep_s[f], 1e-9), 0.0, 1.0)
        joints = self.legs.reshape(-1)
        if free is not None:
            share = share[:, None] * np.repeat(free[f], self.legs.shape[1], axis=1)  # (P, 6)
            if not np.count_nonzero(share):
                return False
        else:
            share = np.broadcast_to(share[:, None], (len(f), len(joints)))
        rot[f[:, None], joints] = Q.slerp(rot[f[:, None], joints], raw_rot[f[:, None], joints], share)
        return True

    # 4. self-contact ----------------------------------------------------------------------------------------
    def _arm_points(self, m: F64) -> tuple[F64, F64]:
        """Forearm and hand points ``(n, 2, 7, 3)`` of both arms, and the hand points alone ``(n, 2, 3, 3)``."""
        p = m[..., :3, 3]
        e, w = p[:, self.elbows], p[:, self.wrists]
        ends = np.stack([self._end(m, he) for he in self.hand_end], axis=1)  # (n, 2, 3)
        fore = e[:, :, None] + _FORE[None, None, :, None] * (w - e)[:, :, None]
        hand = w[:, :, None] + _HAND[None, None, :, None] * (ends - w)[:, :, None]
        return np.concatenate([fore, hand], axis=2), hand

    def _end(self, m: F64, e: Any) -> F64:
        mj = m[:, e.joint]
        return mj[..., :3, 3] + mj[..., :3, :3] @ (e.offset * self.ctx.skeleton.unit_m)

    def _distances(self, m: F64) -> tuple[F64, F64]:
        """Per frame and arm: the arm's distance to the torso polyline and the hand's to the opposite
        thigh, ``(n, 2)`` each."""
        p = m[..., :3, 3]
        pts, hand = self._arm_points(m)
        poly = p[:, self.spine]
        d_t = _seg_dist(pts, poly[:, None, :-1], poly[:, None, 1:]).min(axis=(2, 3))
        a = p[:, self.thigh_opp[:, 0]][:, :, None]
        b = p[:, self.thigh_opp[:, 1]][:, :, None]
        d_h = _seg_dist(hand, a, b).min(axis=(2, 3))
        return d_t, d_h

    def _guard_arms(self, m: F64, m_in: F64, rot: F64, raw_rot: F64) -> None:
        s = self.s
        cl = self.params["clearance_m"] * s
        r_t, r_h = TORSO_M * s, THIGH_M * s
        d_t, d_h = self._distances(m)
        bad = (d_t < r_t + cl) | (d_h < r_h + cl)
        if not np.count_nonzero(bad):
            return
        di_t, di_h = self._distances(m_in)
        # act where the input's arm stayed clear of what the styled one enters (else the input did it too)
        need = ((d_t < r_t + cl) & (di_t >= r_t)) | ((d_h < r_h + cl) & (di_h >= r_h))
        if not np.count_nonzero(need):
            return
        f, arm = np.nonzero(need)
        goal_t = np.minimum(r_t + cl, di_t[f, arm])
        goal_h = np.minimum(r_h + cl, di_h[f, arm])
        chain = self.arm_chain[arm]  # (P, D)
        q_s = rot[f[:, None], chain]  # (P, D, 4)
        q_i = raw_rot[f[:, None], chain]
        t = np.arange(1, CANDIDATES + 1) / CANDIDATES  # (K,)
        q_t = Q.slerp(q_s[:, None], q_i[:, None], t[None, :, None])  # (P, K, D, 4)
        pad = self.arm_pad[arm][:, None, :, None]
        q_t = np.where(pad, q_s[:, None], q_t)
        # the arm under each candidate: its chain from the (styled) parent of its top joint
        par = m[f, self.arm_top_parent[arm]]  # (P, 4, 4)
        offs = self._plan.offsets[chain]  # (P, D, 3)
        k_n = len(t)
        world = np.broadcast_to(par[:, None], (len(f), k_n, 4, 4))
        r_w = world[..., :3, :3]
        p_w = world[..., :3, 3]
        pos_d = []
        rot_d = []
        for d in range(chain.shape[1]):  # down the arm: a few links, all offending arms and candidates at once
            p_w = p_w + (r_w @ offs[:, None, d, :, None])[..., 0]
            r_w = r_w @ rotmats(q_t[:, :, d])
            pos_d.append(p_w)
            rot_d.append(r_w)
        pos_all = np.stack(pos_d, axis=2)  # (P, K, D, 3)
        rot_all = np.stack(rot_d, axis=2)
        rows_p = np.arange(len(f))
        elbow = pos_all[rows_p, :, self.elbow_at[arm]]  # (P, K, 3)
        wrist = pos_all[rows_p, :, self.wrist_at[arm]]
        hand_rot = rot_all[rows_p, :, self.wrist_at[arm]]
        # the hand's end: rigidly on the hand as the styled pose has it (fingers keep their pose)
        m_hand = m[f, self.wrists[arm]]
        end_s = np.stack([self._end(m, he) for he in self.hand_end], axis=1)[f, arm]  # (P, 3)
        rel = (np.swapaxes(m_hand[:, :3, :3], -1, -2) @ (end_s - m_hand[:, :3, 3])[..., None])[..., 0]
        end = wrist + (hand_rot @ rel[:, None, :, None])[..., 0]
        fore = elbow[:, :, None] + _FORE[None, None, :, None] * (wrist - elbow)[:, :, None]
        hand = wrist[:, :, None] + _HAND[None, None, :, None] * (end - wrist)[:, :, None]
        pts = np.concatenate([fore, hand], axis=2)  # (P, K, 7, 3)
        p = m[..., :3, 3]
        poly = p[f][:, self.spine]  # (P, S, 3)
        dt = _seg_dist(pts, poly[:, None, :-1], poly[:, None, 1:]).min(axis=(2, 3))  # (P, K)
        opp = self.thigh_opp[arm]
        a = p[f, opp[:, 0]][:, None, None]
        b = p[f, opp[:, 1]][:, None, None]
        dh = _seg_dist(hand, a, b).min(axis=(2, 3))
        ok = (dt >= goal_t[:, None] - 1e-9) & (dh >= goal_h[:, None] - 1e-9)
        ok[:, -1] = True  # the input's own arm: as far as this pass goes
        pick = np.argmax(ok, axis=1)
        chosen = q_t[np.arange(len(f)), pick]  # (P, D, 4)
        rot[f[:, None], chain] = chosen


def _twist(q: F64, up: int) -> F64:
    t = np.zeros_like(q)
    t[..., up] = q[..., up]
    t[..., 3] = q[..., 3]
    n = np.sqrt(np.vecdot(t, t))
    ok = n > 1e-12
    return np.where(ok[..., None], t / np.where(ok, n, 1.0)[..., None], Q.IDENTITY)


def _local_axis(r_par: F64, axis: F64) -> F64:
    """A world axis expressed in the frame whose world rotation matrix is ``r_par``."""
    return (np.swapaxes(r_par, -1, -2) @ axis[..., None])[..., 0]


def _seg_dist(p: F64, a: F64, b: F64) -> F64:
    """Distances ``(..., P, S)`` from points ``p`` ``(..., P, 3)`` to segments ``a → b`` ``(..., S, 3)`` (the
    leading axes broadcast)."""
    ab = (b - a)[..., None, :, :]
    ap = p[..., :, None, :] - a[..., None, :, :]
    den = np.vecdot(ab, ab)
    u = np.clip(np.vecdot(ap, ab) / np.where(den > 1e-18, den, 1.0), 0.0, 1.0)
    d = ap - u[..., None] * ab
    return np.sqrt(np.vecdot(d, d))
