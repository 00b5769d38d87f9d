"""The per-performer pipeline: ingest, a chain of look-ahead stages, output. Sans-I/O.

Theory of operation
-------------------
``push(frame)`` takes one pose and returns the poses that became ready; ``push_block`` does the same for
many at once (offline processing is one block); ``flush()`` ends the stream. Time is data: each frame
carries its capture time, and nothing in here reads a clock.

Each filter runs inside a :class:`StageRunner` that owns a look-ahead buffer. A filter with look-ahead
``L_f`` and history ``H_f`` emits output ``i`` once input ``i + L_f`` has arrived, reading inputs
``[i − H_f, i + L_f]``; before the first frame the buffer holds copies of it, so every filter sees a full
window from the start. Stages are chained, so output ``i`` of the pipeline appears when input
``i + L`` arrives, ``L = Σ L_f`` — exactly ``L`` frames behind, the budget shown to the operator. At the end
of a stream ``flush`` pushes ``L`` copies of the last frame to drain the stages; only real frames come out.

On ingest, quaternions are made hemisphere-continuous (filters assume neighbouring frames are close); on
output each rotation is put back in the sender's own hemisphere, so a chain of neutral filters returns
the input bit for bit. ``bypass`` swaps the filtered output for the raw input of the same frame (the
stages keep running, so switching back is seamless).

**What leaves is a pose.** Ingest admits only poses (:func:`check_block`: finite values, unit
quaternions); the last step of a push holds the output to the same contract (:func:`is_pose`: the same
two reductions over the rows that leave, whatever the batch). Where a stage gave something else — a NaN
from arithmetic on a body it could not measure, a quaternion grown off unit length — each joint that is
not a pose (its rotation, its position, and for joint 0 the root translation; each blend-shape value) is
replaced by the input's value of that frame, counted (:attr:`Pipeline.nonfinite`, the performer's
``nonfinite`` counter) and said once. Only that rare path looks at joints one by one.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from stream_filter.filters.base import frames_for_ms

from . import quat as Q
from .config import ChainConfig
from .errors import FrameError
from .filters import FILTERS, Filter, FilterContext
from .live import validate_changes
from .logs import get_logger
from .pose import Frame, FrameBlock, Layout, Skeleton
from .ring import RollingArray

__all__ = ["Pipeline", "StageRunner", "batch_key", "check_block", "is_pose", "UNIT_NORM2"]

F64 = NDArray[np.float64]
log = get_logger("pipeline")
#: the squared norms a quaternion may have to count as a rotation, in and out: |q| in [0.95, 1.05]
UNIT_NORM2: Final = (0.9025, 1.1025)


class StageRunner:
    """Buffers one filter's input rows and calls it on every window that has become complete.

    A filter with neither look-ahead nor history needs no buffer: it is called on the incoming rows
    directly."""

    __slots__ = ("_ahead", "_direct", "_hist", "buf", "filter", "next_out", "started")

    def __init__(self, flt: Filter, width: int) -> None:
        self.filter = flt
        self._hist = flt.history
        self._ahead = flt.lookahead
        self._direct = flt.history == 0 and flt.lookahead == 0
        self.buf = RollingArray((width,), keep=flt.history + flt.lookahead + 1, origin=-flt.history)
        self.next_out = 0
        self.started = False

    def push(self, data: F64) -> F64 | None:
        """Take input rows; return the output rows that became ready (or ``None``)."""
        got = self.take(data)
        if got is None:
            return None
        return self.filter.process(*got)

    def take(self, data: F64) -> tuple[F64, int, int] | None:
        """The buffering half of :meth:`push`: take input rows and return the filter's arguments
        ``(window, start, n)`` for the outputs that became ready, or ``None``. The batch runner
        (:mod:`stream_filter.batch`) calls this per row and then the filter once for many rows."""
        start = self.next_out
        if self._direct:
            self.next_out = start + len(data)
            return data, start, len(data)
        if not self.started:
            if self._hist:
                self.buf.append(np.repeat(data[:1], self._hist, axis=0))
            self.started = True
        buf = self.buf
        buf.append(data)
        end = buf.end - self._ahead  # outputs [start, end) are ready
        if end <= start:
            return None
        self.next_out = end
        hist = self._hist
        # the rows before end - hist are not needed again once this window is taken
        return buf.window_then_trim(start - hist, buf.end, end - hist), start, end - start


def check_block(block: FrameBlock, layout: Layout) -> None:
    """Raise :class:`FrameError` unless ``block`` fits ``layout`` and holds only finite values and unit
    quaternions. One reduction each answers "any NaN or infinity?" (a sum is finite only if every term is,
    barring an overflow that only absurd values reach) and "any non-unit quaternion?"."""
    lay = block.layout
    if lay.width != layout.width or lay.meta_width != layout.meta_width:
        raise FrameError("frame layout does not match this performer's skeleton")
    meta = block.meta
    finite_meta = math.isfinite(float(meta[0, 0])) if meta.size == 1 else math.isfinite(float(meta.sum()))
    if not (finite_meta and math.isfinite(float(block.data.sum()))):
        raise FrameError("frame holds NaN or infinite values")
    rot = lay.rot_view(block.data)
    norms = np.vecdot(rot, rot)
    if norms.min() < UNIT_NORM2[0] or norms.max() > UNIT_NORM2[1]:  # |q| outside [0.95, 1.05]
        raise FrameError("rotation is not a unit quaternion")


def is_pose(data: F64, layout: Layout) -> bool:
    """Are the rows ``data`` ``(n, D)`` poses — every value finite, every quaternion of unit length (as
    :func:`check_block` admits them)? Two reductions whatever ``n``: a sum (finite only if every term is),
    and the range of the quaternions' squared norms (a NaN among them fails both comparisons)."""
    if not math.isfinite(float(data.sum())):
        return False
    rot = layout.rot_view(data)
    norms = np.vecdot(rot, rot)
    return bool(norms.min() >= UNIT_NORM2[0] and norms.max() <= UNIT_NORM2[1])


def _live_names(cls: type[Filter]) -> frozenset[str]:
    return frozenset(p.name for p in cls.PARAMS if p.live)


class BatchKey:
    """A :func:`batch_key` tuple with its hash computed once, interned: pipelines of equal keys share one
    object, so grouping rows by key costs a pointer comparison per row, not a hash of the whole skeleton."""

    __slots__ = ("__weakref__", "_hash", "key")

    def __init__(self, key: tuple[Any, ...]) -> None:
        self.key = key
        self._hash = hash(key)

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other: object) -> bool:
        return self is other or (isinstance(other, BatchKey) and self._hash == other._hash and self.key == other.key)


_KEYS: weakref.WeakValueDictionary[tuple[Any, ...], BatchKey] = weakref.WeakValueDictionary()


def _interned(key: tuple[Any, ...]) -> BatchKey:
    got = _KEYS.get(key)
    if got is None:
        got = _KEYS[key] = BatchKey(key)
    return got


def batch_key(pipe: Pipeline) -> tuple[Any, ...]:
    """What must be equal for two pipelines to share a batch: the skeleton and layout (joint names,
    parents, offsets, curves, aux columns), the rate and ramp length, and each stage's filter, look-ahead,
    history, use of the source and structural parameters. Live parameters may differ: they are per row."""
    sk = pipe.layout.skeleton
    stages = tuple(
        (f.name, type(f), f.history, f.lookahead, f.wants_source,
         tuple(sorted((k, repr(v)) for k, v in f.params.items() if k not in _live_names(type(f)))))
        for f in pipe.filters
    )
    return (sk.names, sk.parents, sk.offsets.tobytes(), sk.curve_names, sk.has_positions, sk.unit_m, sk.up_axis,
            sk.convention, pipe.layout.aux_size, pipe.fps, pipe.ctx.ramp_frames, stages)


class Pipeline:
    """Look-ahead ring buffers and the filter chain of one performer."""

    def __init__(
        self,
        skeleton: Skeleton,
        chain: ChainConfig,
        fps: float | None = None,
        aux_size: int = 0,
        performer: str = "",
        registry: Mapping[str, type[Filter]] | None = None,
    ) -> None:
        self.performer = performer
        self.chain = chain
        self.fps = float(fps or chain.fps)
        self.layout = Layout(skeleton, aux_size)
        self.ctx = FilterContext(skeleton, self.layout, self.fps, frames_for_ms(chain.ramp_ms, self.fps))
        registry = FILTERS if registry is None else registry
        self.filters: list[Filter] = [registry[name](self.ctx, chain.filters[name]) for name in chain.order]
        self.runners = [StageRunner(f, self.layout.width) for f in self.filters]
        self.lookahead = sum(f.lookahead for f in self.filters)
        self._held = RollingArray((self.layout.meta_width + self.layout.width,), self.lookahead + 1)
        # the ingested input, for stages that compare their input with the pipeline's (the safety pass):
        # rows [i − history, i + look-ahead so far] of every frame i such a stage outputs
        ahead = 0
        src_keep = 0
        for f in self.filters:
            f.times = self._times
            ahead += f.lookahead
            if f.wants_source:
                f.source = self._source
                f.source_ahead = ahead
                src_keep = max(src_keep, f.history + ahead + 1)
        self._src = RollingArray((self.layout.width,), src_keep) if src_keep else None
        self._src_users = [(r, r.filter.history) for r in self.runners if r.filter.wants_source]
        #: pipelines with equal keys can run as rows of one batch (:mod:`stream_filter.batch`): same
        #: layout, rate and chain structure (every structural parameter, so every look-ahead and history)
        self.batch_key = _interned(batch_key(self))
        self.bypass = False
        self.n_in = 0
        self.n_out = 0
        self.closed = False
        self._prev_rot: F64 | None = None
        self._last: FrameBlock | None = None
        #: joint values that were not a pose and left as the input's (see the module docstring)
        self.nonfinite = 0
        #: told of each repair (how many, and which joints and curves); ``None``: this pipeline says it once
        self.on_repair: Callable[[Pipeline, int, list[str]], None] | None = None

    # -- introspection ---------------------------------------------------------------------------------------
    @property
    def lookahead_ms(self) -> float:
        return self.lookahead * 1000.0 / self.fps

    def lookahead_by_filter(self) -> dict[str, int]:
        return {f.name: f.lookahead for f in self.filters}

    def filter(self, name: str) -> Filter:
        for f in self.filters:
            if f.name == name:
                return f
        raise KeyError(name)

    # -- live control ----------------------------------------------------------------------------------------
    def update(self, changes: Mapping[str, Mapping[str, Any]]) -> None:
        """Validate the whole change set (:func:`stream_filter.live.validate_changes`, the one validator),
        then apply it: all or nothing. Numbers ramp over ``ramp_ms``."""
        self.apply(validate_changes(self.chain, changes))

    def apply(self, clean: Mapping[str, Mapping[str, Any]]) -> None:
        """Apply a change set already validated against this pipeline's chain (it cannot fail)."""
        for fname, params in clean.items():
            if params:
                self.filter(fname).update(params)

    # -- streaming -------------------------------------------------------------------------------------------
    def _times(self, a: int, b: int) -> F64:
        return self._held.window(a, b)[:, 0]

    def _source(self, a: int, b: int) -> F64:
        """Ingested input rows of frames ``[a, b)``; frames before the first are copies of it (as every
        stage sees its own input)."""
        assert self._src is not None
        if a >= 0:
            return self._src.window(a, b)
        return np.concatenate([np.repeat(self._src.window(0, 1), -a, axis=0), self._src.window(0, b)])

    def calibrate(self, row: F64) -> int:
        """Give every filter that latches a neutral pose (exaggerate's ``neutral`` base) this data row;
        returns how many took it."""
        done = 0
        for f in self.filters:
            cal = getattr(f, "calibrate", None)
            if cal is not None:
                cal(np.asarray(row, dtype=np.float64))
                done += 1
        return done

    def neutral_pose(self) -> F64 | None:
        """The neutral pose a filter has latched (exaggerate's ``neutral`` base: the first frame, or the
        last recalibration), ``None`` if none has: what a fresh pipeline must start calibrated to for the
        look to carry on unchanged."""
        for f in self.filters:
            pose = getattr(f, "neutral", None)
            if pose is not None:
                return np.array(pose, dtype=np.float64)
        return None

    def _ingest(self, block: FrameBlock, checked: bool = False) -> F64:
        """Validated (:func:`check_block`, unless the caller already did), hemisphere-continuous copy of the
        block's data rows."""
        if not checked:
            check_block(block, self.layout)
        lay = block.layout
        data = block.data.copy()
        rot = lay.rot_view(data)
        prev = self._prev_rot
        if len(data) == 1 and prev is not None:
            dots = np.vecdot(rot[0], prev)
            if dots.min() < 0.0:
                rot[0, dots < 0.0] *= -1.0
        else:
            rot[:], _ = Q.continuous(rot, prev)
        self._prev_rot = rot[-1].copy()
        return data

    def _run(self, block: FrameBlock, checked: bool = False) -> FrameBlock:
        data: F64 | None = self.begin(block, checked)
        for runner in self.runners:
            assert data is not None
            data = runner.push(data)
            if data is None:
                break
        return self.end(data)

    def begin(self, block: FrameBlock, checked: bool = False) -> F64:
        """First half of a push: validate and ingest ``block`` (the data rows the first stage takes are
        returned) and hold its meta and raw rows until they are output. The batch runner calls
        :meth:`begin`, then the stages, then :meth:`end`: exactly what :meth:`push_block` does alone."""
        data = self._ingest(block, checked)
        if self._src is not None:
            self._src.append(data)
        m = self.layout.meta_width
        held = self._held.extend(len(block))  # meta and raw data of each frame until it is output
        held[:, :m] = block.meta
        held[:, m:] = block.data
        return data

    @staticmethod
    def begin_rows(pipes: Sequence[Pipeline], blocks: Sequence[FrameBlock], checked: bool = False) -> F64:
        """:meth:`begin` of one frame for each of several pipelines of one layout: the rows ``(P, D)`` the
        first stage takes (row ``p`` is what ``pipes[p].begin(blocks[p])`` returns, bit for bit: the
        hemisphere flips are the same sign changes, found for every row in one call). Every block must
        have passed :func:`check_block` (``checked``) or is checked here first, raising for the first bad
        one before any pipeline changes."""
        lay = pipes[0].layout
        if not checked:
            for pipe, block in zip(pipes, blocks, strict=True):
                check_block(block, pipe.layout)
        b = len(pipes)
        data = np.concatenate([block.data for block in blocks])
        rot = lay.rot_view(data)
        prev = np.empty_like(rot)
        for r, pipe in enumerate(pipes):
            prev[r] = rot[r] if pipe._prev_rot is None else pipe._prev_rot
        flip = np.vecdot(rot, prev) < 0.0
        if flip.any():
            rot[flip] *= -1.0
        m = lay.meta_width
        for r, (pipe, block) in enumerate(zip(pipes, blocks, strict=True)):
            pipe._prev_rot = rot[r].copy()
            row = data[r : r + 1]
            if pipe._src is not None:
                pipe._src.append(row)
            held = pipe._held.extend(1)
            held[:, :m] = block.meta
            held[:, m:] = block.data
        assert data.shape[0] == b
        return data

    @staticmethod
    def end_rows(pipes: Sequence[Pipeline], datas: Sequence[F64]) -> list[FrameBlock]:
        """:meth:`end` of one output row for each of several pipelines of one layout (``datas[p]`` is
        ``(1, D)``): the hemisphere restored for every row in one call, bypass per row."""
        lay = pipes[0].layout
        m = lay.meta_width
        b = len(pipes)
        out = np.empty((b, lay.width))
        raw = np.empty((b, lay.width))
        metas = []
        for r, (pipe, data) in enumerate(zip(pipes, datas, strict=True)):
            if pipe._src is not None:
                pipe._src.trim(min(rr.next_out - h for rr, h in pipe._src_users))
            a = pipe.n_out
            row = pipe._held.window(a, a + 1)
            raw[r] = row[0, m:]
            out[r] = data[0]
            metas.append(row[:, :m].copy())
            pipe._held.trim(a + 1)
            pipe.n_out = a + 1
        if not is_pose(out, lay):  # (rare) the rows that are not, joint by joint
            for r, pipe in enumerate(pipes):
                if not pipe.bypass:
                    pipe._repair(out[r : r + 1], raw[r : r + 1])
        rot = lay.rot_view(out)
        rot *= np.copysign(1.0, np.vecdot(rot, lay.rot_view(raw)))[..., None]
        res = []
        for r, pipe in enumerate(pipes):
            res.append(FrameBlock(pipe.layout, metas[r], raw[r : r + 1] if pipe.bypass else out[r : r + 1]))
        return res

    def end(self, data: F64 | None) -> FrameBlock:
        """Last half of a push: the last stage's output rows (``None``: none yet) become frames."""
        if data is None:
            return FrameBlock.empty(self.layout, 0)
        m = self.layout.meta_width
        if self._src is not None:  # what the source users will not read again
            self._src.trim(min(r.next_out - h for r, h in self._src_users))
        k = len(data)
        a = self.n_out
        rows = self._held.window(a, a + k)
        raw = rows[:, m:]
        if self.bypass:
            out = raw.copy()
        else:
            out = data.copy()
            if not is_pose(out, self.layout):  # (rare) joint by joint, from the input of the same frames
                self._repair(out, raw)
            rot = self.layout.rot_view(out)
            # back into the sender's hemisphere: multiplying by ±1 is exact, and cheaper than finding the
            # flipped joints first (on most frames some are)
            rot *= np.copysign(1.0, np.vecdot(rot, self.layout.rot_view(raw)))[..., None]
        meta = rows[:, :m].copy()
        self._held.trim(a + k)
        self.n_out = a + k
        return FrameBlock(self.layout, meta, out)

    def _repair(self, out: F64, raw: F64) -> None:
        """Put the input's values (``raw``, the same frames) where the output rows ``out`` are not a pose:
        per joint its rotation and position together (joint 0 with the root translation), per curve its
        value. Counts them and says so (:attr:`on_repair`, else once for this pipeline)."""
        lay = self.layout
        rot, raw_rot = lay.rot_view(out), lay.rot_view(raw)
        norms = np.vecdot(rot, rot)
        joints = ~((norms >= UNIT_NORM2[0]) & (norms <= UNIT_NORM2[1]))  # (n, J); a NaN norm is outside too
        joints |= ~np.isfinite(rot).all(axis=-1)
        pos, raw_pos = lay.pos_view(out), lay.pos_view(raw)
        if pos is not None:
            joints |= ~np.isfinite(pos).all(axis=-1)
        joints[:, 0] |= ~np.isfinite(out[:, 0:3]).all(axis=-1)
        curves = ~np.isfinite(out[:, lay.curves])
        rot[joints] = raw_rot[joints]
        out[:, lay.rot] = rot.reshape(len(out), -1)  # (the views are views: this only makes sure of it)
        if pos is not None and raw_pos is not None and lay.pos is not None:
            pos[joints] = raw_pos[joints]
            out[:, lay.pos] = pos.reshape(len(out), -1)
        root = joints[:, 0]
        out[root, 0:3] = raw[root, 0:3]
        np.copyto(out[:, lay.curves], raw[:, lay.curves], where=curves)
        k = int(np.count_nonzero(joints)) + int(np.count_nonzero(curves))
        if not k:
            return
        self.nonfinite += k
        sk = lay.skeleton
        names = [sk.names[j] for j in np.flatnonzero(joints.any(axis=0))]
        names += [sk.curve_names[c] for c in np.flatnonzero(curves.any(axis=0))]
        if self.on_repair is not None:
            self.on_repair(self, k, names)
        elif self.nonfinite == k:  # the first: said once
            log.warning("performer %s: the chain gave what is not a pose (a value not finite, or a quaternion "
                        "not of unit length) for %s: the input's values went out instead (counted; said once)",
                        self.performer or "-", ", ".join(names))

    def pushed(self, block: FrameBlock) -> None:
        """Book a block whose push went through (:meth:`push_block`'s own bookkeeping)."""
        self.n_in += len(block)
        self._last = block

    def push_block(self, block: FrameBlock, checked: bool = False) -> FrameBlock:
        """Feed ``n`` frames; returns the frames that became ready (possibly none). ``checked``: the caller
        has validated the block against this pipeline's layout (:func:`check_block`) already."""
        if self.closed:
            raise FrameError("pipeline already flushed")
        if len(block) == 0:
            return FrameBlock.empty(self.layout, 0)
        out = self._run(block, checked)
        self.pushed(block)
        return out

    def push(self, frame: Frame) -> list[Frame]:
        """Feed one frame; returns the frames that became ready (0 while warming up, then 1)."""
        return self.push_block(frame.as_block()).frames()

    def flush(self) -> FrameBlock:
        """End of stream: drain the look-ahead and return the remaining frames."""
        if self.closed or self._last is None:
            self.closed = True
            return FrameBlock.empty(self.layout, 0)
        self.closed = True
        remaining = self.n_in - self.n_out
        if remaining <= 0:
            return FrameBlock.empty(self.layout, 0)
        last = self._last[len(self._last) - 1 :]
        pad = FrameBlock(self.layout, np.repeat(last.meta, self.lookahead, axis=0),
                         np.repeat(last.data, self.lookahead, axis=0))
        pad.meta[:, 0] = last.meta[0, 0] + np.arange(1, self.lookahead + 1) / self.fps
        out = self._run(pad)
        return out[:remaining]
