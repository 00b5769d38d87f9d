"""Vectorised unit-quaternion algebra in **xyzw** order (the order VMC and Unity use).

Every function takes arrays shaped ``(..., 4)`` (quaternions) or ``(..., 3)`` (vectors) and broadcasts over
the leading axes, so one call covers all joints (and all frames of a block). Nothing here loops over joints.

Conventions
-----------
* ``log(q)`` returns the *half-angle* vector ``axis * theta / 2`` (the vector part of the quaternion
  logarithm); ``exp`` is its inverse. ``2 * log(q)`` is the usual rotation vector.
* ``mul(a, b)`` is the Hamilton product: rotating by ``mul(a, b)`` applies ``b`` first, then ``a``
  (``v' = a b v b* a*``). A child's world rotation is ``mul(parent_world, child_local)``.
* Euler angles follow BVH: for channels listed as ``Zrotation Yrotation Xrotation`` the rotation is
  ``Rz(a0) @ Ry(a1) @ Rx(a2)`` acting on column vectors, i.e. ``q = qz * qy * qx``.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "IDENTITY",
    "mul",
    "conj",
    "normalize",
    "canonical",
    "log",
    "log_canonical",
    "mul_conj",
    "exp",
    "power",
    "slerp",
    "slerp_pairs",
    "slerp_coefficients",
    "angle",
    "angle_between",
    "rotate",
    "continuous",
    "from_axis_angle",
    "from_euler",
    "to_euler",
    "left_matrix",
]

F64 = NDArray[np.float64]

IDENTITY: Final = np.array([0.0, 0.0, 0.0, 1.0])
_CONJ: Final = np.array([-1.0, -1.0, -1.0, 1.0])


def _product_table() -> NDArray[np.float64]:
    """The 16x4 matrix M with ``mul(a, b) = vec(a ⊗ b outer) @ M`` (a bilinear form as one matmul)."""
    x, y, z, w = 0, 1, 2, 3
    terms = {
        x: ((w, x, 1), (x, w, 1), (y, z, 1), (z, y, -1)),
        y: ((w, y, 1), (y, w, 1), (z, x, 1), (x, z, -1)),
        z: ((w, z, 1), (z, w, 1), (x, y, 1), (y, x, -1)),
        w: ((w, w, 1), (x, x, -1), (y, y, -1), (z, z, -1)),
    }
    table = np.zeros((16, 4))
    for out, products in terms.items():
        for i, j, sign in products:
            table[i * 4 + j, out] = sign
    return table


_MUL: Final = _product_table()
_MUL3: Final = _MUL.reshape(4, 4, 4)


def _left_table(conj_a: bool) -> NDArray[np.float64]:
    """The 4x16 matrix T with ``(a @ T).reshape(4, 4) = L(a)``, the left-multiplication matrix of ``a``
    (of ``conj(a)`` when asked), so ``a ⊗ b = L(a) b``."""
    t = np.zeros((4, 16))
    for i in range(4):
        sign = -1.0 if conj_a and i < 3 else 1.0
        for j in range(4):
            for o in range(4):
                t[i, o * 4 + j] = sign * _MUL[i * 4 + j, o]
    return t


_LEFT: Final = _left_table(False)
_LEFT_CONJ: Final = _left_table(True)


def mul(a: F64, b: F64, out: F64 | None = None) -> F64:
    """Hamilton product ``a ⊗ b``, broadcast over leading axes (into ``out`` when given).

    Built as ``L(a) b`` with ``L(a) = a @ T`` (one matmul against a constant table) and one batched dot:
    three numpy calls instead of the sixteen products a component-wise formula needs, which is what
    dominates for ~50 joints.
    """
    left = (a @ _LEFT).reshape((*a.shape[:-1], 4, 4))
    return np.vecdot(left, b[..., None, :], out=out)


def mul_conj(a: F64, b: F64, out: F64 | None = None) -> F64:
    """``conj(a) ⊗ b`` — the rotation from ``a`` to ``b`` — in one product (no separate conjugate)."""
    left = (a @ _LEFT_CONJ).reshape((*a.shape[:-1], 4, 4))
    return np.vecdot(left, b[..., None, :], out=out)


def left_matrix(a: F64) -> F64:
    """The 4x4 matrices ``L(a)`` with ``L(a) @ b == mul(a, b)``; shape ``(..., 4, 4)``."""
    return np.einsum("...a,abo->...ob", a, _MUL3)


def conj(q: F64) -> F64:
    """Conjugate (the inverse of a unit quaternion)."""
    return q * _CONJ


def normalize(q: F64) -> F64:
    """Scale to unit length."""
    return q / np.sqrt(np.vecdot(q, q))[..., None]


def canonical(q: F64) -> F64:
    """The representative with ``w >= 0`` (the same rotation; makes ``log`` principal)."""
    return np.where(q[..., 3:4] < 0.0, -q, q)


def log(q: F64) -> F64:
    """Half-angle vector ``axis * theta/2`` of a unit quaternion.

    Not canonicalised: for ``w < 0`` the result has length in ``(pi/2, pi]`` (the "long way round"), which
    keeps the map continuous along a hemisphere-continuous stream. Call :func:`canonical` first for the
    principal value.
    """
    v = q[..., :3]
    n = np.sqrt(np.vecdot(v, v))
    half = np.arctan2(n, q[..., 3])
    return v * (half / np.maximum(n, 1e-300))[..., None]


def log_canonical(q: F64, out: F64 | None = None) -> F64:
    """``log(canonical(q))``: the principal half-angle vector (rotation angle in ``[0, π]``), fused (into
    ``out`` when given)."""
    v = q[..., :3]
    w = q[..., 3]
    n = np.sqrt(np.vecdot(v, v))
    scale = np.copysign(np.arctan2(n, np.abs(w)) / np.maximum(n, 1e-300), w)
    return np.multiply(v, scale[..., None], out=out)


def exp(v: F64) -> F64:
    """Inverse of :func:`log`: the unit quaternion ``(sin|v| v/|v|, cos|v|)``."""
    h = np.sqrt(np.vecdot(v, v))
    out = np.empty((*v.shape[:-1], 4))
    hs = h + 1e-300  # sin(h)/h -> 1 at h = 0; the offset vanishes for any h that matters
    np.multiply(v, (np.sin(hs) / hs)[..., None], out=out[..., :3])
    np.cos(h, out=out[..., 3])
    return out


def power(q: F64, t: ArrayLike, max_half: float | F64 | None = None, out: F64 | None = None) -> F64:
    """``q**t`` along the shortest arc from identity: the rotation angle times ``t`` (about the same axis).

    Fused ``exp(t·log(canonical(q)))``; ``max_half`` optionally caps the resulting *half* angle (radians).
    ``out`` (shaped like ``q``, not overlapping it) receives the result in place.
    """
    v = q[..., :3]
    w = q[..., 3]
    n = np.sqrt(np.vecdot(v, v))
    half = np.arctan2(n, np.abs(w)) * t
    if max_half is not None:
        half = np.minimum(half, max_half)
    if out is None:
        out = np.empty(q.shape)
    capped = max_half is not None and (
        max_half <= np.pi if isinstance(max_half, float) else bool(np.all(max_half <= np.pi))
    )
    if capped:
        # sin(half) >= 0 for half in [0, pi], so the sign of w can be copied onto the ratio
        np.multiply(v, np.copysign(np.sin(half) / (n + 1e-300), w)[..., None], out=out[..., :3])
    else:
        np.multiply(v, (np.sin(half) * np.copysign(1.0 / (n + 1e-300), w))[..., None], out=out[..., :3])
    np.cos(half, out=out[..., 3])
    return out


def slerp(a: F64, b: F64, t: ArrayLike) -> F64:
    """Spherical interpolation ``a → b`` at ``t`` (any real ``t``; ``t > 1`` extrapolates).

    Takes the shorter arc. A tiny offset on θ makes ``sin((1−t)θ)/sin θ`` tend to ``1 − t`` for coincident
    inputs without a branch, and ``t = 0`` gives ``a`` exactly. ``arccos`` of the dot is imprecise only
    for tiny angles, where the weights tend to ``(1−t, t)`` whatever the angle, so the result stays
    accurate.
    """
    d = np.vecdot(a, b)
    neg = d < 0.0
    if np.count_nonzero(neg):
        b = np.where(neg[..., None], -b, b)
        d = np.abs(d)
    # sin(xθ)/sin(θ) -> x as θ -> 0; the offset vanishes for any θ that matters
    theta = np.arccos(np.minimum(d, 1.0)) + 1e-300
    if isinstance(t, float):
        sines = np.sin(np.multiply.outer(np.array((1.0 - t, t, 1.0)), theta))
        k0 = sines[0] / sines[2]
        k1 = sines[1] / sines[2]
    else:
        t = np.asarray(t, dtype=np.float64)
        s = np.sin(theta)
        k0 = np.sin((1.0 - t) * theta) / s
        k1 = np.sin(t * theta) / s
    return a * k0[..., None] + b * k1[..., None]


def slerp_coefficients(t: ArrayLike) -> F64:
    """The sine coefficients ``(1 − t, t, 1)`` stacked on a new first axis, for :func:`slerp_pairs`."""
    t = np.asarray(t, dtype=np.float64)
    return np.stack([1.0 - t, t, np.ones_like(t)])


def slerp_pairs(ab: F64, coef: F64) -> F64:
    """:func:`slerp` of ``ab[0] → ab[1]`` (``ab`` is ``(2, ..., 4)``) at the ``t`` that ``coef`` holds
    (from :func:`slerp_coefficients`, shape ``(3, ...)``), with the same arithmetic and so the same bits.

    For a fixed ``t`` (a cached plan) this saves the per-call work: the three sines are one call and the
    two weights one division."""
    d = np.vecdot(ab[0], ab[1])
    neg = d < 0.0
    if np.count_nonzero(neg):
        ab = np.stack([ab[0], np.where(neg[..., None], -ab[1], ab[1])])
        d = np.abs(d)
    theta = np.arccos(np.minimum(d, 1.0)) + 1e-300
    sines = np.sin(coef * theta)
    w = ab * (sines[:2] / sines[2])[..., None]
    return w[0] + w[1]


def angle(q: F64) -> F64:
    """Rotation angle in ``[0, pi]`` (radians) of each quaternion."""
    v = q[..., :3]
    return 2.0 * np.arctan2(np.sqrt(np.vecdot(v, v)), np.abs(q[..., 3]))


def angle_between(a: F64, b: F64) -> F64:
    """Angle in ``[0, pi]`` of the rotation taking ``a`` to ``b``; accurate at small angles."""
    d = np.vecdot(a, b)
    b = np.where((d < 0.0)[..., None], -b, b)
    diff = a - b
    summ = a + b
    return 4.0 * np.arctan2(
        np.sqrt(np.vecdot(diff, diff)), np.sqrt(np.vecdot(summ, summ))
    )


def rotate(q: F64, v: F64) -> F64:
    """Rotate vectors ``v`` by unit quaternions ``q`` (``v + 2w(u×v) + 2u×(u×v)``)."""
    u = q[..., :3]
    w = q[..., 3:4]
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def continuous(q: F64, prev: F64 | None = None) -> tuple[F64, NDArray[np.float64]]:
    """Hemisphere continuity along axis 0: flip signs so consecutive quaternions have ``dot >= 0``.

    ``q`` is ``(T, ..., 4)``; ``prev`` the last quaternion before the block (or ``None``). Returns the
    continuous quaternions and the per-element signs applied (``±1``, shape ``(T, ...)``), so a caller can
    restore the sender's own sign convention later. Vectorised as a cumulative product of sign changes.
    """
    d = np.empty(q.shape[:-1])
    if prev is None:
        d[0] = 1.0
    else:
        d[0] = np.vecdot(q[0], prev)
    if len(q) > 1:
        d[1:] = np.vecdot(q[1:], q[:-1])
    flips = np.where(d < 0.0, -1.0, 1.0)
    signs: F64 = np.cumprod(flips, axis=0, dtype=np.float64)
    return q * signs[..., None], signs


def from_axis_angle(axis: ArrayLike, theta: ArrayLike) -> F64:
    """Quaternion of a rotation by ``theta`` radians about unit ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    half = 0.5 * theta
    out = np.empty((*np.broadcast_shapes(axis.shape[:-1], theta.shape), 4))
    out[..., :3] = axis * np.sin(half)[..., None]
    out[..., 3] = np.cos(half)
    return out


_AXIS_INDEX: Final = {"X": 0, "Y": 1, "Z": 2}


def _elementary(axis: int, angle_rad: F64) -> F64:
    half = 0.5 * angle_rad
    out = np.zeros((*angle_rad.shape, 4))
    out[..., axis] = np.sin(half)
    out[..., 3] = np.cos(half)
    return out


def from_euler(angles: F64, order: str) -> F64:
    """Quaternions from Euler angles (radians) ``(..., len(order))`` in BVH channel order.

    ``order`` lists the axes as the channels do, e.g. ``"ZYX"``: ``q = qZ(a0) ⊗ qY(a1) ⊗ qX(a2)``. Any
    number of axes (1–3, repeats allowed) is accepted.
    """
    if not order or any(c not in _AXIS_INDEX for c in order):
        raise ValueError(f"rotation order must be made of X, Y, Z; got {order!r}")
    q = _elementary(_AXIS_INDEX[order[0]], angles[..., 0])
    for k in range(1, len(order)):
        q = mul(q, _elementary(_AXIS_INDEX[order[k]], angles[..., k]))
    return q


def _matrix_entries(q: F64) -> F64:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def _nearest_turn(a: F64, ref: F64) -> F64:
    """``a + 2πk`` closest to ``ref``."""
    return a + 2.0 * np.pi * np.round((ref - a) / (2.0 * np.pi))


def to_euler(q: F64, order: str, ref: F64 | None = None) -> F64:
    """Euler angles (radians) ``(..., 3)`` for three distinct axes in BVH channel order.

    A rotation has two Tait–Bryan solutions and each angle is defined modulo 2π. Without ``ref`` the
    principal solution is returned (middle angle in ``[-π/2, π/2]``). With ``ref`` (same shape as the
    output) the solution *and* the turn of each angle closest to ``ref`` are chosen: this is how a BVH
    writer keeps a file's own wrap-around convention (angles beyond ±180°) and how a stream of angles
    stays continuous. At gimbal lock the first angle is taken from ``ref`` (or 0) and the last solved.
    """
    if len(order) != 3 or len(set(order)) != 3 or any(c not in _AXIS_INDEX for c in order):
        raise ValueError(f"to_euler needs three distinct axes; got {order!r}")
    i, j, k = (_AXIS_INDEX[c] for c in order)
    parity = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    m = _matrix_entries(q)
    cos_b = np.hypot(m[..., i, i], m[..., i, j])
    beta = np.arctan2(parity * m[..., i, k], cos_b)
    alpha = np.arctan2(-parity * m[..., j, k], m[..., k, k])
    gamma = np.arctan2(-parity * m[..., i, j], m[..., i, i])
    gimbal = cos_b < 1e-12
    if np.any(gimbal):
        # Only a0 ± a2 is determined: keep the reference's first angle and solve the last exactly.
        a0 = np.where(gimbal, 0.0 if ref is None else ref[..., 0], alpha)
        first = _elementary(i, a0)
        middle = _elementary(j, beta)
        rest = mul(conj(mul(first, middle)), q)  # = rotation about axis k by gamma
        g_fix = 2.0 * np.arctan2(rest[..., k], rest[..., 3])
        alpha = a0
        gamma = np.where(gimbal, g_fix, gamma)
    sol = np.stack([alpha, beta, gamma], axis=-1)
    if ref is None:
        return sol
    alt = np.stack([alpha + np.pi, np.pi - beta, gamma + np.pi], axis=-1)
    sol = _nearest_turn(sol, ref)
    alt = _nearest_turn(alt, ref)
    use_alt = np.abs(alt - ref).sum(axis=-1) < np.abs(sol - ref).sum(axis=-1)
    return np.where(use_alt[..., None], alt, sol)
