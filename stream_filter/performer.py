"""One live performer: its lifecycle, its pipeline and its counters. Sans-I/O: time is handed in.

Theory of operation
-------------------
Lifecycle (one table, :data:`TRANSITIONS`; an illegal transition raises with the state named)::

    warming ──first output──► streaming ──no input for stale_s──► stale ──no input for gone_s──► gone
       ▲                                                            │
       └──────────────────────────── input again ◄──────────────────┘

*warming*: frames are collected until the stream rate is known (sources that declare it skip this),
then the pipeline is built and fills its look-ahead; *streaming*: one frame out per frame in; *stale*: the
pipeline is drained so receivers get the last real poses, and dropped; input again starts a fresh
pipeline. A performer announced but never fed (a WebSocket hello alone) goes stale and gone on the same
clock, from when it was announced. A change of the frame layout (a sender starts sending a new blend
shape) and a new stream epoch (the sender restarted, :mod:`stream_filter.epoch`) drain and rebuild the
pipeline the same way. Drained frames go to :attr:`Performer.tail`, which the hub sends on paced at the
stream's rate: a burst of a whole look-ahead within a millisecond overruns receivers' socket buffers.

The stream rate matters because filters are sized in milliseconds: a VMC stream does not say its rate,
so its first frames are held (:data:`RATE_FRAMES` at least), and :func:`estimate_fps` measures them —
robustly, because a start-up burst or a stray timestamp must not size a pipeline for 110 kHz. A frame
that could not be filtered (NaN, a non-unit quaternion) is dropped alone and never held.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from .config import ChainConfig
from .errors import FrameError, StreamFilterError
from .filters.safety import Safety
from .live import LiveParams
from .logs import get_logger
from .pipeline import Pipeline, check_block
from .pose import Frame, FrameBlock, Layout

__all__ = ["State", "Performer", "Counters", "TRANSITIONS", "estimate_fps", "RATE_FRAMES", "MIN_FPS", "MAX_FPS"]

RATE_FRAMES: Final = 8
#: frames held at most while the rate cannot be measured (a start-up burst, all intervals unusable):
#: then the chain's ``fps`` is used
MAX_HELD: Final = 64
#: the range a measured rate is clamped to: filters are sized in milliseconds, so a rate is a size
MIN_FPS: Final = 10.0
MAX_FPS: Final = 480.0
log = get_logger("performer")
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
# a rebuild from STREAMING/WARMING and a restart are the same transition: back to warming up


class IllegalTransition(StreamFilterError):
    pass


def estimate_fps(times: Sequence[float]) -> float | None:
    """Frame rate from capture times, or ``None`` while it cannot be told.

    The median of the usable intervals — positive, finite, and no shorter than a frame at
    :data:`MAX_FPS` (shorter ones are a burst: frames that queued up and arrived together, which say
    nothing about the rate) — needs at least three of them. It is clamped to ``[MIN_FPS, MAX_FPS]`` and
    snapped to the nearest common capture rate when within 10%. Linear in the number of times."""
    t = np.asarray(times, dtype=np.float64)
    dt = np.diff(t[np.isfinite(t)])
    dt = dt[dt >= 0.5 / MAX_FPS]
    if len(dt) < 3:
        return None
    fps = min(max(1.0 / float(np.median(dt)), MIN_FPS), MAX_FPS)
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
    restarts: int = 0  # new stream epochs: the sender restarted, or came back after a silence
    nonfinite: int = 0  # output joint values that were not a pose and left as the input's (Pipeline._repair)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Performer:
    """A performer known to the service. ``live`` is its chain and the live changes on top of it."""

    pid: str
    source: str
    live: LiveParams
    fps: float | None = None  # declared by the source, or estimated
    stale_s: float = 1.0
    gone_s: float = 10.0
    last_input: float = 0.0  # arrival of the latest input (creation time until the first)
    state: State = State.WARMING
    counters: Counters = field(default_factory=Counters)
    pipeline: Pipeline | None = None
    layout: Layout | None = None
    extras: dict[str, Any] = field(default_factory=dict)  # protocol facts sinks need (VMC bone names…)
    started: float | None = None
    bypass: bool = False
    preset: str | None = None  # the preset its chain came from, when one did
    on_rebuild: Callable[[Performer], None] | None = None
    declared_fps: float | None = None
    _held: list[Frame] = field(default_factory=list)
    _seqs: deque[int] = field(default_factory=deque)  # source sequence numbers of frames in the pipeline
    _next_seq: int = 0
    #: source sequence numbers of the frames handed out by the last ingest/tick (sinks label frames with them)
    out_seqs: list[int] = field(default_factory=list)
    #: frames that drained a pipeline that ended (stale, restart, new layout), with their sequence numbers:
    #: the hub paces them at the stream's rate instead of sending them in one burst
    tail: list[tuple[Frame, int]] = field(default_factory=list)
    tail_fps: float | None = None  # the rate of the epoch the tail ended
    #: the pose the operator recalibrated to (a data row), given to every pipeline built for this performer
    neutral_row: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.declared_fps is None:
            self.declared_fps = self.fps

    # -- lifecycle -------------------------------------------------------------------------------------
    def _go(self, event: str) -> None:
        nxt = TRANSITIONS.get((self.state, event))
        if nxt is None:
            raise IllegalTransition(f"performer {self.pid}: no '{event}' from state {self.state.value}")
        self.state = nxt

    @property
    def chain(self) -> ChainConfig:
        return self.live.chain

    @property
    def last_seq(self) -> int:
        """Source sequence number of the latest frame in."""
        return self._next_seq - 1

    @property
    def lookahead_ms(self) -> float:
        return self.pipeline.lookahead_ms if self.pipeline is not None else float(self.chain.total_lookahead_ms())

    # -- frames ----------------------------------------------------------------------------------------
    def ingest(self, frame: Frame, now: float, new_layout: bool = False, seq: int | None = None,
               restart: bool = False) -> list[Frame]:
        """One frame in (arrived at ``now``, the source's ``seq`` if it numbers its frames); the frames
        that come out, whose source numbers are then in :attr:`out_seqs`. ``restart``: the source says a
        new epoch begins with this frame (the sender restarted, see :mod:`stream_filter.epoch`): what the
        pipeline holds is drained into :attr:`tail` and the rate is measured again. Raises
        :class:`FrameError` for a frame the pipeline refuses (counted here as ``dropped``)."""
        out: list[Frame] = []
        self.out_seqs = []
        if self.state is State.STALE:
            self._go("input")
            self.fps = self.declared_fps  # a new epoch: its rate is measured again
        self.last_input = now
        self.counters.frames_in += 1
        if restart and (self.pipeline is not None or self._held):
            self.counters.restarts += 1
            self._end_epoch("rebuild")
            self.fps = self.declared_fps
        changed = new_layout or (self.layout is not None and frame.layout.width != self.layout.width)
        if changed and self.layout is not None and (self.pipeline is not None or self._held):
            self.counters.rebuilds += 1
            self._end_epoch("rebuild")
        if self.started is None:
            self.started = frame.time
        self.layout = frame.layout
        if self.pipeline is None:
            try:
                check_block(frame.as_block(), frame.layout)  # a bad frame is dropped alone, never held
            except FrameError:
                self.counters.dropped += 1
                raise
            self._held.append(frame)
            self._seqs.append(self._next_seq if seq is None else seq)
            self._next_seq = (self._next_seq if seq is None else seq) + 1
            fps = self.fps
            if fps is None:
                fps = estimate_fps([f.time for f in self._held]) if len(self._held) >= RATE_FRAMES else None
                if fps is None:
                    if len(self._held) < MAX_HELD:
                        return out
                    fps = min(max(self.chain.fps, MIN_FPS), MAX_FPS)
            self.fps = fps
            self._build(fps)
            held, self._held = self._held, []
            block = FrameBlock(held[0].layout, np.stack([f.meta for f in held]), np.stack([f.data for f in held]))
            out += self._push(block)
        else:
            self._seqs.append(self._next_seq if seq is None else seq)
            self._next_seq = (self._next_seq if seq is None else seq) + 1
            out += self._push(frame.as_block())
        return out

    def _build(self, fps: float) -> None:
        assert self.layout is not None
        self.pipeline = Pipeline(self.layout.skeleton, self.chain, fps, self.layout.aux_size, performer=self.pid)
        self.pipeline.bypass = self.bypass
        self.pipeline.on_repair = self._repaired
        if self.live.changes:
            self.pipeline.apply(self.live.changes)  # validated against this chain when they were made
        if self.neutral_row is not None and len(self.neutral_row) == self.layout.width:
            self.pipeline.calibrate(self.neutral_row)
        if self.on_rebuild is not None:
            self.on_rebuild(self)

    def _repaired(self, pipe: Pipeline, n: int, names: list[str]) -> None:
        """The pipeline put the input's values out for ``n`` joint values that were not a pose: counted,
        and said once per performer (not once per pipeline: a rebuild does not say it again)."""
        first = self.counters.nonfinite == 0
        self.counters.nonfinite += n
        if first:
            log.warning("performer %s: the chain gave what is not a pose (a value not finite, or a quaternion not "
                        "of unit length) for %s: the input's values went out instead (counted as nonfinite; "
                        "said once)", self.pid, ", ".join(names))

    def _push(self, block: FrameBlock) -> list[Frame]:
        assert self.pipeline is not None
        try:
            got = self.pipeline.push_block(block)
        except FrameError:
            self.counters.dropped += len(block)
            for _ in range(len(block)):
                self._seqs.pop()
            raise
        return self.pushed(got)

    def pushed(self, got: FrameBlock) -> list[Frame]:
        """Book the frames a push of this performer's pipeline gave: the lifecycle,
        the counters and the source sequence numbers in :attr:`out_seqs`."""
        if len(got) and self.state is State.WARMING:
            self._go("output")
        self.counters.frames_out += len(got)
        self.out_seqs += [self._seqs.popleft() for _ in range(len(got))]
        return got.frames()

    def _end_epoch(self, event: str) -> None:
        """Drain the pipeline into :attr:`tail` and forget it (and any frames held to measure the rate)."""
        if self.pipeline is not None:
            got = self.pipeline.flush()
            self.tail_fps = self.pipeline.fps
            self.counters.frames_out += len(got)
            self.tail += zip(got.frames(), [self._seqs.popleft() for _ in range(len(got))], strict=True)
        self.pipeline = None
        self._held = []
        self._seqs.clear()
        if event == "rebuild" and self.state is not State.WARMING:
            self._go("rebuild")
        elif event == "silence":
            self._go("silence")

    def new_epoch(self) -> None:
        """Start the pipeline afresh from the next frame (a take starts and ends one, so that it replays
        exactly offline): what it holds drains into :attr:`tail`, paced out by the hub, so the output stays
        continuous in time; the rate is kept. Frames held to measure the rate are kept too.

        The neutral pose the old pipeline latched goes on to the new one (:attr:`neutral_row`, which the
        take's sidecar records for ``apply --take``): pressing record must not re-latch the look on
        whatever pose the performer holds at that moment."""
        if self.pipeline is not None:
            pose = self.pipeline.neutral_pose()
            if pose is not None:
                self.neutral_row = pose
            self._end_epoch("rebuild")

    def take_tail(self) -> list[tuple[Frame, int]]:
        tail, self.tail = self.tail, []
        return tail

    def reset(self) -> None:
        """After an internal error: drop the pipeline and what it holds (no output), warm up again."""
        self.pipeline = None
        self._held = []
        self._seqs.clear()
        self.tail = []
        self.fps = self.declared_fps
        if self.state is State.STREAMING:
            self._go("rebuild")

    def tick(self, now: float) -> None:
        """Advance the lifecycle on the clock: stale after ``stale_s`` of silence (draining what the
        look-ahead still holds into :attr:`tail`), gone after ``gone_s``. A performer that never sent a
        frame (a WebSocket hello and nothing else) ages the same way from when it was announced."""
        idle = now - self.last_input
        if self.state in (State.WARMING, State.STREAMING) and idle >= self.stale_s:
            self._end_epoch("silence")
        elif self.state is State.STALE and idle >= self.gone_s:
            self._go("timeout")

    # -- control ---------------------------------------------------------------------------------------
    def set_bypass(self, on: bool) -> None:
        self.bypass = on
        if self.pipeline is not None:
            self.pipeline.bypass = on

    def update(self, changes: Any) -> dict[str, dict[str, Any]]:
        """Validate a live change set against this performer's chain and apply it whole (or raise
        :class:`~stream_filter.errors.ConfigError`, changing nothing). Returns the cleaned set."""
        live, clean = self.live.with_changes(changes)
        self.commit(live, clean)
        return clean

    def commit(self, live: LiveParams, clean: dict[str, dict[str, Any]]) -> None:
        """Take a validated :class:`LiveParams` (from ``self.live.with_changes``): the second half of an
        all-or-nothing change across several performers."""
        self.live = live
        if self.pipeline is not None:
            self.pipeline.apply(clean)

    def replace_chain(self, chain: ChainConfig, live: dict[str, dict[str, Any]] | None = None) -> None:
        """Switch to another chain (a preset). With ``live`` — the new chain has the same structure — its
        live values ramp in; otherwise the pipeline is rebuilt from the next frame (its look-ahead is
        dropped: a visible hitch of that length, the price of a new structure)."""
        self.live = LiveParams(chain)
        if live is not None and self.pipeline is not None:
            self.pipeline.apply(live)
            return
        if self.pipeline is not None:
            self.pipeline = None
            self._seqs.clear()
            if self.state is not State.WARMING:
                self._go("rebuild")
            self.counters.rebuilds += 1

    def recalibrate(self) -> bool:
        """Take the latest input pose as the performer's neutral pose: the base of exaggeration's
        ``neutral`` base (it slerps in over ``ramp_ms``), kept across pipeline rebuilds. False when there is
        no pose yet or no filter in the chain takes one."""
        if self.pipeline is None or self.pipeline._last is None:
            return False
        last = self.pipeline._last
        self.neutral_row = last.data[len(last) - 1].copy()
        return self.pipeline.calibrate(self.neutral_row) > 0

    def current_params(self) -> dict[str, dict[str, Any]]:
        """Every filter's parameters as they are now (live changes included; ramp targets for numbers)."""
        return self.live.current()

    def lookahead_by_filter_ms(self) -> dict[str, float]:
        if self.pipeline is not None:
            fps = self.pipeline.fps
            return {k: round(v * 1000.0 / fps, 1) for k, v in self.pipeline.lookahead_by_filter().items()}
        return {k: float(v) for k, v in self.chain.needs_ms().items()}

    def safety(self) -> dict[str, Any] | None:
        """What the body-safety pass of the current pipeline does on this performer's body: the parts on,
        the parts off and why (:meth:`Safety.describe <stream_filter.filters.safety.Safety.describe>`);
        ``None`` without a pipeline or a safety stage."""
        pipe = self.pipeline
        if pipe is None:
            return None
        stage = next((f for f in pipe.filters if isinstance(f, Safety)), None)
        return None if stage is None else stage.describe()

    def describe(self) -> dict[str, Any]:
        return {
            "id": self.pid,
            "source": self.source,
            "state": self.state.value,
            "fps": self.fps,
            "lookahead_ms": round(self.lookahead_ms, 1),
            "bypass": self.bypass,
            "joints": 0 if self.layout is None else self.layout.n_joints,
            "safety": self.safety(),
            **self.counters.as_dict(),
        }
