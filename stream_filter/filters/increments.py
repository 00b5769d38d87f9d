"""Per-frame increments kept in a ring by absolute frame index, for the filters that work on them.

Lee & Shin (2002) filter orientations through their increments ``w(i) = log(q_i⁻¹ q_{i+1})`` (half-angle
vectors, per joint) — coordinate-invariant, and a unit quaternion by construction once a filtered sum of
them is exponentiated. The linear channels (root translation, curves) use ``x(i+1) − x(i)`` alike. The
cartoon filter and exaggeration's ``mean`` base apply FIR taps to them (``increment_taps`` in
:mod:`~stream_filter.filters.base`), which would cost one logarithm per joint per tap per frame; kept in a
ring instead, each increment is computed once, as the frame it needs arrives.

A ring row ``i % cap`` holds ``w(i)``: ``3J`` values, then the linear columns in the order given. ``end``
(the first increment not yet computed) travels with the ring; :data:`EMPTY` means empty (the filter was idle:
the window rebuilds it, and since an increment is a function of two input rows only, a rebuilt one has
the bits of the one it replaces).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stream_filter import kquat as K
from stream_filter.jit import inline, kernel

__all__ = ["EMPTY", "IncrementRing", "fill_increments", "fir_increments"]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
#: "nothing computed yet": before any frame index a stream can have (frames before the first are negative)
EMPTY = -(2**62)


class IncrementRing:
    """The ring of one filter: ``cap`` rows of ``3J + len(lin)`` values, and where it has got to."""

    __slots__ = ("cap", "end", "lin", "rows")

    def __init__(self, n_joints: int, lin_cols: I64, cap: int) -> None:
        self.lin = np.ascontiguousarray(lin_cols, dtype=np.int64)
        self.cap = int(cap)
        self.rows: F64 = np.zeros((self.cap, 3 * n_joints + len(self.lin)))
        self.end = EMPTY

    def clear(self) -> None:
        self.end = EMPTY


@inline
def fill_increments(data: F64, a: int, upto: int, rows: F64, end: int, nj: int, lin: I64) -> int:
    """Compute ``w(i)`` for ``i`` in ``[end, upto)`` from the window ``data`` (row 0 is frame ``a``) into
    ``rows``; returns the new end. ``end < a`` (:data:`EMPTY` among others) starts at the window's first row."""
    cap = rows.shape[0]
    if end < a:
        end = a
    while end < upto:
        r0 = data[end - a]
        r1 = data[end + 1 - a]
        dst = rows[end % cap]
        for j in range(nj):
            c = 3 + 4 * j
            rx, ry, rz, rw = K.mul_conj(r0[c], r0[c + 1], r0[c + 2], r0[c + 3], r1[c], r1[c + 1], r1[c + 2], r1[c + 3])
            vx, vy, vz = K.log_canonical(rx, ry, rz, rw)
            dst[3 * j] = vx
            dst[3 * j + 1] = vy
            dst[3 * j + 2] = vz
        at = 3 * nj
        for k in range(lin.shape[0]):
            col = lin[k]
            dst[at + k] = r1[col] - r0[col]
        end += 1
    return end


@inline
def fir_increments(rows: F64, first: int, taps: F64, d: F64) -> None:
    """``d[c] = Σ_k taps[k] · w(first + k)[c]``, summed in ``k`` order (any chunking: the same bits)."""
    cap = rows.shape[0]
    width = d.shape[0]
    for c in range(width):
        d[c] = 0.0
    for k in range(taps.shape[0]):
        t = taps[k]
        src = rows[(first + k) % cap]
        for c in range(width):
            d[c] += t * src[c]


@kernel("int64(float64[:, ::1], int64, int64, float64[:, ::1], int64, int64, int64[::1])")
def update_increments(data: F64, a: int, upto: int, rows: F64, end: int, nj: int, lin: I64) -> int:
    """:func:`fill_increments` as a kernel of its own (for a filter that only keeps its ring current)."""
    return fill_increments(data, a, upto, rows, end, nj, lin)
