"""Quaternion algebra inside kernels: scalar components in, tuples out (xyzw, as :mod:`stream_filter.quat`).

These are compiled into each kernel that calls them (:func:`stream_filter.jit.inline`), so a product is
sixteen multiplications on registers, with no array and no call. The formulas and conventions are those of
:mod:`stream_filter.quat` (the numpy algebra the tests use as an independent oracle): ``mul(a, b)`` applies
``b`` first; ``log`` gives the half-angle vector; tiny offsets (``1e-300``) make ``sin(x)/x`` and the slerp
weights tend to their limits without a branch.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .jit import inline

__all__ = ["mul", "mul_conj", "exp", "log_canonical", "slerp", "load", "store", "dot", "angle_between"]

Quat = tuple[float, float, float, float]
F64 = NDArray[np.float64]


@inline
def mul(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float) -> Quat:
    """Hamilton product ``a ⊗ b``."""
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by + ay * bw + az * bx - ax * bz,
            aw * bz + az * bw + ax * by - ay * bx,
            aw * bw - ax * bx - ay * by - az * bz)


@inline
def mul_conj(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float) -> Quat:
    """``conj(a) ⊗ b``: the rotation from ``a`` to ``b``."""
    return (aw * bx - ax * bw - ay * bz + az * by,
            aw * by - ay * bw - az * bx + ax * bz,
            aw * bz - az * bw - ax * by + ay * bx,
            aw * bw + ax * bx + ay * by + az * bz)


@inline
def exp(vx: float, vy: float, vz: float) -> Quat:
    """The unit quaternion ``(sin|v| v/|v|, cos|v|)`` of a half-angle vector."""
    h = math.sqrt(vx * vx + vy * vy + vz * vz)
    hs = h + 1e-300
    k = math.sin(hs) / hs
    return (vx * k, vy * k, vz * k, math.cos(h))


@inline
def log_canonical(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """The principal half-angle vector (rotation angle in ``[0, π]``)."""
    n = math.sqrt(x * x + y * y + z * z)
    k = math.copysign(math.atan2(n, abs(w)) / max(n, 1e-300), w)
    return (x * k, y * k, z * k)


@inline
def dot(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float) -> float:
    return ax * bx + ay * by + az * bz + aw * bw


@inline
def slerp(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float,
          t: float) -> Quat:
    """Spherical interpolation ``a → b`` at ``t`` along the shorter arc; ``t = 0`` gives ``a`` exactly."""
    d = ax * bx + ay * by + az * bz + aw * bw
    if d < 0.0:
        bx, by, bz, bw, d = -bx, -by, -bz, -bw, -d
    theta = math.acos(min(d, 1.0)) + 1e-300
    s = math.sin(theta)
    k0 = math.sin((1.0 - t) * theta) / s
    k1 = math.sin(t * theta) / s
    return (ax * k0 + bx * k1, ay * k0 + by * k1, az * k0 + bz * k1, aw * k0 + bw * k1)


@inline
def angle_between(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float,
                  bw: float) -> float:
    """Angle in ``[0, π]`` of the rotation taking ``a`` to ``b``, accurate at small angles."""
    if ax * bx + ay * by + az * bz + aw * bw < 0.0:
        bx, by, bz, bw = -bx, -by, -bz, -bw
    dx, dy, dz, dw = ax - bx, ay - by, az - bz, aw - bw
    sx, sy, sz, sw = ax + bx, ay + by, az + bz, aw + bw
    return 4.0 * math.atan2(math.sqrt(dx * dx + dy * dy + dz * dz + dw * dw),
                            math.sqrt(sx * sx + sy * sy + sz * sz + sw * sw))


@inline
def load(a: F64, i: int) -> Quat:
    """The quaternion at ``a[i : i + 4]`` (a row of packed values)."""
    return (a[i], a[i + 1], a[i + 2], a[i + 3])


@inline
def store(a: F64, i: int, x: float, y: float, z: float, w: float) -> None:
    a[i] = x
    a[i + 1] = y
    a[i + 2] = z
    a[i + 3] = w
