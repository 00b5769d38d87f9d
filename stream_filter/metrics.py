"""Motion-quality measures (ALGORITHMS.md §7), used by the tests, the benchmark and ``apply --report``.

All take packed frames (:class:`~stream_filter.pose.FrameBlock`) or plain arrays and are vectorised over
frames; forward kinematics walks the hierarchy one *depth level* at a time, all joints of a level at
once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import quat as Q
from .pose import FrameBlock, Skeleton
from .weights import REGIONS

__all__ = [
    "forward_kinematics",
    "bone_length_error",
    "foot_joints",
    "foot_skate",
    "jitter",
    "peak_gain",
    "anticipation_overshoot",
    "extremum_shift",
    "identity_error",
    "source_offsets",
    "QualityReport",
    "quality_report",
]

F64 = NDArray[np.float64]


def forward_kinematics(frames: FrameBlock) -> tuple[F64, F64]:
    """World positions ``(T, J, 3)`` and world rotations ``(T, J, 4)`` of every joint.

    The root joint sits at the root translation; every other joint at its parent's position plus its local
    offset (the frame's local position where the skeleton carries positions, else the rest offset)
    rotated by the parent's world rotation.
    """
    sk = frames.layout.skeleton
    t = len(frames)
    rot = frames.rot
    local = frames.pos if frames.pos is not None else np.broadcast_to(sk.offsets, (t, sk.n_joints, 3))
    world_pos = np.zeros((t, sk.n_joints, 3))
    world_rot = np.zeros((t, sk.n_joints, 4))
    parents = sk.parent_array
    for level in sk.levels:
        roots = level[parents[level] < 0]
        if len(roots):
            world_pos[:, roots] = frames.root[:, None, :]
            world_rot[:, roots] = rot[:, roots]
        kids = level[parents[level] >= 0]
        if len(kids):
            par = parents[kids]
            world_rot[:, kids] = Q.mul(world_rot[:, par], rot[:, kids])
            world_pos[:, kids] = world_pos[:, par] + Q.rotate(world_rot[:, par], local[:, kids])
    return world_pos, world_rot


def bone_length_error(frames: FrameBlock, positions: F64 | None = None) -> float:
    """Largest relative bone-length error ``|‖p_child − p_parent‖ − ℓ| / ℓ`` over frames and bones,
    with ``ℓ`` the rest offset length (bones of zero length are skipped)."""
    sk = frames.layout.skeleton
    pos = forward_kinematics(frames)[0] if positions is None else positions
    parents = sk.parent_array
    lengths = np.linalg.norm(sk.offsets, axis=1)
    bones = np.flatnonzero((parents >= 0) & (lengths > 1e-9))
    if not len(bones):
        return 0.0
    seg = np.linalg.norm(pos[:, bones] - pos[:, parents[bones]], axis=-1)
    return float(np.max(np.abs(seg - lengths[bones]) / lengths[bones]))


def foot_joints(sk: Skeleton) -> list[int]:
    """Indices of the joints that touch the ground: toes (or feet where there are no toes)."""
    toes = [i for i, n in enumerate(sk.names) if "toe" in n.lower() and not REGIONS["fingers"](n)]
    if toes:
        return toes
    return [i for i, n in enumerate(sk.names) if "foot" in n.lower()]


def foot_skate(
    positions: F64,
    sk: Skeleton,
    fps: float,
    height_m: float = 0.05,
    slide_m: float = 0.025,
    interval_s: float = 1.0 / 30.0,
    feet: Sequence[int] | None = None,
) -> float:
    """Fraction of foot-contact frames in which the foot slides.

    A foot is in contact when it is less than ``height_m`` above the clip's ground (the lowest foot
    height in the clip); it slides when it moves more than ``slide_m`` horizontally over ``interval_s``
    (1/30 s: the 2.5 cm per frame of the usual definition, stated at 30 fps, so the measure does not
    depend on the capture rate).
    """
    feet = list(foot_joints(sk) if feet is None else feet)
    if not feet:
        return 0.0
    p = positions[:, feet] * sk.unit_m
    up = sk.up_axis
    horiz = [a for a in range(3) if a != up]
    h = p[..., up]
    ground = h.min()
    k = max(round(interval_s * fps), 1)
    if len(p) <= k:
        return 0.0
    contact = (h[:-k] - ground < height_m) & (h[k:] - ground < height_m)
    moved = np.linalg.norm(p[k:][..., horiz] - p[:-k][..., horiz], axis=-1) > slide_m
    n_contact = int(contact.sum())
    return float((contact & moved).sum() / n_contact) if n_contact else 0.0


def jitter(positions: F64, fps: float, unit_m: float = 1.0) -> float:
    """Mean norm of the third derivative of joint positions (m/s³)."""
    if len(positions) < 4:
        return 0.0
    d3 = np.diff(positions * unit_m, n=3, axis=0) * fps**3
    return float(np.mean(np.linalg.norm(d3, axis=-1)))


def peak_gain(x_in: F64, x_out: F64, skip: int = 0) -> float:
    """Out/in peak-to-peak ratio (after ``skip`` warm-up samples at each end)."""
    a = x_in[skip : len(x_in) - skip] if skip else x_in
    b = x_out[skip : len(x_out) - skip] if skip else x_out
    return float(np.ptp(b) / np.ptp(a))


def anticipation_overshoot(x_in: F64, x_out: F64) -> tuple[float, float]:
    """For one movement from ``x_in[0]`` to ``x_in[-1]``: how far the output goes against the movement
    around its start, and past its end around its stop, each divided by the amplitude.

    "Around" means on either side of the moment the input is halfway: the dip of an anticipating filter
    straddles the onset, so only looking before the first moving sample would miss part of it."""
    start, end = float(x_in[0]), float(x_in[-1])
    amp = end - start
    if amp == 0:
        return 0.0, 0.0
    sign = math.copysign(1.0, amp)
    progress = (x_in - start) * sign / abs(amp)
    mid = int(np.argmax(progress >= 0.5))
    before = (x_out[:mid] - start) * sign
    after = (x_out[mid:] - end) * sign
    anticipation = max(0.0, -float(before.min())) / abs(amp) if len(before) else 0.0
    overshoot = max(0.0, float(after.max())) / abs(amp) if len(after) else 0.0
    return anticipation, overshoot


def _zero_crossings(v: F64) -> F64:
    """Sub-sample positions where ``v`` changes sign."""
    s = np.signbit(v)
    idx = np.flatnonzero(s[1:] != s[:-1])
    a, b = v[idx], v[idx + 1]
    return idx + a / (a - b)


def extremum_shift(x_in: F64, x_out: F64) -> float:
    """Mean shift, in frames, of velocity zero-crossings (extrema) from input to output, matching each
    input extremum to the nearest output one."""
    zi = _zero_crossings(np.diff(x_in))
    zo = _zero_crossings(np.diff(x_out))
    if not len(zi) or not len(zo):
        return 0.0
    j = np.clip(np.searchsorted(zo, zi), 1, len(zo) - 1) if len(zo) > 1 else np.zeros(len(zi), dtype=int)
    if len(zo) > 1:
        near = np.where(np.abs(zo[j - 1] - zi) < np.abs(zo[j] - zi), zo[j - 1], zo[j])
    else:
        near = np.full(len(zi), zo[0])
    return float(np.mean(np.abs(near - zi)))


def identity_error(a: FrameBlock, b: FrameBlock) -> float:
    """Largest absolute difference of two frame blocks (rotations compared up to sign)."""
    if len(a) != len(b):
        return math.inf
    lay = a.layout
    ra, rb = a.rot, b.rot
    rot_err = np.minimum(np.abs(ra - rb).max(axis=-1), np.abs(ra + rb).max(axis=-1)).max(initial=0.0)
    lin = lay.linear
    lin_err = np.abs(a.data[:, lin] - b.data[:, lin]).max(initial=0.0)
    return float(max(rot_err, lin_err))


def source_offsets(x_in: FrameBlock, x_out: FrameBlock, search: int) -> F64:
    """For a time-warped output, the (fractional) offset ``s − t`` of the source time each output frame
    shows, found by matching its pose against the input within ``±search`` frames."""
    rin, rout = x_in.rot, x_out.rot
    t = len(rout)
    best = np.zeros(t)
    for i in range(t):
        lo, hi = max(0, i - search), min(len(rin), i + search + 1)
        ang = Q.angle_between(rin[lo:hi], rout[i][None]).sum(axis=1)
        k = int(np.argmin(ang))
        best[i] = lo + k - i
        if 0 < k < hi - lo - 1:
            # refine between neighbours with a parabola through the three errors
            y0, y1, y2 = ang[k - 1], ang[k], ang[k + 1]
            den = y0 - 2 * y1 + y2
            if den > 0:
                best[i] += 0.5 * (y0 - y2) / den
    return best


@dataclass(frozen=True)
class QualityReport:
    """The numbers ``apply --report`` prints."""

    frames: int
    fps: float
    lookahead_ms: float
    bone_error_in: float
    bone_error_out: float
    skate_in: float
    skate_out: float
    jitter_in: float
    jitter_out: float
    mean_change_deg: float
    max_change_deg: float

    def rows(self) -> list[tuple[str, str, str]]:
        return [
            ("bone-length error (max, relative)", f"{self.bone_error_in:.2e}", f"{self.bone_error_out:.2e}"),
            ("foot skate (fraction of contact frames)", f"{self.skate_in:.3f}", f"{self.skate_out:.3f}"),
            ("jitter (mean |d3p/dt3|, m/s^3)", f"{self.jitter_in:.1f}", f"{self.jitter_out:.1f}"),
        ]

    def format(self) -> str:
        lines = [
            f"frames {self.frames} at {self.fps:.2f} fps, look-ahead {self.lookahead_ms:.1f} ms",
            f"rotation change per joint: mean {self.mean_change_deg:.2f} deg, max {self.max_change_deg:.1f} deg",
            f"{'measure':<42} {'input':>10} {'output':>10}",
        ]
        lines += [f"{name:<42} {a:>10} {b:>10}" for name, a, b in self.rows()]
        return "\n".join(lines)


def quality_report(x_in: FrameBlock, x_out: FrameBlock, fps: float, lookahead_ms: float) -> QualityReport:
    """Compare input and output of a clip (same length, or the common prefix when timing changed it)."""
    sk = x_in.layout.skeleton
    n = min(len(x_in), len(x_out))
    a, b = x_in[:n], x_out[:n]
    pa, pb = forward_kinematics(a)[0], forward_kinematics(b)[0]
    change = np.degrees(Q.angle_between(a.rot, b.rot))
    return QualityReport(
        frames=len(x_out),
        fps=fps,
        lookahead_ms=lookahead_ms,
        bone_error_in=bone_length_error(a, pa),
        bone_error_out=bone_length_error(b, pb),
        skate_in=foot_skate(pa, sk, fps),
        skate_out=foot_skate(pb, sk, fps),
        jitter_in=jitter(pa, fps, sk.unit_m),
        jitter_out=jitter(pb, fps, sk.unit_m),
        mean_change_deg=float(change.mean()) if change.size else 0.0,
        max_change_deg=float(change.max()) if change.size else 0.0,
    )
