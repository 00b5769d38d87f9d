"""Forward kinematics: world positions and rotations of joints from a packed pose row. One implementation,
for the safety pass (per frame, inside its kernel), the quality measures (whole takes) and the rig mapper
(the rest pose).

A joint's world rotation is its parent's times its local rotation (``mul(parent_world, local)``: the local
rotation applies first); its world position is the parent's plus the parent's world rotation applied to
its local offset — the frame's own local position where the skeleton carries positions, else the rest
offset. A root sits at the root translation. ``parents[i] < i`` (:class:`~stream_filter.pose.Skeleton`), so
one pass in index order visits every parent before its children: ``J`` products and rotations, nothing
else.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import kquat as K
from .jit import inline, kernel
from .pose import FrameBlock, Skeleton

__all__ = ["forward_kinematics", "rest_positions", "fk_row", "rotate"]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@inline
def rotate(qx: float, qy: float, qz: float, qw: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
    """``v`` rotated by the unit quaternion ``q`` (``v + 2w(u×v) + 2u×(u×v)``, as :func:`stream_filter.quat.rotate`)."""
    cx = qy * vz - qz * vy
    cy = qz * vx - qx * vz
    cz = qx * vy - qy * vx
    ex = qy * cz - qz * cy
    ey = qz * cx - qx * cz
    ez = qx * cy - qy * cx
    return (vx + 2.0 * (qw * cx + ex), vy + 2.0 * (qw * cy + ey), vz + 2.0 * (qw * cz + ez))


@inline
def fk_row(row: F64, joints: I64, parents: I64, offsets: F64, pos_col: int, scale: float, wq: F64, wp: F64) -> None:
    """World rotations ``wq[j]`` and positions ``wp[j]`` (times ``scale``) of the ``joints`` (ascending, closed
    under parents) for one packed data row. ``pos_col`` is the first local-position column (``-1``: the
    skeleton has none, the rest ``offsets`` are used)."""
    for k in range(joints.shape[0]):
        j = joints[k]
        c = 3 + 4 * j
        lx, ly, lz, lw = row[c], row[c + 1], row[c + 2], row[c + 3]
        p = parents[j]
        if p < 0:
            wq[j, 0], wq[j, 1], wq[j, 2], wq[j, 3] = lx, ly, lz, lw
            wp[j, 0] = row[0] * scale
            wp[j, 1] = row[1] * scale
            wp[j, 2] = row[2] * scale
            continue
        px, py, pz, pw = wq[p, 0], wq[p, 1], wq[p, 2], wq[p, 3]
        if pos_col >= 0:
            ox, oy, oz = row[pos_col + 3 * j], row[pos_col + 3 * j + 1], row[pos_col + 3 * j + 2]
        else:
            ox, oy, oz = offsets[j, 0], offsets[j, 1], offsets[j, 2]
        rx, ry, rz = rotate(px, py, pz, pw, ox * scale, oy * scale, oz * scale)
        wp[j, 0] = wp[p, 0] + rx
        wp[j, 1] = wp[p, 1] + ry
        wp[j, 2] = wp[p, 2] + rz
        qx, qy, qz, qw = K.mul(px, py, pz, pw, lx, ly, lz, lw)
        wq[j, 0], wq[j, 1], wq[j, 2], wq[j, 3] = qx, qy, qz, qw


@kernel("void(float64[:, ::1], int64[::1], int64[::1], float64[:, ::1], int64, float64, float64[:, :, ::1],"
        " float64[:, :, ::1])")
def _fk_block(data: F64, joints: I64, parents: I64, offsets: F64, pos_col: int, scale: float, wq: F64,
              wp: F64) -> None:
    for i in range(data.shape[0]):
        fk_row(data[i], joints, parents, offsets, pos_col, scale, wq[i], wp[i])


def forward_kinematics(frames: FrameBlock, scale: float = 1.0) -> tuple[F64, F64]:
    """World positions ``(T, J, 3)`` (skeleton units times ``scale``) and world rotations ``(T, J, 4)`` of
    every joint."""
    lay = frames.layout
    sk = lay.skeleton
    n, j = len(frames), sk.n_joints
    wq = np.empty((n, j, 4))
    wp = np.empty((n, j, 3))
    _fk_block(np.ascontiguousarray(frames.data), np.arange(j, dtype=np.int64), np.asarray(sk.parents, dtype=np.int64),
              np.array(sk.offsets, dtype=np.float64), -1 if lay.pos is None else lay.pos.start, float(scale), wq, wp)
    return wp, wq


def rest_positions(sk: Skeleton) -> F64:
    """World positions ``(J, 3)`` of the rest pose (identity rotations, rest offsets, root at the origin):
    :attr:`Skeleton.rest_positions <stream_filter.pose.Skeleton.rest_positions>`, a copy."""
    return np.array(sk.rest_positions)
