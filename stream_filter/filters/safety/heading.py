"""Heading: the pelvis's facing direction (its twist about up) is set to the input's.

The pelvis's local rotation is turned about up by ``yaw_in ⊗ yaw_styled⁻¹`` (its parents, if any, only turn
about up), so turns stay the performer's whatever exaggeration, anticipation or re-spacing did. The
input's twist is cached per input frame, normalised (and, for the feet, the left direction of the heading
frame it gives); the styled twist is read unnormalised and divided out at the end. A tiny ``w`` offset
(``1e-150``) keeps a twist defined — the identity — where its up and w parts both vanish.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from stream_filter import kquat as K
from stream_filter.jit import inline

from .plan import C_B, C_LEFT

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@inline
def pelvis_twist(row: F64, hchain: I64, up: int) -> tuple[float, float]:
    """The (up, w) parts of the pelvis's world rotation (the product of local rotations root → pelvis),
    unnormalised, ``w`` offset by ``1e-150``."""
    c = 3 + 4 * hchain[0]
    x, y, z, w = row[c], row[c + 1], row[c + 2], row[c + 3]
    for k in range(1, hchain.shape[0]):
        c = 3 + 4 * hchain[k]
        x, y, z, w = K.mul(x, y, z, w, row[c], row[c + 1], row[c + 2], row[c + 3])
    u = x if up == 0 else (y if up == 1 else z)
    return u, w + 1e-150


@inline
def input_heading(row: F64, cache: F64, hchain: I64, up: int, fv: F64) -> None:
    """Cache the input's twist (normalised) and the heading frame's left direction."""
    bu, bw = pelvis_twist(row, hchain, up)
    nb = math.sqrt(bu * bu + bw * bw)
    bu /= nb
    bw /= nb
    cache[C_B] = bu
    cache[C_B + 1] = bw
    ss, sc, cc = bu * bu, bu * bw, bw * bw
    for a in range(3):  # fv: left, −left + 2(up·left) up, up × left
        cache[C_LEFT + a] = ss * fv[3 + a] + sc * fv[6 + a] + sc * fv[6 + a] + cc * fv[a]


@inline
def keep_heading(row: F64, cache: F64, hchain: I64, up: int) -> None:
    """Turn the pelvis about up so that its world yaw is the input's: ``yaw_in ⊗ yaw_styled⁻¹ ⊗ q``."""
    au, aw = pelvis_twist(row, hchain, up)
    bu, bw = cache[C_B], cache[C_B + 1]
    s = au * bu + aw * bw  # yaw_in ⊗ conj(a): scalar and up parts
    v = aw * bu - au * bw
    cx = v if up == 0 else 0.0
    cy = v if up == 1 else 0.0
    cz = v if up == 2 else 0.0
    c = 3 + 4 * hchain[hchain.shape[0] - 1]
    x, y, z, w = K.mul(cx, cy, cz, s, row[c], row[c + 1], row[c + 2], row[c + 3])
    na = math.sqrt(au * au + aw * aw)
    row[c] = x / na
    row[c + 1] = y / na
    row[c + 2] = z / na
    row[c + 3] = w / na
