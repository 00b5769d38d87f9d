"""The two ends of a chain, as kernels: what a pose must be to go in, and what it is made to be going out.

**In** (:func:`ingest`): a frame is admitted only as a pose — every value finite, every quaternion of unit
length (``|q|`` within 5% of 1, :data:`UNIT_NORM2`) — and made hemisphere-continuous with the frame before
(each quaternion's sign flipped where its dot with the previous one is negative: filters assume
neighbouring frames are close). The raw row and its meta (time, pass-through values) are kept as they came,
for output and bypass.

**Out** (:func:`emit`): each rotation is put back in the sender's own hemisphere (the sign of its dot with
the raw input of the same frame: multiplying by ±1 is exact, so a chain of neutral filters returns the
input bit for bit), and the output is held to the contract the input was admitted under. Where a stage gave
something else — a NaN from arithmetic on a body it could not measure, a quaternion grown off unit length —
each joint that is not a pose (its rotation and position together; joint 0 with the root translation) and
each blend-shape value that is not finite goes out as the input's value of that frame, and is counted.
``bypass`` sends the raw input.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import NDArray

from .jit import kernel

__all__ = ["UNIT_NORM2", "OK", "NOT_FINITE", "NOT_UNIT", "validate", "ingest", "emit"]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
#: the squared norms a quaternion may have to count as a rotation, in and out: |q| in [0.95, 1.05]
UNIT_NORM2: Final = (0.9025, 1.1025)
OK, NOT_FINITE, NOT_UNIT = 0, 1, 2


@kernel("int64(float64[:, ::1], float64[:, ::1], int64)")
def validate(data: F64, meta: F64, nj: int) -> int:
    """:data:`OK`, or why the rows are not poses: :data:`NOT_FINITE` (a value, or a time, is NaN or
    infinite), :data:`NOT_UNIT` (a quaternion is not of unit length)."""
    lo, hi = UNIT_NORM2
    for i in range(data.shape[0]):
        for c in range(meta.shape[1]):
            if not math.isfinite(meta[i, c]):
                return NOT_FINITE
        row = data[i]
        for c in range(row.shape[0]):
            if not math.isfinite(row[c]):
                return NOT_FINITE
        for j in range(nj):
            k = 3 + 4 * j
            n2 = row[k] * row[k] + row[k + 1] * row[k + 1] + row[k + 2] * row[k + 2] + row[k + 3] * row[k + 3]
            if not lo <= n2 <= hi:
                return NOT_UNIT
    return OK


@kernel("int64(float64[:, ::1], float64[:, ::1], int64, float64[::1], boolean, float64[:, ::1], float64[:, ::1])")
def ingest(data: F64, meta: F64, nj: int, prev: F64, has_prev: bool, fresh: F64, held: F64) -> int:
    """Validate the rows (:func:`validate`; nothing is written unless they are poses) and write them out:
    ``fresh`` the hemisphere-continuous rows the first stage takes, ``held`` the meta and the raw row of each
    frame side by side. ``prev`` (``J*4``) is the last rotation ingested, updated; ``has_prev`` false for the
    first frame of a stream."""
    status = validate(data, meta, nj)
    if status != OK:
        return status
    m = meta.shape[1]
    width = data.shape[1]
    for i in range(data.shape[0]):
        row = data[i]
        f = fresh[i]
        h = held[i]
        for c in range(m):
            h[c] = meta[i, c]
        for c in range(width):
            h[m + c] = row[c]
            f[c] = row[c]
        for j in range(nj):
            k = 3 + 4 * j
            p = 4 * j
            if has_prev or i > 0:
                d = f[k] * prev[p] + f[k + 1] * prev[p + 1] + f[k + 2] * prev[p + 2] + f[k + 3] * prev[p + 3]
                if d < 0.0:
                    f[k], f[k + 1], f[k + 2], f[k + 3] = -f[k], -f[k + 1], -f[k + 2], -f[k + 3]
            prev[p], prev[p + 1], prev[p + 2], prev[p + 3] = f[k], f[k + 1], f[k + 2], f[k + 3]
    return OK


@kernel("int64(float64[:, ::1], float64[:, ::1], int64, int64, int64, int64, int64, boolean, float64[:, ::1],"
        " boolean[::1])")
def emit(styled: F64, held: F64, m: int, nj: int, pos_col: int, c0: int, nc: int, bypass: bool, out: F64,
         repaired: NDArray[np.bool_]) -> int:
    """The rows that leave (module docstring) into ``out``: ``styled`` back in the hemisphere of the raw rows
    (``held[:, m:]``), every joint and curve that is not a pose replaced by the raw one and marked in
    ``repaired`` (``J`` joints then ``C`` curves; only set, never cleared). Returns how many were replaced."""
    lo, hi = UNIT_NORM2
    width = out.shape[1]
    count = 0
    for i in range(out.shape[0]):
        raw = held[i, m:]
        o = out[i]
        if bypass:
            for c in range(width):
                o[c] = raw[c]
            continue
        s = styled[i]
        for c in range(width):
            o[c] = s[c]
        for j in range(nj):
            k = 3 + 4 * j
            x, y, z, w = o[k], o[k + 1], o[k + 2], o[k + 3]
            n2 = x * x + y * y + z * z + w * w
            ok = lo <= n2 <= hi  # a NaN fails it too
            if ok and pos_col >= 0:
                q = pos_col + 3 * j
                ok = math.isfinite(o[q]) and math.isfinite(o[q + 1]) and math.isfinite(o[q + 2])
            if ok and j == 0:
                ok = math.isfinite(o[0]) and math.isfinite(o[1]) and math.isfinite(o[2])
            if not ok:
                for c in range(4):
                    o[k + c] = raw[k + c]
                if pos_col >= 0:
                    for c in range(3):
                        o[pos_col + 3 * j + c] = raw[pos_col + 3 * j + c]
                if j == 0:
                    for c in range(3):
                        o[c] = raw[c]
                repaired[j] = True
                count += 1
                continue
            if x * raw[k] + y * raw[k + 1] + z * raw[k + 2] + w * raw[k + 3] < 0.0:
                o[k], o[k + 1], o[k + 2], o[k + 3] = -x, -y, -z, -w
        for c in range(nc):
            if not math.isfinite(o[c0 + c]):
                o[c0 + c] = raw[c0 + c]
                repaired[nj + c] = True
                count += 1
    return count
