"""The body-safety pass: the last stage, which keeps a stylised pose a body the input could have made.

Theory of operation
-------------------
Every other filter changes rotations per joint, blind to what the joints add up to. This stage compares
its input — the stylised pose — with the pipeline's own input (the performance, ``Filter.source``) frame
by frame, in world space, and pulls the styled pose back only where it breaks the body in a way the
performance did not. The measures of ``../shared/docs/QUALITY-MEASURES.md`` are the contract: each part
answers one of them, with its thresholds and a small clearance.

1. **Heading.** The pelvis's facing direction (its twist about up) is set to the input's: the pelvis's
   local rotation is turned about up by ``yaw_in ⊗ yaw_styled⁻¹`` (its parents, if any, only turn about
   up). Turns stay the performer's whatever exaggeration, anticipation or re-spacing did (``heading``).
2. **Hinges.** Knee and elbow flexion — the signed angle between upper and lower bone about the hinge
   axis, as the measure defines it — stays inside the input's own range plus ``hinge_margin_deg``: the
   running minimum and maximum of the input's flexion, and never within 5° of the hyperextension and
   fold-over thresholds unless the input itself is there. The axis is the input's running mean of
   ``upper × lower`` in the upper bone's frame. Flexion is read from local rotations (no kinematics); one
   outside is turned back to the bound about that axis, a correction of the middle joint (``hinges``).
3. **Feet.** A foot point of the input within ``contact_m`` of the input's floor (the running minimum of
   that point's height) is in contact; the pin weight fades to 0 at ``release_m`` and spreads, tapered,
   over the frames around a contact that the history and the look-ahead show (it rises before
   touch-down, not at it). Pinned, a foot is where the input put it: the ankle by analytic two-bone IK of
   the leg (law of cosines, the knee in the plane normal to the hinge axis), the foot's world rotation
   and the toe's local rotation the input's; partly pinned, target and rotations blend. A hip out of reach
   moves the root by the shortfall, so a pinned foot is reached, not left floating. Before that, ankles
   that would cross (left right of right in the heading frame) where the input's do not are uncrossed
   by slerping the legs towards the input's (``feet``).
4. **Self-contact.** Forearm and hand points (elbow, 1/3, 2/3, wrist; 1/3, 2/3 and the end of the hand)
   are kept ``0.12·s + clearance`` from the styled torso polyline (pelvis → spine → neck) and hand points
   ``0.07·s + clearance`` from the opposite thigh. Where a styled arm comes closer and the input's did
   not, the arm (clavicle to hand) is slerped towards the input's local rotations by the smallest of
   ``1/8, 2/8, … 1`` that clears it — for all offending frames and arms at once (``self_contact``).

Cost: the per-frame path is a fixed few dozen numpy calls over all joints, whatever the skeleton.
Forward kinematics is a pointer-doubling product of 4×4 transforms (``⌈log₂ depth⌉`` batched matmuls),
done once per frame for the newly arrived input frames and the styled frames together; the input's
running statistics are cached by absolute frame index, computed once as each frame arrives, so any
chunking of the stream gives the same bits. The corrective branches (a hinge out of range, crossed
ankles, an arm in the body) cost more, on the frames that need them.

Rigs: the roles come from :func:`~stream_filter.rig.map_rig`. A part whose roles the rig lacks is turned
off, logged once when the stage is built and listed by :meth:`Safety.describe` (``off``), never guessed.
Lengths scale with the leg length (``s`` of the measures).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from stream_filter import quat as Q
from stream_filter.logs import get_logger
from stream_filter.rig import SIDES, EndPoint, Rig, rig_of

from .base import Filter, FilterContext, RowCache, frames_for_ms
from .params import Param

__all__ = ["Safety", "fk_transforms", "FkPlan", "two_bone_ik", "cross", "rotmats", "quat_of", "rotate"]

F64 = NDArray[np.float64]
I64 = NDArray[np.intp]
log = get_logger("safety")

TORSO_M: Final = 0.12  # QUALITY-MEASURES.md: self-contact, torso
THIGH_M: Final = 0.07  # ... opposite thigh
HYPER_DEG: Final = -10.0
FOLD_DEG: Final = 150.0
FOLD_MARGIN_DEG: Final = 10.0
INSIDE_DEG: Final = 5.0  # stay this far inside the measures' thresholds
UNCROSS_M: Final = 0.04  # ankles kept this far apart (scaled) where the input's are not crossed
CANDIDATES: Final = 8  # arm blend factors tried: 1/8 ... 1
_NONE: Final = np.zeros(0, dtype=np.intp)
SPREAD_MS: Final = 80.0  # a contact's pin weight reaches this far into the past and the look-ahead
_FORE: Final = np.array([0.0, 1 / 3, 2 / 3, 1.0])
_HAND: Final = np.array([1 / 3, 2 / 3, 1.0])
#: the measure's forearm and hand points as weights of (elbow, wrist, hand end): elbow, 1/3, 2/3, wrist, then
#: 1/3, 2/3 and the end of wrist → hand end
_ARM_POINTS: Final = np.array([[1 - f, f, 0.0] for f in _FORE] + [[0.0, 1 - f, f] for f in _HAND])
_HINGES: Final = (("left", ("thigh", "shin", "foot")), ("right", ("thigh", "shin", "foot")),
                  ("left", ("upper_arm", "forearm", "hand")), ("right", ("upper_arm", "forearm", "hand")))

# a × b = vec(a bᵀ) @ _EPS (the Levi-Civita symbol as a matrix)
_EPS: Final = np.zeros((9, 3))
for (_a, _b, _c), _v in (((1, 2, 0), 1), ((2, 1, 0), -1), ((2, 0, 1), 1), ((0, 2, 1), -1), ((0, 1, 2), 1),
                         ((1, 0, 2), -1)):
    _EPS[_a * 3 + _b, _c] = _v
# the rotation matrix of a unit quaternion from its outer product q qᵀ: (16) → (9)
_R: Final = np.zeros((16, 9))
for _i, _terms in enumerate((
    ((3, 3, 1), (0, 0, 1), (1, 1, -1), (2, 2, -1)), ((0, 1, 2), (2, 3, -2)), ((0, 2, 2), (1, 3, 2)),
    ((0, 1, 2), (2, 3, 2)), ((3, 3, 1), (0, 0, -1), (1, 1, 1), (2, 2, -1)), ((1, 2, 2), (0, 3, -2)),
    ((0, 2, 2), (1, 3, -2)), ((1, 2, 2), (0, 3, 2)), ((3, 3, 1), (0, 0, -1), (1, 1, -1), (2, 2, 1)),
)):
    for _a, _b, _v in _terms:
        _R[_a * 4 + _b, _i] += _v


def cross(a: F64, b: F64) -> F64:
    """``a × b`` for ``(..., 3)`` arrays, broadcast: an outer product and a matmul per element (``np.cross``
    costs several times more per call on small arrays)."""
    outer = a[..., :, None] * b[..., None, :]
    return (outer.reshape(*outer.shape[:-2], 1, 9) @ _EPS)[..., 0, :]


def rotmats(q: F64) -> F64:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` (xyzw). A matmul per quaternion
    (not one over the stack), so each result is the same whatever else is in the batch."""
    outer = (q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 1, 16)
    return (outer @ _R).reshape(*q.shape[:-1], 3, 3)


def _rotmats_into(q: F64, out: F64) -> None:
    """:func:`rotmats` into ``out`` ``(..., 3, 3)`` (possibly a view), written out entry by entry: on the
    thousands of rotations of an offline block this costs a third of the per-quaternion matmuls."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    out[..., 0, 0] = 1.0 - 2.0 * (yy + zz)
    out[..., 0, 1] = 2.0 * (xy - wz)
    out[..., 0, 2] = 2.0 * (xz + wy)
    out[..., 1, 0] = 2.0 * (xy + wz)
    out[..., 1, 1] = 1.0 - 2.0 * (xx + zz)
    out[..., 1, 2] = 2.0 * (yz - wx)
    out[..., 2, 0] = 2.0 * (xz - wy)
    out[..., 2, 1] = 2.0 * (yz + wx)
    out[..., 2, 2] = 1.0 - 2.0 * (xx + yy)


def rotate(q: F64, v: F64) -> F64:
    """Rotate vectors ``v`` ``(..., 3)`` by unit quaternions ``q`` ``(..., 4)`` (through the matrix: a few calls,
    where ``quat.rotate``'s two ``np.cross`` cost ten times more on small arrays)."""
    return (rotmats(q) @ v[..., None])[..., 0]


def quat_of(m: F64) -> F64:
    """Unit quaternions ``(..., 4)`` (``w >= 0``) of rotation matrices ``(..., 3, 3)`` — from the trace where
    the angle is below about 145°, else by the largest diagonal component (exact over the sphere)."""
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    out = np.empty((*m.shape[:-2], 4))
    w = 0.5 * np.sqrt(np.maximum(1.0 + tr, 0.0))
    out[..., 3] = w
    np.subtract(m[..., 2, 1], m[..., 1, 2], out=out[..., 0])
    np.subtract(m[..., 0, 2], m[..., 2, 0], out=out[..., 1])
    np.subtract(m[..., 1, 0], m[..., 0, 1], out=out[..., 2])
    out[..., :3] /= (4.0 * np.maximum(w, 1e-12))[..., None]
    wide = w < 0.3
    if np.count_nonzero(wide):
        out[wide] = _quat_of_wide(m[wide])
    return out


def _quat_of_wide(m: F64) -> F64:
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
    q = q / np.sqrt(np.vecdot(q, q))[..., None]
    return np.where(q[..., 3:4] < 0.0, -q, q)


class FkPlan:
    """The static part of :func:`fk_transforms` for one skeleton: the pointer-doubling steps and the
    offsets in metres."""

    def __init__(self, parents: tuple[int, ...], offsets: F64, scale: float) -> None:
        j = len(parents)
        self.n = j
        self.offsets = np.asarray(offsets, dtype=np.float64) * scale
        self.scale = scale
        ptr = np.array([p if p >= 0 else j for p in parents] + [j], dtype=np.intp)
        depth = np.zeros(j, dtype=np.intp)
        for i, p in enumerate(parents):
            depth[i] = depth[p] + 1 if p >= 0 else 0
        self.steps: list[I64] = []
        for _ in range(math.ceil(math.log2(int(depth.max()) + 1)) if j > 1 else 0):
            self.steps.append(ptr[:j].copy())
            ptr = ptr[ptr]
        self.roots = np.array([i for i, p in enumerate(parents) if p < 0], dtype=np.intp)
        self._template: F64 | None = None

    def template(self, n: int) -> F64:
        """``(n, J + 1, 4, 4)`` with the constant parts of every transform filled in (a fresh array)."""
        t = self._template
        if t is None:
            t = np.zeros((1, self.n + 1, 4, 4))
            t[:, :, 3, 3] = 1.0
            t[:, self.n] = np.eye(4)
            t[0, : self.n, :3, 3] = self.offsets
            self._template = t
        return np.repeat(t, n, axis=0) if n != 1 else t.copy()


def fk_transforms(rot: F64, root: F64, plan: FkPlan, pos: F64 | None = None) -> F64:
    """World transforms ``(n, J, 4, 4)`` (metres) of every joint from local rotations ``(n, J, 4)``, the root
    translation ``(n, 3)`` and (where the skeleton carries them) local positions ``(n, J, 3)``.

    Each joint's local transform is ``[R(q_j) | offset_j]`` (the root's translation is the root's); the
    world transform is the product along the chain to the root, formed by pointer doubling: after step
    ``k`` every joint holds the product of its ``2^k`` nearest links, so ``⌈log₂(depth + 1)⌉`` batched
    matmuls cover every joint of every frame."""
    n = len(rot)
    j = plan.n
    a = plan.template(n)
    _rotmats_into(rot, a[:, :j, :3, :3])
    t = a[..., :3, 3]  # (n, J + 1, 3), a view
    if pos is not None:
        t[:, :j] = pos * plan.scale
    t[:, plan.roots] = root[:, None] * plan.scale
    body = a[:, :j]
    for ptr in plan.steps:
        body[:] = a[:, ptr] @ body
    return body


def _clip(x: Any, lo: Any, hi: Any) -> Any:
    """``np.clip`` as two ufuncs (its wrapper costs more than the work on small arrays)."""
    return np.minimum(np.maximum(x, lo), hi)


def _unit(v: F64) -> F64:
    return v / np.maximum(np.sqrt(np.vecdot(v, v)), 1e-12)[..., None]


def _axis_angle_quat(axis: F64, angle: F64) -> F64:
    """Quaternions rotating by ``angle`` about unit ``axis``."""
    out = np.empty((*angle.shape, 4))
    np.multiply(axis, np.sin(0.5 * angle)[..., None], out=out[..., :3])
    np.cos(0.5 * angle, out=out[..., 3])
    return out


def _turn_world(u: F64, v: F64) -> F64:
    """The shortest rotation taking unit direction ``u`` to unit ``v``: ``normalize(u × v, 1 + u·v)``."""
    out = np.empty((*u.shape[:-1], 4))
    out[..., :3] = cross(u, v)
    out[..., 3] = 1.0 + np.vecdot(u, v)
    out /= np.sqrt(np.vecdot(out, out))[..., None]
    return out


def _in_frame(q: F64, r_frame: F64) -> F64:
    """A world rotation ``q`` written in the frame whose world rotation matrix is ``r_frame``: the same angle
    about the axis turned by ``r_frameᵀ`` (``R⁻¹ q R``)."""
    out = np.empty(q.shape)
    out[..., :3] = (np.swapaxes(r_frame, -1, -2) @ q[..., :3, None])[..., 0]
    out[..., 3] = q[..., 3]
    return out


def two_bone_ik(hip: F64, a: F64, b: F64, target: F64, bend: F64) -> tuple[F64, F64]:
    """Analytic two-bone IK of a hip → knee → ankle chain with bone lengths ``a`` and ``b``: the new knee
    and ankle positions reaching for ``target`` (``(..., 3)``). The knee lies in the plane normal to
    ``bend`` (the unit hinge axis), on the side where its flexion about it is positive:
    ``upper × lower = d·a·sin α·(m × along)``, so the knee goes along ``m = along × bend``. Out of reach the
    chain points at the target, straight (too near: folded)."""
    to = target - hip
    dist = np.sqrt(np.vecdot(to, to))
    d = _clip(dist, np.abs(a - b) + 1e-9, a + b - 1e-9)
    along = to / np.maximum(dist, 1e-12)[..., None]
    side = _unit(cross(along, bend))
    cos_a = _clip((a * a + d * d - b * b) / (2.0 * a * d), -1.0, 1.0)
    knee = hip + a[..., None] * (cos_a[..., None] * along + np.sqrt(1.0 - cos_a * cos_a)[..., None] * side)
    return knee, hip + d[..., None] * along


def _twist(q: F64, up: int) -> F64:
    """The twist of ``q`` about axis ``up`` (swing–twist, as the heading measure takes it)."""
    t = np.zeros_like(q)
    t[..., up] = q[..., up]
    t[..., 3] = q[..., 3]
    n = np.sqrt(np.vecdot(t, t))
    ok = n > 1e-12
    return np.where(ok[..., None], t / np.where(ok, n, 1.0)[..., None], Q.IDENTITY)


def _seg_dist2(p: F64, a: F64, b: F64) -> F64:
    """Squared distances ``(..., P, S)`` from points ``p`` ``(..., P, 3)`` to segments ``a → b``
    ``(..., S, 3)`` (leading axes broadcast)."""
    ab = (b - a)[..., None, :, :]
    ap = p[..., :, None, :] - a[..., None, :, :]
    u = np.minimum(np.maximum(np.vecdot(ap, ab) / np.maximum(np.vecdot(ab, ab), 1e-18), 0.0), 1.0)
    d = ap - u[..., None] * ab
    return np.vecdot(d, d)


def _seg_dist(p: F64, a: F64, b: F64) -> F64:
    """Distances ``(..., P, S)`` from points ``p`` ``(..., P, 3)`` to segments ``a → b`` ``(..., S, 3)``
    (leading axes broadcast)."""
    ab = (b - a)[..., None, :, :]
    ap = p[..., :, None, :] - a[..., None, :, :]
    den = np.vecdot(ab, ab)
    u = _clip(np.vecdot(ap, ab) / np.where(den > 1e-18, den, 1.0), 0.0, 1.0)
    d = ap - u[..., None] * ab
    return np.sqrt(np.vecdot(d, d))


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
        self.up_axis = sk.up_axis
        up = np.zeros(3)
        up[sk.up_axis] = 1.0
        self.up = up
        def both(*roles: str) -> tuple[str, ...]:
            return tuple(f"{s}_{r}" for s in SIDES for r in roles)

        needs = {
            "heading": ("pelvis",),
            "hinges": both("thigh", "shin", "foot", "upper_arm", "forearm", "hand"),
            "feet": ("pelvis", *both("thigh", "shin", "foot")),
            "self_contact": ("pelvis", "neck", *both("upper_arm", "forearm", "hand", "hand_end", "thigh", "shin")),
        }
        for part, roles in needs.items():
            lacks = rig.lacks(*roles)
            if lacks:
                self.off[part] = "the rig has no " + ", ".join(lacks)
        if "self_contact" not in self.off and len(rig.spine) < 2:
            self.off["self_contact"] = "the rig has no torso polyline (pelvis to neck)"
        if "feet" not in self.off and "hinges" in self.off:
            self.off["feet"] = "the knee hinge axes are needed (hinges are off on this rig)"
        off = self._plan.offsets
        if "hinges" not in self.off:
            h = np.array([[rig[f"{s}_{r}"] for r in roles] for s, roles in _HINGES], dtype=np.intp)
            self.hinge = h
            self.hinge_parent = np.array([sk.parents[m] for m in h[:, 1]], dtype=np.intp)
            # flexion from local rotations where each hinge is parent → child → grandchild (else kinematics)
            self.hinge_local = all(sk.parents[m] == u and sk.parents[lo] == m for u, m, lo in h)
            self.u_rest = off[h[:, 1]]  # the upper bone in its own frame (rest offsets: rotations are local)
            self.l_rest = off[h[:, 2]]
            self._axis_sum = np.tile(rig.left, (4, 1)) * 1e-6  # running Σ upper × lower, a faint prior
            self._flex_lo: F64 | None = None
            self._flex_hi: F64 | None = None
        if "feet" not in self.off:
            legs = np.array([[rig[f"{s}_{r}"] for r in ("thigh", "shin", "foot")] for s in SIDES], dtype=np.intp)
            self.legs = legs
            self.leg_parents = np.array([[sk.parents[k] for k in row] for row in legs], dtype=np.intp)
            self.bone_a = np.linalg.norm(off[legs[:, 1]], axis=-1)  # (2,): thigh and shin lengths, m
            self.bone_b = np.linalg.norm(off[legs[:, 2]], axis=-1)
            if not all(sk.parents[k] == t and sk.parents[f] == k for t, k, f in legs):
                self.off["feet"] = "the legs have joints between hip, knee and ankle"
            toes = [rig.roles.get(f"{s}_toe") for s in SIDES]
            self.toes = np.array([t for t in toes if t is not None], dtype=np.intp)
            self.toe_of = np.array([i for i, t in enumerate(toes) if t is not None], dtype=np.intp)
            pts = []
            for s in SIDES:
                row = [rig.point(f"{s}_foot")] + [rig.point(f"{s}_{r}") for r in ("toe", "toe_end")
                                                  if f"{s}_{r}" in rig]
                pts.append((row + [row[-1]] * 3)[:3])
            self.foot_joint = np.array([[p.joint for p in row] for row in pts], dtype=np.intp)
            self.foot_off = np.array([[p.offset * sk.unit_m for p in row] for row in pts])
        if "self_contact" not in self.off:
            self.spine = np.array(rig.spine, dtype=np.intp)
            chains = []
            for s in SIDES:
                top = rig.roles.get(f"{s}_clavicle", rig[f"{s}_upper_arm"])
                path = [rig[f"{s}_hand"]]
                while path[-1] != top:
                    path.append(sk.parents[path[-1]])
                chains.append(list(reversed(path)))
            if len({len(c) for c in chains}) != 1:
                self.off["self_contact"] = "the arms have different numbers of joints"
            else:
                self.arm_chain = np.array(chains, dtype=np.intp)  # (2, D): top (clavicle) ... hand
                self.arm_top_parent = np.array([sk.parents[c[0]] for c in chains], dtype=np.intp)
                self.elbows = np.array([rig[f"{s}_forearm"] for s in SIDES], dtype=np.intp)
                self.elbow_at = np.array([c.index(e) for c, e in zip(chains, self.elbows, strict=True)],
                                         dtype=np.intp)
                self.wrists = np.array([rig[f"{s}_hand"] for s in SIDES], dtype=np.intp)
                ends: list[EndPoint] = [rig.point(f"{s}_hand_end") for s in SIDES]
                self.end_joint = np.array([e.joint for e in ends], dtype=np.intp)
                self.end_off = np.array([e.offset * sk.unit_m for e in ends])[..., None]  # (2, 3, 1)
                self.thigh_opp = np.array([[rig[f"{s}_thigh"], rig[f"{s}_shin"]] for s in reversed(SIDES)],
                                          dtype=np.intp)
        if "heading" not in self.off or "feet" not in self.off:
            chain = [rig["pelvis"]]
            while sk.parents[chain[-1]] >= 0:
                chain.append(sk.parents[chain[-1]])
            self.heading_chain = [int(k) for k in reversed(chain)]
        for part, why in self.off.items():  # said once, when the stage is built
            log.info("safety: %s off on this skeleton (%d joints): %s", part, sk.n_joints, why)
        # the input, once per arriving frame: transforms (16 J) | flexion, running min, max (12) | hinge axis
        # (12) | foot-point heights (6) | their running floor (6)
        j = sk.n_joints
        self._nj = j
        self._c_flex = 16 * j
        self._c_axis = self._c_flex + 12
        self._c_feet = self._c_axis + 12
        self._c_arms = self._c_feet + 12  # the input arms' torso and opposite-thigh distances (2 + 2)
        self._width = self._c_arms + 4
        self._cache = RowCache(None, self._width, self.history + self.spread + self.lookahead + 512)
        self._floor: F64 | None = None

    def describe(self) -> dict[str, Any]:
        """What is on, and what is off on this rig and why (the flag the operator sees)."""
        parts = ("heading", "hinges", "feet", "self_contact")
        return {"enabled": self.enabled,
                "on": [p for p in parts if self.enabled and self.params[p] and p not in self.off],
                "off": dict(self.off)}

    # -- the input, per arriving frame --------------------------------------------------------------------
    def _input_rows(self, rows: F64, m: F64, arms: tuple[F64, F64] | None) -> F64:
        """Cache rows for newly arrived input rows and their transforms ``m``: the transforms, the hinge
        flexions with their running range and axis, the foot-point heights with their running floor.
        Called in stream order (it carries the running state)."""
        n = len(rows)
        out = np.empty((n, self._width))
        out[:, : self._c_flex] = m.reshape(n, -1)
        if "hinges" not in self.off:
            u, low = self._hinge_vectors(self.ctx.layout.rot_view(rows), m)
            c = cross(u, low)
            # (n, 4, 3): running Σ upper × lower, summed one frame after another from the carried state (so
            # a block adds in the same order as frame-at-a-time processing)
            acc = np.cumsum(np.concatenate([self._axis_sum[None], c]), axis=0)[1:]
            self._axis_sum = acc[-1].copy()
            axis = _unit(acc)
            flex = np.arctan2(np.vecdot(c, axis), np.vecdot(u, low))
            if self._flex_lo is not None and self._flex_hi is not None:
                lo = np.minimum(np.minimum.accumulate(flex, axis=0) if n > 1 else flex, self._flex_lo)
                hi = np.maximum(np.maximum.accumulate(flex, axis=0) if n > 1 else flex, self._flex_hi)
            else:
                lo = np.minimum.accumulate(flex, axis=0)
                hi = np.maximum.accumulate(flex, axis=0)
            self._flex_lo, self._flex_hi = lo[-1].copy(), hi[-1].copy()
            at = self._c_flex
            out[:, at : at + 4] = flex
            out[:, at + 4 : at + 8] = lo
            out[:, at + 8 : at + 12] = hi
            out[:, self._c_axis : self._c_axis + 12] = axis.reshape(n, 12)
        if "feet" not in self.off:
            mj = m[:, self.foot_joint]  # (n, 2, 3, 4, 4)
            h = (mj[..., :3, 3] + (mj[..., :3, :3] @ self.foot_off[..., None])[..., 0]) @ self.up
            h = h.reshape(n, 6)
            fl = np.minimum.accumulate(h, axis=0) if n > 1 or self._floor is None else h
            if self._floor is not None:
                fl = np.minimum(fl, self._floor)
            self._floor = fl[-1].copy()
            out[:, self._c_feet : self._c_feet + 6] = h
            out[:, self._c_feet + 6 : self._c_feet + 12] = fl
        if arms is not None:
            out[:, self._c_arms : self._c_arms + 2] = arms[0]
            out[:, self._c_arms + 2 : self._c_arms + 4] = arms[1]
        return out

    def _hinge_vectors(self, rot: F64, m: F64 | None) -> tuple[F64, F64]:
        """Upper and lower bone of each hinge in the upper bone's frame, ``(n, 4, 3)`` each: from the middle
        joint's local rotation where the hinge is a plain chain (else from the transforms ``m``)."""
        if self.hinge_local:
            return np.broadcast_to(self.u_rest, (len(rot), 4, 3)), rotate(rot[:, self.hinge[:, 1]], self.l_rest)
        assert m is not None
        p = m[..., :3, 3]
        up, mid, low = p[:, self.hinge[:, 0]], p[:, self.hinge[:, 1]], p[:, self.hinge[:, 2]]
        rt = np.swapaxes(m[:, self.hinge[:, 0], :3, :3], -1, -2)
        return (rt @ (mid - up)[..., None])[..., 0], (rt @ (low - mid)[..., None])[..., 0]

    # -- the pass ------------------------------------------------------------------------------------------
    def process(self, data: F64, start: int, n: int) -> F64:
        x = self.center(data, n)
        p = self.params
        if not self.enabled or not any(p[part] and part not in self.off
                                       for part in ("heading", "hinges", "feet", "self_contact")):
            return x
        cache_rc = self._cache
        assert cache_rc is not None
        lay = self.ctx.layout
        ahead = self.source_ahead if self.source is not None else self.lookahead
        lo_f = start - self.history
        src = self.source(lo_f, start + n + ahead) if self.source is not None else data
        out = x.copy()
        rot = lay.rot_view(out)
        root = out[:, 0:3]
        raw_rot = lay.rot_view(src[self.history : self.history + n])
        p = self.params
        cache_rc.start_at(lo_f)  # the first call: the cache starts with the copies before frame 0
        new_from = cache_rc.end - lo_f  # the source rows not cached yet
        fresh = src[new_from:]
        cached_here = cache_rc.end >= start + n  # this call's own frames arrived earlier (look-ahead)

        yaw_in = None
        if (p["heading"] and "heading" not in self.off) or (p["feet"] and "feet" not in self.off):
            yaw_in = self._heading_of(raw_rot)
        if p["heading"] and "heading" not in self.off:
            assert yaw_in is not None
            self._keep_heading(rot, yaw_in)
        if p["hinges"] and "hinges" not in self.off and self.hinge_local and cached_here:
            here = cache_rc.window(start, start + n)
            self._limit_hinges(rot, here, None)
        # one pass of kinematics for the new input frames and the styled frames together
        both = np.concatenate([fresh, out]) if len(fresh) else out
        m_all = fk_transforms(lay.rot_view(both), both[:, 0:3], self._plan, lay.pos_view(both))
        guard = p["self_contact"] and "self_contact" not in self.off
        # the arms' distances of the new input frames and of the styled ones, in one go
        dist = self._distances(m_all) if guard else None
        nf = len(fresh)
        if nf:
            cache_rc.append(self._input_rows(fresh, m_all[:nf], None if dist is None else
                                             (dist[0][:nf], dist[1][:nf])))
        m = m_all[nf:]
        cache = cache_rc.window(lo_f, start + n + ahead)
        cache_rc.trim(start + n - self.history)
        here = cache[self.history : self.history + n]
        m_in = here[:, : self._c_flex].reshape(n, self._nj, 4, 4)
        stale_arms, legs_moved = _NONE, False
        pos = lay.pos_view(out)

        def refresh(f: I64) -> None:  # kinematics again for the frames a correction changed
            m[f] = fk_transforms(rot[f], root[f], self._plan, None if pos is None else pos[f])

        if p["hinges"] and "hinges" not in self.off and not (self.hinge_local and cached_here):
            changed = self._limit_hinges(rot, here, m)
            if len(changed):
                refresh(changed)
                stale_arms = changed
        if p["feet"] and "feet" not in self.off:
            assert yaw_in is not None
            pin = self._pin_weights(cache, n)
            for full in (False, True):  # the estimated share, then the input's legs where that fell short
                changed = self._uncross(m, m_in, rot, raw_rot, pin, yaw_in, full)
                if not len(changed):
                    break
                refresh(changed)
                legs_moved = True
            if self._pin_feet(m, m_in, pin, here, rot, root, raw_rot):  # keeps m's positions current
                legs_moved = True
        if guard:
            assert dist is not None
            self._guard_arms(m, m_in, rot, raw_rot, here, (dist[0][nf:], dist[1][nf:]), stale_arms, legs_moved)
        return out

    # 1. heading ---------------------------------------------------------------------------------------------
    def _heading_of(self, rot: F64) -> F64:
        """The pelvis's twist about up from local rotations (the root-to-pelvis chain)."""
        chain = self.heading_chain
        w = rot[:, chain[0]]
        for k in chain[1:]:  # one joint on CMU and Unity rigs, two on Blender and Biped ones
            w = Q.mul(w, rot[:, k])
        return _twist(w, self.up_axis)

    def _keep_heading(self, rot: F64, yaw_in: F64) -> None:
        """Turn the pelvis about up so that its world yaw is the input's."""
        corr = Q.mul(yaw_in, Q.conj(self._heading_of(rot)))  # about up: commutes with yaw-only parents
        pel = self.heading_chain[-1]
        rot[:, pel] = Q.mul(corr, rot[:, pel])

    # 2. hinges ----------------------------------------------------------------------------------------------
    def _limit_hinges(self, rot: F64, here: F64, m: F64 | None) -> I64:
        """Turn flexions outside their bounds back to them; the frames changed."""
        at = self._c_flex
        flex_in, run_lo, run_hi = here[:, at : at + 4], here[:, at + 4 : at + 8], here[:, at + 8 : at + 12]
        axis = here[:, self._c_axis : self._c_axis + 12].reshape(len(here), 4, 3)  # the input's, so far
        u, low = self._hinge_vectors(rot, m)
        c = cross(u, low)
        flex = np.arctan2(np.vecdot(c, axis), np.vecdot(u, low))
        margin = math.radians(self.params["hinge_margin_deg"])
        inner = math.radians(INSIDE_DEG)
        lo = np.minimum(flex_in, np.maximum(run_lo - margin, math.radians(HYPER_DEG) + inner))
        hi_cap = np.maximum(run_hi, math.radians(FOLD_DEG)) + math.radians(FOLD_MARGIN_DEG) - inner
        hi = np.maximum(flex_in, np.minimum(run_hi + margin, hi_cap))
        delta = _clip(flex, lo, hi) - flex
        if not np.count_nonzero(delta):
            return _NONE
        # turn the lower bone about the hinge axis (upper bone's frame) by delta: a correction of the middle
        # joint's local rotation, the axis carried into the middle joint's parent frame
        if self.hinge_local:  # a plain chain: the parent frame is the upper bone's
            a_par = axis
        else:
            assert m is not None
            r_up = m[:, self.hinge[:, 0], :3, :3]
            r_par = m[:, self.hinge_parent, :3, :3]
            a_par = (np.swapaxes(r_par, -1, -2) @ (r_up @ axis[..., None]))[..., 0]
        mids = self.hinge[:, 1]
        rot[:, mids] = Q.mul(_axis_angle_quat(a_par, delta), rot[:, mids])
        return np.flatnonzero(np.any(delta != 0.0, axis=1))

    # 3. feet ------------------------------------------------------------------------------------------------
    def _pin_weights(self, cache: F64, n: int) -> F64:
        """Pin weight ``(n, 2)`` of each foot: 1 in contact, fading to 0 at ``release_m``, spread over the
        frames around a contact that the history and the look-ahead show. Each output frame judges heights
        against the floor as known when it is output (the input ``ahead`` frames later), so any chunking
        gives the same weights."""
        at = self._c_feet
        h = cache[:, at : at + 6]
        ahead = len(cache) - self.history - n
        s = self.s
        c0 = self.params["contact_m"] * s
        c1 = max(self.params["release_m"], self.params["contact_m"] + 1e-3) * s
        rows = self.history + np.arange(n)
        floor = cache[rows + ahead, at + 6 : at + 12]  # (n, 6)
        k = np.arange(-self.spread, min(self.spread, ahead) + 1)
        u = _clip((h[rows[:, None] + k] - floor[:, None] - c0) * (1.0 / (c1 - c0)), 0.0, 1.0)  # (n, K, 6)
        w = 1.0 - u * u * (3.0 - 2.0 * u)  # smoothstep fade
        w = w.reshape(n, len(k), 2, 3).max(axis=3)  # a foot is pinned as much as its lowest point
        w *= (1.0 - np.abs(k) / (self.spread + 1.0))[None, :, None]  # tapered with distance in time
        return w.max(axis=1)

    def _uncross(self, m: F64, m_in: F64, rot: F64, raw_rot: F64, pin: F64, yaw_in: F64, full: bool) -> I64:
        """Where the styled ankles would cross (left right of right in the heading frame), judged where the
        pin will put them, and the input's do not, slerp both legs towards the input's by the share that
        uncrosses them (the separation taken as linear in the share, with a fifth more; ``full``: all the
        way)."""
        ft = self.legs[:, 2]
        left = rotate(yaw_in, self.rig.left)
        a_s, a_i = m[..., :3, 3][:, ft], m_in[..., :3, 3][:, ft]  # (n, 2, 3)
        a_s = a_s + pin[..., None] * (a_i - a_s)
        sep_s = np.vecdot(a_s[:, 0] - a_s[:, 1], left)
        sep_i = np.vecdot(a_i[:, 0] - a_i[:, 1], left)
        goal = np.minimum(UNCROSS_M * self.s, sep_i)
        need = (sep_s < goal) & (sep_i >= 0.0)
        if not np.count_nonzero(need):
            return _NONE
        f = np.flatnonzero(need)
        share = np.ones(len(f)) if full else \
            _clip(1.2 * (goal[f] - sep_s[f]) / np.maximum(sep_i[f] - sep_s[f], 1e-9), 0.0, 1.0)
        joints = self.legs.reshape(-1)
        rot[f[:, None], joints] = Q.slerp(rot[f[:, None], joints], raw_rot[f[:, None], joints], share[:, None])
        return f

    def _pin_feet(self, m: F64, m_in: F64, c: F64, here: F64, rot: F64, root: F64, raw_rot: F64) -> bool:
        """Two-bone IK of both legs towards the pinned ankle targets (see the module docstring); whether any
        leg moved."""
        pin = c > 0.0
        if not np.count_nonzero(pin):
            return False
        legs = self.legs
        pos = m[..., :3, 3]
        pl = pos[:, legs]  # (n, 2, 3 joints, 3)
        hip, knee, ankle = pl[:, :, 0], pl[:, :, 1], pl[:, :, 2]
        target = ankle + c[..., None] * (m_in[..., :3, 3][:, legs[:, 2]] - ankle)
        # a hip out of reach moves the root by the shortfall, weighted by the pin
        to = target - hip
        dist = np.sqrt(np.vecdot(to, to))
        short = np.maximum(dist - 0.999 * (self.bone_a + self.bone_b), 0.0) * c
        if np.count_nonzero(short):
            shift = (to * (short / np.maximum(dist, 1e-12))[..., None]).sum(axis=1)  # (n, 3)
            root += shift / self._plan.scale
            pos += shift[:, None]
            hip = hip + shift[:, None]
            knee = knee + shift[:, None]
            ankle = ankle + shift[:, None]
        r = m[..., :3, :3]
        r_legs = r[:, legs]  # (n, 2, 3, 3, 3)
        axis = here[:, self._c_axis : self._c_axis + 6].reshape(-1, 2, 3, 1)  # knees' hinge axes, thigh frame
        bend = (r_legs[:, :, 0] @ axis)[..., 0]
        new_knee, new_ankle = two_bone_ik(hip, self.bone_a, self.bone_b, target, _unit(bend))
        # thigh: (knee − hip) onto (new_knee − hip); shin: the carried shin onto (new_ankle − new_knee). A turn
        # from unit u to v is normalize(u × v, 1 + u·v); written in a frame, its axis is turned into it.
        ba, bb = self.bone_a[:, None], self.bone_b[:, None]
        u1, v1 = (knee - hip) / ba, (new_knee - hip) / ba
        d1 = _turn_world(u1, v1)
        t_loc = _in_frame(d1, r[:, self.leg_parents[:, 0]])  # in the thigh's parent frame
        r1 = rotmats(d1)
        u2 = (r1 @ ((ankle - knee) / bb)[..., None])[..., 0]
        v2 = (new_ankle - new_knee) / bb
        d2 = _turn_world(u2, v2)
        # the shin's parent is the thigh, turned by d1: the shin's local turn is d2 written in r1 · r_thigh
        s_loc = _in_frame(d2, r1 @ r_legs[:, :, 0])
        th, sh, ft = legs[:, 0], legs[:, 1], legs[:, 2]
        every = bool(pin.all())
        p4 = pin[..., None]
        # the foot's world rotation towards the input's: L' = (d2 d1 W_shin)⁻¹ W_foot (W_foot⁻¹ W_in)^c, and
        # (d2 d1 W_shin)⁻¹ W_foot = L_foot turned back by (d2 d1)⁻¹ written in the shin's frame
        rel = quat_of(np.swapaxes(r_legs[:, :, 2], -1, -2) @ m_in[:, ft, :3, :3])  # W_foot⁻¹ W_in
        full = c >= 1.0
        partial = not bool(full.all())
        if partial:
            rel = np.where(full[..., None], rel, Q.power(rel, c))
        back = _in_frame(Q.conj(Q.mul(d2, d1)), r_legs[:, :, 1])
        new_th = Q.mul(t_loc, rot[:, th])
        new_sh = Q.mul(s_loc, rot[:, sh])
        new_ft = Q.mul(Q.mul(back, rot[:, ft]), rel)
        if every:
            rot[:, th], rot[:, sh], rot[:, ft] = new_th, new_sh, new_ft
        else:
            rot[:, th] = np.where(p4, new_th, rot[:, th])
            rot[:, sh] = np.where(p4, new_sh, rot[:, sh])
            rot[:, ft] = np.where(p4, new_ft, rot[:, ft])
        if len(self.toes):
            ct = c[:, self.toe_of]
            q_toe = rot[:, self.toes]
            raw_toe = raw_rot[:, self.toes]
            if partial:
                rot[:, self.toes] = np.where((ct >= 1.0)[..., None], raw_toe,
                                             np.where((ct > 0.0)[..., None], Q.slerp(q_toe, raw_toe, ct), q_toe))
            else:
                rot[:, self.toes] = raw_toe
        # the knees where the IK put them (the self-contact guard reads the thighs)
        pos[:, legs[:, 1]] = new_knee if every else np.where(p4, new_knee, knee)
        return True

    # 4. self-contact ----------------------------------------------------------------------------------------
    def _distances(self, m: F64) -> tuple[F64, F64]:
        """Per frame and arm: the arm's distance to the torso polyline and the hand's to the opposite
        thigh, ``(n, 2)`` each."""
        pos = m[..., :3, 3]
        e, w = pos[:, self.elbows], pos[:, self.wrists]
        mj = m[:, self.end_joint]
        end = mj[..., :3, 3] + (mj[..., :3, :3] @ self.end_off)[..., 0]
        return self._point_distances(pos, e, w, end)

    def _thigh_distances(self, m: F64) -> F64:
        """Per frame and arm, the hand's distance to the opposite thigh ``(n, 2)``."""
        pos = m[..., :3, 3]
        w = pos[:, self.wrists]
        mj = m[:, self.end_joint]
        end = mj[..., :3, 3] + (mj[..., :3, :3] @ self.end_off)[..., 0]
        hand = w[..., None, :] + _HAND[:, None] * (end - w)[..., None, :]
        th_a = pos[:, self.thigh_opp[:, 0]][:, :, None]
        th_b = pos[:, self.thigh_opp[:, 1]][:, :, None]
        return _seg_dist(hand, th_a, th_b).min(axis=(-1, -2))

    def _point_distances(self, pos: F64, e: F64, w: F64, end: F64) -> tuple[F64, F64]:
        """Torso and opposite-thigh distances for elbows ``e``, wrists ``w`` and hand ends ``end``
        ``(..., 2, 3)``; ``pos`` the frames' joint positions (leading axis the same). The seven arm points of
        each arm against the torso's segments and its opposite thigh in one pass."""
        pts = _ARM_POINTS @ np.stack([e, w, end], axis=-2)  # (..., 2, 7, 3)
        poly = pos[:, self.spine]
        lead = pts.shape[:-3]
        n_s = len(self.spine) - 1
        extra = (1,) * (len(lead) - 1)
        shape = (*lead, 2, n_s, 3)
        seg_a = np.concatenate([np.broadcast_to(poly[:, :-1].reshape(len(poly), *extra, 1, n_s, 3), shape),
                                pos[:, self.thigh_opp[:, 0]].reshape(len(poly), *extra, 2, 1, 3)
                                * np.ones((*lead, 1, 1, 1))], axis=-2)
        seg_b = np.concatenate([np.broadcast_to(poly[:, 1:].reshape(len(poly), *extra, 1, n_s, 3), shape),
                                pos[:, self.thigh_opp[:, 1]].reshape(len(poly), *extra, 2, 1, 3)
                                * np.ones((*lead, 1, 1, 1))], axis=-2)
        d2 = _seg_dist2(pts, seg_a, seg_b)  # (..., 2, 7, S + 1)
        d_t = np.sqrt(d2[..., :n_s].min(axis=(-1, -2)))
        d_h = np.sqrt(d2[..., 4:, n_s].min(axis=-1))  # the hand's points (1/3, 2/3, end) to the thigh
        return d_t, d_h

    def _guard_arms(self, m: F64, m_in: F64, rot: F64, raw_rot: F64, here: F64, dist: tuple[F64, F64],
                    stale_arms: I64, legs_moved: bool) -> None:
        s = self.s
        cl = self.params["clearance_m"] * s
        r_t, r_h = TORSO_M * s, THIGH_M * s
        d_t, d_h = dist
        if len(stale_arms):  # a hinge correction after the kinematics moved these frames' arms
            d_t, d_h = d_t.copy(), d_h.copy()
            d_t[stale_arms], d_h[stale_arms] = self._distances(m[stale_arms])
        if legs_moved:  # the legs moved (pinned, uncrossed): the hands' distances to the thighs again
            d_h = self._thigh_distances(m)
        close_t, close_h = d_t < r_t + cl, d_h < r_h + cl
        if not (np.count_nonzero(close_t) or np.count_nonzero(close_h)):
            return
        di_t, di_h = here[:, self._c_arms : self._c_arms + 2], here[:, self._c_arms + 2 : self._c_arms + 4]
        # act where the input's arm stayed clear of what the styled one enters (else the input did it too)
        need = (close_t & (di_t >= r_t)) | (close_h & (di_h >= r_h))
        if not np.count_nonzero(need):
            return
        f, arm = np.nonzero(need)
        goal_t = np.minimum(r_t + cl, di_t[f, arm])
        goal_h = np.minimum(r_h + cl, di_h[f, arm])
        chain = self.arm_chain[arm]  # (P, D)
        q_s = rot[f[:, None], chain]  # (P, D, 4)
        t = np.arange(1, CANDIDATES + 1) / CANDIDATES
        q_t = Q.slerp(q_s[:, None], raw_rot[f[:, None], chain][:, None], t[None, :, None])  # (P, K, D, 4)
        # the arm under each candidate, down its chain from the (styled) parent of its top joint
        par = m[f, self.arm_top_parent[arm]]  # (P, 4, 4)
        k_n = len(t)
        r_w = np.broadcast_to(par[:, None, :3, :3], (len(f), k_n, 3, 3))
        p_w = np.broadcast_to(par[:, None, :3, 3], (len(f), k_n, 3))
        offs = self._plan.offsets[chain]  # (P, D, 3)
        mats = rotmats(q_t)  # (P, K, D, 3, 3)
        pos_d = []
        for d in range(chain.shape[1]):  # a few links, all offending arms and candidates at once
            p_w = p_w + (r_w @ offs[:, None, d, :, None])[..., 0]
            r_w = r_w @ mats[:, :, d]
            pos_d.append(p_w)
        pos_all = np.stack(pos_d, axis=2)  # (P, K, D, 3)
        rows = np.arange(len(f))
        elbow = pos_all[rows, :, self.elbow_at[arm]]  # (P, K, 3)
        wrist = p_w
        # the hand's end rides rigidly on the hand (the fingers keep their styled pose)
        m_hand = m[f, self.wrists[arm]]
        mj = m[f, self.end_joint[arm]]
        end_s = mj[:, :3, 3] + (mj[:, :3, :3] @ self.end_off[arm])[..., 0]
        rel = (np.swapaxes(m_hand[:, :3, :3], -1, -2) @ (end_s - m_hand[:, :3, 3])[..., None])  # (P, 3, 1)
        end = wrist + (r_w @ rel[:, None])[..., 0]
        pos_f = m[f, :, :3, 3]  # (P, J, 3)
        # both arms' slots, this arm's in its own (the other's points far away are never nearest)
        far = np.full((len(f), k_n, 2, 3), 1e6)
        e2, w2, n2 = far.copy(), far.copy(), far
        e2[rows, :, arm], w2[rows, :, arm], n2[rows, :, arm] = elbow, wrist, end
        dt, dh = self._point_distances(pos_f, e2, w2, n2)
        dt, dh = dt[rows, :, arm], dh[rows, :, arm]  # (P, K)
        ok = (dt >= goal_t[:, None] - 1e-9) & (dh >= goal_h[:, None] - 1e-9)
        ok[:, -1] = True  # the input's own arm: as far as this pass goes
        rot[f[:, None], chain] = q_t[rows, np.argmax(ok, axis=1)]
