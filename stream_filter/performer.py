"""One live performer: its lifecycle, its pipeline and its counters. Sans-I/O: time is handed in.

Theory of operation
-------------------
Lifecycle (one table, :data:`TRANSITIONS`; an illegal transition raises with the state named)::

    warming ──first output──► streaming ──no input for stale_s──► stale ──no input for gone_s──► gone
       ▲                                                            │
       └──────────────────────────── input again ◄──────────────────┘

*warming*: frames are collected until the stream rate is known (sources that declare it skip this),
then the pipeline is built and fills its look-ahead; *streaming*: one frame out per frame in; *stale*: the
pipeline is flushed so receivers get the last real pose, and dropped; input again starts a fresh
pipeline. A change of the frame layout (a sender starts sending a new blend shape) flushes and rebuilds
the pipeline the same way.

The stream rate matters because filters are sized in milliseconds: a VMC stream does not say its rate,
so the first :data:`RATE_FRAMES` frames are held, the median interval measured, and snapped to the
nearest common capture rate when within 10%.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from .config import ChainConfig
from .errors import FrameError, StreamFilterError
from .pipeline import Pipeline
from .pose import Frame, FrameBlock, Layout

__all__ = ["State", "Performer", "Counters", "TRANSITIONS", "estimate_fps", "RATE_FRAMES"]

RATE_FRAMES: Final = 8
COMMON_RATES: Final = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 72.0, 90.0, 100.0, 120.0, 144.0, 240.0)


class State(enum.Enum):
    WARMING = "warming"
    STREAMING = "streaming"
    STALE = "stale"
    GONE = "gone"


#: every legal (state, event) -> next state
TRANSITIONS: Final[dict[tuple[State, str], State]] = {
    (State.WARMING, "output"): State.STREAMING,
    (State.WARMING, "silence"): State.STALE,
    (State.STREAMING, "silence"): State.STALE,
    (State.STREAMING, "rebuild"): State.WARMING,
    (State.WARMING, "rebuild"): State.WARMING,
    (State.STALE, "input"): State.WARMING,
    (State.STALE, "timeout"): State.GONE,
}


class IllegalTransition(StreamFilterError):
    pass


def estimate_fps(times: list[float], fallback: float) -> float:
    """Frame rate from capture times: the median interval, snapped to a common rate within 10%."""
    if len(times) < 3:
        return fallback
    dt = float(np.median(np.diff(times)))
    if dt <= 0:
        return fallback
    fps = 1.0 / dt
    best = min(COMMON_RATES, key=lambda r: abs(r - fps))
    return best if abs(best - fps) <= 0.1 * best else fps


@dataclass
class Counters:
    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0  # frames refused (bad values, overflow)
    malformed: int = 0  # undecodable input attributed to this performer
    late: int = 0  # out-of-order or duplicate frames
    rebuilds: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Performer:
    """A performer known to the service. ``chain`` is its (per-performer) filter configuration."""

    pid: str
    source: str
    chain: ChainConfig
    fps: float | None = None  # declared by the source, or estimated
    stale_s: float = 1.0
    gone_s: float = 10.0
    state: State = State.WARMING
    counters: Counters = field(default_factory=Counters)
    pipeline: Pipeline | None = None
    layout: Layout | None = None
    extras: dict[str, Any] = field(default_factory=dict)  # protocol facts sinks need (VMC bone names…)
    last_input: float = 0.0
    started: float | None = None
    bypass: bool = False
    preset: str | None = None  # the preset its chain came from, when one did
    on_rebuild: Callable[[Performer], None] | None = None
    _held: list[Frame] = field(default_factory=list)
    _pending_updates: dict[str, dict[str, Any]] = field(default_factory=dict)
    _seqs: deque[int] = field(default_factory=deque)  # source sequence numbers of frames in the pipeline
    _next_seq: int = 0
    #: source sequence numbers of the frames handed out by the last ingest/tick (sinks label frames with them)
    out_seqs: list[int] = field(default_factory=list)

    # -- lifecycle -------------------------------------------------------------------------------------
    def _go(self, event: str) -> None:
        nxt = TRANSITIONS.get((self.state, event))
        if nxt is None:
            raise IllegalTransition(f"performer {self.pid}: no '{event}' from state {self.state.value}")
        self.state = nxt

    @property
    def last_seq(self) -> int:
        """Source sequence number of the latest frame in."""
        return self._next_seq - 1

    @property
    def lookahead_ms(self) -> float:
        return self.pipeline.lookahead_ms if self.pipeline is not None else float(self.chain.total_lookahead_ms())

    # -- frames ----------------------------------------------------------------------------------------
    def ingest(self, frame: Frame, now: float, new_layout: bool = False, seq: int | None = None) -> list[Frame]:
        """One frame in (arrived at ``now``, the source's ``seq`` if it numbers its frames); the frames
        that come out, whose source numbers are then in :attr:`out_seqs`. Raises :class:`FrameError` for
        a frame the pipeline refuses (counted by the caller)."""
        out: list[Frame] = []
        self.out_seqs = []
        if self.state is State.STALE:
            self._go("input")
        if self.started is None:
            self.started = frame.time
        self.last_input = now
        self.counters.frames_in += 1
        changed = new_layout or (self.layout is not None and frame.layout.width != self.layout.width)
        if changed and self.layout is not None:
            out += self._flush()
            if self.state is not State.WARMING:
                self._go("rebuild")
            self.counters.rebuilds += 1
        self.layout = frame.layout
        self._seqs.append(self._next_seq if seq is None else seq)
        self._next_seq = (self._next_seq if seq is None else seq) + 1
        if self.pipeline is None:
            self._held.append(frame)
            if self.fps is None and len(self._held) < RATE_FRAMES:
                return out
            fps = self.fps or estimate_fps([f.time for f in self._held], self.chain.fps)
            self.fps = fps
            self._build(fps)
            held, self._held = self._held, []
            block = FrameBlock(held[0].layout, np.stack([f.meta for f in held]), np.stack([f.data for f in held]))
            out += self._push(block)
        else:
            out += self._push(frame.as_block())
        return out

    def _build(self, fps: float) -> None:
        assert self.layout is not None
        self.pipeline = Pipeline(self.layout.skeleton, self.chain, fps, self.layout.aux_size, performer=self.pid)
        self.pipeline.bypass = self.bypass
        if self._pending_updates:
            self.pipeline.update(self._pending_updates)
        if self.on_rebuild is not None:
            self.on_rebuild(self)

    def _push(self, block: FrameBlock) -> list[Frame]:
        assert self.pipeline is not None
        try:
            got = self.pipeline.push_block(block)
        except FrameError:
            self.counters.dropped += len(block)
            for _ in range(len(block)):
                self._seqs.pop()
            raise
        if len(got) and self.state is State.WARMING:
            self._go("output")
        self.counters.frames_out += len(got)
        self.out_seqs += [self._seqs.popleft() for _ in range(len(got))]
        return got.frames()

    def _flush(self) -> list[Frame]:
        out: list[Frame] = []
        if self.pipeline is not None:
            got = self.pipeline.flush()
            self.counters.frames_out += len(got)
            self.out_seqs += [self._seqs.popleft() for _ in range(len(got))]
            out = got.frames()
        self.pipeline = None
        self._held = []
        self._seqs.clear()
        return out

    def tick(self, now: float) -> list[Frame]:
        """Advance the lifecycle on the clock: stale after ``stale_s`` of silence (flushing what the
        look-ahead still holds), gone after ``gone_s``."""
        idle = now - self.last_input
        self.out_seqs = []
        if self.state in (State.WARMING, State.STREAMING) and idle >= self.stale_s and self.counters.frames_in:
            out = self._flush()
            self._go("silence")
            return out
        if self.state is State.STALE and idle >= self.gone_s:
            self._go("timeout")
        return []

    # -- control ---------------------------------------------------------------------------------------
    def set_bypass(self, on: bool) -> None:
        self.bypass = on
        if self.pipeline is not None:
            self.pipeline.bypass = on

    def update(self, changes: dict[str, dict[str, Any]]) -> None:
        """Live parameter changes (validated whole by the pipeline; kept for the next rebuild too)."""
        if self.pipeline is not None:
            self.pipeline.update(changes)
        for f, params in changes.items():
            self._pending_updates.setdefault(f, {}).update(params)

    def replace_chain(self, chain: ChainConfig, live: dict[str, dict[str, Any]] | None = None) -> None:
        """Switch to another chain (a preset). With ``live`` — the new chain has the same structure — its
        live values ramp in; otherwise the pipeline is rebuilt from the next frame (its look-ahead is
        dropped: a visible hitch of that length, the price of a new structure)."""
        self.chain = chain
        self._pending_updates.clear()
        if live is not None and self.pipeline is not None:
            self.pipeline.update(live)
            return
        if self.pipeline is not None:
            self.pipeline = None
            self._seqs.clear()
            if self.state is not State.WARMING:
                self._go("rebuild")
            self.counters.rebuilds += 1

    def recalibrate(self) -> bool:
        """Use the latest input pose as the ``rest`` base of exaggeration."""
        if self.pipeline is None or self.pipeline._last is None:
            return False
        last = self.pipeline._last.frame(len(self.pipeline._last) - 1)
        done = False
        for f in self.pipeline.filters:
            if f.name == "exaggerate" and hasattr(f, "calibrate"):
                f.calibrate(last.rot, last.root)
                done = True
        return done

    def current_params(self) -> dict[str, dict[str, Any]]:
        """Every filter's parameters as they are now (live changes included; ramp targets for numbers)."""
        out = {k: dict(v) for k, v in self.chain.filters.items()}
        for f, params in self._pending_updates.items():
            out[f].update(params)
        if self.pipeline is not None:
            for flt in self.pipeline.filters:
                out[flt.name].update(flt.params)
        return out

    def lookahead_by_filter_ms(self) -> dict[str, float]:
        if self.pipeline is not None:
            fps = self.pipeline.fps
            return {k: round(v * 1000.0 / fps, 1) for k, v in self.pipeline.lookahead_by_filter().items()}
        return {k: float(v) for k, v in self.chain.needs_ms().items()}

    def describe(self) -> dict[str, Any]:
        return {
            "id": self.pid,
            "source": self.source,
            "state": self.state.value,
            "fps": self.fps,
            "lookahead_ms": round(self.lookahead_ms, 1),
            "bypass": self.bypass,
            "joints": 0 if self.layout is None else self.layout.n_joints,
            **self.counters.as_dict(),
        }
