"""The baseline the chain benchmark is measured against: the same filters written the straightforward
way, one joint at a time in plain Python (``math`` on floats), as a first implementation would be.

Each class subclasses the real filter and replaces only :meth:`process`, so buffering, key-pose
detection, ramps and parameters are shared and the benchmark isolates the per-joint inner loop. The
benchmark checks that these produce the same frames as the vectorised filters before timing them.
Only what the ``cartoony`` preset uses is covered (base ``rest``, no curves).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stream_filter.easing import easing_scalar
from stream_filter.filters import FILTERS
from stream_filter.filters.base import Filter, FilterContext
from stream_filter.filters.cartoon import Cartoon
from stream_filter.filters.exaggerate import Exaggerate
from stream_filter.filters.overlap import Overlap
from stream_filter.filters.slow_in_out import SlowInOut
from stream_filter.filters.segments import pose_speed

__all__ = ["LOOP_FILTERS"]

F64 = NDArray[np.float64]
Quat = tuple[float, float, float, float]


def _weights(f: Filter) -> list[float]:
    w = f.weights.value
    return [float(x) for x in w[: f.ctx.skeleton.n_joints]]


def _qmul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by + ay * bw + az * bx - ax * bz,
        aw * bz + az * bw + ax * by - ay * bx,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _qexp(vx: float, vy: float, vz: float) -> Quat:
    h = math.sqrt(vx * vx + vy * vy + vz * vz)
    s = math.sin(h) / h if h > 0 else 1.0
    return (vx * s, vy * s, vz * s, math.cos(h))


def _qlog_canonical(q: Quat) -> tuple[float, float, float]:
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z)
    if n == 0:
        return (0.0, 0.0, 0.0)
    s = math.atan2(n, abs(w)) / n
    if w < 0:
        s = -s
    return (x * s, y * s, z * s)


def _slerp(a: Quat, b: Quat, t: float) -> Quat:
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if d < 0:
        b = (-b[0], -b[1], -b[2], -b[3])
        d = -d
    theta = math.acos(min(d, 1.0)) + 1e-300
    s = math.sin(theta)
    k0 = math.sin((1.0 - t) * theta) / s
    k1 = math.sin(t * theta) / s
    return (a[0] * k0 + b[0] * k1, a[1] * k0 + b[1] * k1, a[2] * k0 + b[2] * k1, a[3] * k0 + b[3] * k1)


class LoopExaggerate(Exaggerate):
    def process(self, data: F64, start: int, n: int) -> F64:
        if self.base != "rest" or self.rest_rot is not None:
            raise NotImplementedError("the loop baseline covers base = rest only")
        lay = self.ctx.layout
        x = self.center(data, n)
        out = x.copy()
        amount = float(self.ramps["amount"].current)
        max_half = math.radians(float(self.ramps["max_angle_deg"].current)) / 2.0
        weights = _weights(self)
        rot = lay.rot_view(out)
        for i in range(n):
            for j, wj in enumerate(weights):
                qx, qy, qz, qw = (float(v) for v in rot[i, j])
                a = 1.0 + wj * (amount - 1.0)
                nv = math.sqrt(qx * qx + qy * qy + qz * qz)
                half = min(math.atan2(nv, abs(qw)) * a, max_half)
                s = math.sin(half) / max(nv, 1e-300)
                if qw < 0:
                    s = -s
                rot[i, j] = (qx * s, qy * s, qz * s, math.cos(half))
        if float(self.ramps["root"].current) != 1.0:
            raise NotImplementedError("the loop baseline covers root gain 1")
        return out


class LoopSlowInOut(SlowInOut):
    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        j_count = lay.n_joints
        # pose speed one joint at a time, then the same detector
        tr = self.tracker
        a = start - self.history
        b = tr.baseline
        end = a + len(data)
        lo = max(tr._fed, a + b)
        if end > lo:
            rot = lay.rot_view(data)
            speeds = []
            for i in range(lo, end):
                total = 0.0
                for j in range(j_count):
                    p = rot[i - b - a, j]
                    q = rot[i - a, j]
                    d = abs(float(p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3]))
                    total += math.acos(min(d, 1.0))
                r0 = data[i - b - a, 0:3]
                r1 = data[i - a, 0:3]
                root = math.sqrt(sum((float(r1[k]) - float(r0[k])) ** 2 for k in range(3)))
                speeds.append((2.0 * self.ctx.fps / b) * total + root * (self.ctx.fps / (b * self.ctx.skeleton.height)))
            tr.detector.feed(lo, np.array(speeds))
            tr._fed = end
        amount = float(self.ramps["amount"].current)
        x = self.center(data, n)
        out = x.copy()
        for i in range(n):
            t = start + i
            seg = tr.segment_at(t, easing_scalar(self.params["type"], self.params["function"]))
            if seg is None or amount == 0.0:
                continue
            span = seg.t1 - seg.t0
            u = (t - seg.t0) / span
            off = span * amount * (seg.latched(u) - u)
            step = math.floor(off)
            f = off - step
            row = self.history + i + step
            if f == 0.0:
                out[i] = data[row]
                continue
            out[i] = data[row] + f * (data[row + 1] - data[row])
            ra = lay.rot_view(data[row : row + 1])[0]
            rb = lay.rot_view(data[row + 1 : row + 2])[0]
            ro = lay.rot_view(out[i : i + 1])[0]
            for j in range(j_count):
                ro[j] = _slerp(tuple(float(v) for v in ra[j]), tuple(float(v) for v in rb[j]), f)  # type: ignore[arg-type]
        return out


class LoopCartoon(Cartoon):
    def __init__(self, ctx: FilterContext, params: Any) -> None:
        super().__init__(ctx, params)
        self._incs: deque[list[tuple[float, float, float]]] = deque()
        self._roots: deque[tuple[float, float, float]] = deque()
        self._inc_end: int | None = None

    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        j_count = lay.n_joints
        a = start - self.history
        rot = lay.rot_view(data)
        if self._inc_end is None:
            self._inc_end = a
        # increments for every new pair of rows, joint by joint
        for i in range(self._inc_end, a + len(data) - 1):
            row = []
            for j in range(j_count):
                p = tuple(float(v) for v in rot[i - a, j])
                q = tuple(float(v) for v in rot[i + 1 - a, j])
                rel = _qmul((-p[0], -p[1], -p[2], p[3]), q)  # type: ignore[arg-type]
                row.append(_qlog_canonical(rel))
            self._incs.append(row)
            self._roots.append(tuple(float(data[i + 1 - a, k] - data[i - a, k]) for k in range(3)))  # type: ignore[arg-type]
            self._inc_end = i + 1
        first_inc = self._inc_end - len(self._incs)
        taps = [float(t) for t in self.inc_taps]
        big_a = float(self.ramps["strength"].current) * self.sigma**2
        root_w = float(self.ramps["root"].current)
        weights = _weights(self)
        x = self.center(data, n)
        out = x.copy()
        ro = lay.rot_view(out)
        for i in range(n):
            t = start + i
            k0 = t - self.history - first_inc
            for j in range(j_count):
                vx = vy = vz = 0.0
                for k, tap in enumerate(taps):
                    w = self._incs[k0 + k][j]
                    vx += tap * w[0]
                    vy += tap * w[1]
                    vz += tap * w[2]
                g = -big_a * weights[j]
                q = tuple(float(v) for v in ro[i, j])
                ro[i, j] = _qmul(q, _qexp(g * vx, g * vy, g * vz))  # type: ignore[arg-type]
            for c in range(3):
                acc = 0.0
                for k, tap in enumerate(taps):
                    acc += tap * self._roots[k0 + k][c]
                out[i, c] = x[i, c] - big_a * root_w * acc
        keep_from = start + n - self.history
        while self._inc_end - len(self._incs) < keep_from:
            self._incs.popleft()
            self._roots.popleft()
        return out


class LoopOverlap(Overlap):
    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        x = self.center(data, n)
        delay = float(self.ramps["delay_ms"].current) * self.ctx.fps / 1000.0
        if delay == 0.0:
            return x
        falloff = float(self.ramps["falloff"].current)
        weights = _weights(self)
        out = x.copy()
        rot = lay.rot_view(data)
        ro = lay.rot_view(out)
        for i in range(n):
            here = self.history + i
            for j, wj in enumerate(weights):
                d = int(self.depth[j])
                factor = float(d) if abs(falloff - 1.0) < 1e-9 else (1.0 - falloff**d) / (1.0 - falloff)
                lag = min(delay * factor * wj, self.max_delay)
                whole = math.ceil(lag)
                f = whole - lag
                lo = here - whole
                qa = tuple(float(v) for v in rot[lo, j])
                if f == 0.0:
                    ro[i, j] = qa
                else:
                    qb = tuple(float(v) for v in rot[min(lo + 1, here), j])
                    ro[i, j] = _slerp(qa, qb, f)  # type: ignore[arg-type]
        return out


LOOP_FILTERS: dict[str, type[Filter]] = dict(FILTERS)
LOOP_FILTERS.update(exaggerate=LoopExaggerate, slow_in_out=LoopSlowInOut, cartoon=LoopCartoon, overlap=LoopOverlap)
_ = pose_speed  # the vectorised speed the loop version mirrors
