"""Feet: pinned where the input plants them, by analytic two-bone IK of each leg; ankles uncrossed.

A foot point of the input within ``contact_m`` of the input's floor (the running minimum of that point's
height) is in contact; the pin weight fades to 0 at ``release_m`` (a smoothstep) and spreads, tapered, over
the frames around a contact that the history and the look-ahead show (it rises before touch-down, not at
it). Each output frame judges heights against the floor as known when it is output (the input ``ahead``
frames later), so any chunking gives the same weights.

Before pinning, ankles that would cross (left right of right in the heading frame) where the input's do
not are uncrossed by slerping both legs towards the input's: by the estimated share, then wholly where
that fell short.

Pinned, the ankle is where the input put it: the knee turns about its hinge axis (the input's, in the
thigh frame) to the angle that puts the ankle at the target's distance from the hip — the law of cosines
``|u + R_k(φ) l|² = d²``, i.e. ``P cos φ + Q sin φ = (d² − a² − b²)/2 − (k·l)(k·u)``, solved in closed form
for a shin not quite normal to the axis, taking the solution that bends the knee forward — then the thigh
swings the ankle onto the target by the shortest turn. The foot's world rotation and the toe's local
rotation are the input's; partly pinned, target and rotations blend. A hip out of reach moves the root by
the pinned shortfall, so a pinned foot is reached, not left floating.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import NDArray

from stream_filter import kquat as K
from stream_filter.jit import inline
from stream_filter.kinematics import rotate

from .plan import C_AIN, C_AXIS, C_GOAL, C_H, C_LEFT, C_WQ, S_FLOOR

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

UNCROSS_M: Final = 0.04  # ankles kept this far apart (scaled) where the input's are not crossed
SPREAD_MS: Final = 80.0  # a contact's pin weight reaches this far into the past and the look-ahead


@inline
def input_feet(cache: F64, st: F64, wq: F64, wp: F64, legs: I64, footj: I64, footoff: F64, up: int,
               goal_cap: float) -> None:
    """Cache the input's ankles and feet (positions, world rotations with w ≥ 0), the foot points' heights
    with their running floor, and the uncrossing goal."""
    for leg in range(2):
        f = legs[leg, 2]
        for a in range(3):
            cache[C_AIN + 3 * leg + a] = wp[f, a]
        sg = -1.0 if wq[f, 3] < 0.0 else 1.0
        for a in range(4):
            cache[C_WQ + 4 * leg + a] = sg * wq[f, a]
        for p in range(3):
            j = footj[leg, p]
            vx, vy, vz = rotate(wq[j, 0], wq[j, 1], wq[j, 2], wq[j, 3], footoff[leg, p, 0], footoff[leg, p, 1],
                                footoff[leg, p, 2])
            v = vx if up == 0 else (vy if up == 1 else vz)
            h = wp[j, up] + v
            k = 3 * leg + p
            cache[C_H + k] = h
            fl = min(h, st[S_FLOOR + k])
            st[S_FLOOR + k] = fl
            cache[C_H + 6 + k] = fl  # C_FLOOR
    sep = 0.0
    for a in range(3):
        sep += (cache[C_AIN + a] - cache[C_AIN + 3 + a]) * cache[C_LEFT + a]
    cache[C_GOAL] = min(goal_cap, sep) if sep >= 0.0 else -np.inf


@inline
def pin_weight(win: F64, i: int, frow: int, taper: F64, leg: int, c0: float, inv: float) -> float:
    """Pin weight of foot ``leg`` for the output frame at window row ``i + spread``: 1 in contact, fading to
    0 at the release height, spread with the taper over the window rows ``i ...``; ``frow`` is the row of
    the floor as known when the frame is output."""
    best = 0.0
    for k in range(taper.shape[0]):
        u = np.inf
        for p in range(3):
            c = 3 * leg + p
            u = min(u, win[i + k, C_H + c] - win[frow, C_H + 6 + c])
        u = (u - c0) * inv
        u = min(max(u, 0.0), 1.0)
        w = (1.0 - u * u * (3.0 - 2.0 * u)) * taper[k]
        best = max(best, w) if k else w
    return best


@inline
def _slerp_into(row: F64, raw: F64, j: int, t: float) -> None:
    c = 3 + 4 * j
    x, y, z, w = K.slerp(row[c], row[c + 1], row[c + 2], row[c + 3], raw[c], raw[c + 1], raw[c + 2], raw[c + 3], t)
    row[c], row[c + 1], row[c + 2], row[c + 3] = x, y, z, w


@inline
def _sep(tgt: F64, cache: F64) -> float:
    s = 0.0
    for a in range(3):
        s += (tgt[a] - tgt[3 + a]) * cache[C_LEFT + a]
    return s


@inline
def targets(tgt: F64, cache: F64, wp: F64, legs: I64, pin0: float, pin1: float) -> None:
    """The ankle targets: the styled ankle moved towards the input's by the pin weight."""
    for leg in range(2):
        f = legs[leg, 2]
        p = pin0 if leg == 0 else pin1
        for a in range(3):
            ank = wp[f, a]
            tgt[3 * leg + a] = ank + p * (cache[C_AIN + 3 * leg + a] - ank)


@inline
def needs_uncross(tgt: F64, cache: F64) -> bool:
    return _sep(tgt, cache) < cache[C_GOAL]


@inline
def uncross(row: F64, raw: F64, cache: F64, tgt: F64, legs: I64, full: bool) -> None:
    """Slerp both legs towards the input's: by the share estimated to clear the goal, or wholly."""
    if full:
        share = 1.0
    else:
        sep = _sep(tgt, cache)
        sep_i = 0.0
        for a in range(3):
            sep_i += (cache[C_AIN + a] - cache[C_AIN + 3 + a]) * cache[C_LEFT + a]
        share = min(max(1.2 * (cache[C_GOAL] - sep) / max(sep_i - sep, 1e-9), 0.0), 1.0)
    for leg in range(2):
        for b in range(3):
            _slerp_into(row, raw, legs[leg, b], share)


@inline
def pin_feet(row: F64, raw: F64, cache: F64, wq: F64, wp: F64, tgt: F64, pin0: float, pin1: float, fkj: I64,
             legs: I64, legpar: I64, toes: I64, toe_of: I64, legf: F64, off_m: F64, same_chain: bool,
             scale: float, guard: bool) -> None:
    """Analytic IK of both legs towards the ankle targets (see the module docstring)."""
    # a hip out of reach moves the root (and every joint) by the pinned shortfall
    far = False
    for leg in range(2):
        t = legs[leg, 0]
        dx, dy, dz = tgt[3 * leg] - wp[t, 0], tgt[3 * leg + 1] - wp[t, 1], tgt[3 * leg + 2] - wp[t, 2]
        if math.sqrt(dx * dx + dy * dy + dz * dz) > legf[leg, 1]:
            far = True
    if far:
        sx, sy, sz = 0.0, 0.0, 0.0
        for leg in range(2):
            t = legs[leg, 0]
            p = pin0 if leg == 0 else pin1
            dx, dy, dz = tgt[3 * leg] - wp[t, 0], tgt[3 * leg + 1] - wp[t, 1], tgt[3 * leg + 2] - wp[t, 2]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            k = max(dist - legf[leg, 1], 0.0) * p / max(dist, 1e-12)
            sx += dx * k
            sy += dy * k
            sz += dz * k
        row[0] += sx / scale
        row[1] += sy / scale
        row[2] += sz / scale
        for q in range(fkj.shape[0]):
            j = fkj[q]
            wp[j, 0] += sx
            wp[j, 1] += sy
            wp[j, 2] += sz
    for leg in range(2):
        p = pin0 if leg == 0 else pin1
        if not p > 0.0:
            continue
        th, sh, ft = legs[leg, 0], legs[leg, 1], legs[leg, 2]
        par = legpar[leg]
        hx, hy, hz = wp[th, 0], wp[th, 1], wp[th, 2]
        tox, toy, toz = tgt[3 * leg] - hx, tgt[3 * leg + 1] - hy, tgt[3 * leg + 2] - hz
        dist = math.sqrt(tox * tox + toy * toy + toz * toz)
        d = min(max(dist, legf[leg, 2]), legf[leg, 3])
        px, py, pz, pw = wq[par, 0], wq[par, 1], wq[par, 2], wq[par, 3]
        if not same_chain and pw < 0.0:
            px, py, pz, pw = -px, -py, -pz, -pw
        tx, ty, tz = rotate(-px, -py, -pz, pw, tox, toy, toz)  # the target in the thigh's parent frame
        c = C_AXIS + 3 * leg
        kx, ky, kz = cache[c], cache[c + 1], cache[c + 2]
        ux, uy, uz = off_m[sh, 0], off_m[sh, 1], off_m[sh, 2]  # the thigh in its own frame
        a_sh, a_th, a_ft = 3 + 4 * sh, 3 + 4 * th, 3 + 4 * ft
        qsx, qsy, qsz, qsw = row[a_sh], row[a_sh + 1], row[a_sh + 2], row[a_sh + 3]
        qtx, qty, qtz, qtw = row[a_th], row[a_th + 1], row[a_th + 2], row[a_th + 3]
        qfx, qfy, qfz, qfw = row[a_ft], row[a_ft + 1], row[a_ft + 2], row[a_ft + 3]
        lx, ly, lz = rotate(qsx, qsy, qsz, qsw, off_m[ft, 0], off_m[ft, 1], off_m[ft, 2])  # the shin, thigh frame
        ku = kx * ux + ky * uy + kz * uz
        kl = kx * lx + ky * ly + kz * lz
        pp = (ux - ku * kx) * lx + (uy - ku * ky) * ly + (uz - ku * kz) * lz
        qq = (uy * kz - uz * ky) * lx + (uz * kx - ux * kz) * ly + (ux * ky - uy * kx) * lz
        cx, cy, cz = ky * lz - kz * ly, kz * lx - kx * lz, kx * ly - ky * lx  # k × l
        num = d * d - legf[leg, 0] - kl * (2.0 * ku)
        r = num / max(2.0 * math.hypot(pp, qq), 1e-12)
        r = min(max(r, -1.0), 1.0)
        # φ = ψ is the straightest leg: of ψ ± acos(r), the one that bends the knee forward
        phi = math.atan2(qq, pp) + math.acos(r)
        sp, cp = math.sin(phi), 1.0 - math.cos(phi)
        ex = lx + ux + (sp * cx + cp * (kx * kl - lx))
        ey = ly + uy + (sp * cy + cp * (ky * kl - ly))
        ez = lz + uz + (sp * cz + cp * (kz * kl - lz))
        ex, ey, ez = rotate(qtx, qty, qtz, qtw, ex, ey, ez)  # hip → ankle after the knee turn, parent frame
        wx, wy, wz = ey * tz - ez * ty, ez * tx - ex * tz, ex * ty - ey * tx
        ww = math.sqrt(ex * ex + ey * ey + ez * ez) * dist + (ex * tx + ey * ty + ez * tz)
        nw = math.sqrt(wx * wx + wy * wy + wz * wz + ww * ww)
        wx, wy, wz, ww = wx / nw, wy / nw, wz / nw, ww / nw  # the thigh's swing
        sh2 = math.sin(0.5 * phi)
        ntx, nty, ntz, ntw = K.mul(wx, wy, wz, ww, qtx, qty, qtz, qtw)
        nsx, nsy, nsz, nsw = K.mul(kx * sh2, ky * sh2, kz * sh2, math.cos(0.5 * phi), qsx, qsy, qsz, qsw)
        # the foot's world rotation: the input's (blended by a partial pin), W_shin'⁻¹ W_target as its local
        c = C_WQ + 4 * leg
        gx, gy, gz, gw = cache[c], cache[c + 1], cache[c + 2], cache[c + 3]
        ax, ay, az, aw = K.mul(px, py, pz, pw, ntx, nty, ntz, ntw)
        ax, ay, az, aw = K.mul(ax, ay, az, aw, nsx, nsy, nsz, nsw)
        if p < 1.0:
            bx, by, bz, bw = K.mul(px, py, pz, pw, qtx, qty, qtz, qtw)
            bx, by, bz, bw = K.mul(bx, by, bz, bw, qsx, qsy, qsz, qsw)
            bx, by, bz, bw = K.mul(bx, by, bz, bw, qfx, qfy, qfz, qfw)
            gx, gy, gz, gw = K.slerp(bx, by, bz, bw, gx, gy, gz, gw, p)
        fx, fy, fz, fw = K.mul_conj(ax, ay, az, aw, gx, gy, gz, gw)
        row[a_th], row[a_th + 1], row[a_th + 2], row[a_th + 3] = ntx, nty, ntz, ntw
        row[a_sh], row[a_sh + 1], row[a_sh + 2], row[a_sh + 3] = nsx, nsy, nsz, nsw
        row[a_ft], row[a_ft + 1], row[a_ft + 2], row[a_ft + 3] = fx, fy, fz, fw
        if guard:  # the knee where the IK put it (the self-contact guard reads the thighs)
            vx, vy, vz = rotate(qtx, qty, qtz, qtw, ux, uy, uz)
            vx, vy, vz = rotate(wx, wy, wz, ww, vx, vy, vz)
            vx, vy, vz = rotate(px, py, pz, pw, vx, vy, vz)
            wp[sh, 0], wp[sh, 1], wp[sh, 2] = hx + vx, hy + vy, hz + vz
    for i in range(toes.shape[0]):
        ct = pin0 if toe_of[i] == 0 else pin1
        c = 3 + 4 * toes[i]
        if ct >= 1.0:
            for a in range(4):
                row[c + a] = raw[c + a]
        elif ct > 0.0:
            _slerp_into(row, raw, toes[i], ct)
