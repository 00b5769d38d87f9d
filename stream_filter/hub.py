"""The hub: performers by id, frames in from any source, stylised frames out to every sink. No I/O.

Theory of operation
-------------------
Sources call :meth:`Hub.ingest` with a frame and its arrival time; the hub runs the performer's pipeline
and hands what comes out to each sink's ``frames`` method with the frames' source sequence numbers. Sinks
are non-blocking by contract — they copy what they need into a bounded place of their own (a UDP send, a
subscriber's slot, a bounded publish queue) and return — so one slow consumer can never hold the pipeline
up.

The hub is also a fault boundary (:mod:`stream_filter.faults`): a sink that raises is counted, told to
:meth:`Sink.reset` what it holds for that performer, and the other sinks and performers carry on; a
performer whose pipeline raises is reset and warms up again. Nothing a sink or a pipeline does reaches
the source that called :meth:`ingest`.

Frames that drain a pipeline that ended (the performer went quiet, its sender restarted, its layout
changed) are not sent in one burst: :meth:`tick` releases them at the stream's rate, and any live output
of the performer first releases what is still waiting, so order is kept.

Live parameters are :class:`~stream_filter.live.LiveParams`: one per performer, one for "every performer"
(:attr:`Hub.global_live`, which performers that connect later also get) and one per performer that is not
here yet (:attr:`Hub.pending`, from a retained MQTT config message), all validated by the same rules.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Final, Protocol

from .config import ChainConfig, Config
from .errors import FrameError
from .faults import Faults
from .live import LiveParams
from .logs import get_logger
from .performer import Performer, State
from .pose import Frame

__all__ = ["Hub", "Sink", "LatencyStats", "MAX_PENDING"]

#: performers not here yet whose live changes are kept (retained MQTT config messages): bounded
MAX_PENDING: Final = 1024
log = get_logger("hub")


class Sink(Protocol):
    name: str

    def hello(self, performer: Performer) -> None:
        """The performer's skeleton or frame layout is known or changed."""

    def frames(self, performer: Performer, frames: list[Frame], seqs: list[int]) -> None:
        """Stylised frames, in order, with their source sequence numbers. Must not block."""

    def gone(self, performer: Performer) -> None:
        """The performer was dropped."""

    def reset(self, performer: Performer) -> None:
        """Forget what is held for this performer (after an internal error in this sink)."""


@dataclass
class LatencyStats:
    """Processing latency (input arrival to hand-off to the sinks), on top of the look-ahead."""

    window: deque[float]

    @classmethod
    def create(cls, size: int = 4096) -> LatencyStats:
        return cls(deque(maxlen=size))

    def add(self, seconds: float) -> None:
        self.window.append(seconds)

    def percentile(self, p: float) -> float:
        if not self.window:
            return 0.0
        data = sorted(self.window)
        return data[min(len(data) - 1, int(p / 100.0 * len(data)))]


class Hub:
    def __init__(self, config: Config, clock: Callable[[], float], faults: Faults | None = None) -> None:
        self.config = config
        self.clock = clock
        self.faults = faults or Faults(clock)
        self.performers: dict[str, Performer] = {}
        self.sinks: list[Sink] = []
        self.latency = LatencyStats.create()
        self.latency_by_performer: dict[str, LatencyStats] = {}
        self.on_output: list[Callable[[Performer, list[Frame]], None]] = []
        #: every accepted input frame, before the pipeline (the raw side of the operator page's A/B)
        self.on_input: list[Callable[[Performer, Frame], None]] = []
        self.on_gone: list[Callable[[Performer], None]] = []
        #: processing latency per performer, for a metrics histogram (set by the service)
        self.observe_latency: Callable[[str, float], None] | None = None
        self.global_bypass = False
        #: performers that start bypassed when they connect (a show file's ``[show] bypass``)
        self.bypass_next: set[str] = set()
        #: the chain of the last preset switched for every performer (None: each performer's configured one)
        self.global_chain: ChainConfig | None = None
        #: what "every performer" commands set, so a performer that (re)connects later gets it too
        self.global_live = LiveParams(config.chain)
        #: live changes for performers not here yet, validated against the chain they will get
        self.pending: OrderedDict[str, LiveParams] = OrderedDict()
        self.global_preset: str | None = config.preset
        svc = config.section("service")
        self.stale_s = float(svc["stale_ms"]) / 1000.0
        self.gone_s = float(svc["gone_ms"]) / 1000.0
        self._paced: dict[str, deque[tuple[float, Frame, int]]] = {}

    # -- performers ------------------------------------------------------------------------------------
    def chain_for(self, pid: str) -> ChainConfig:
        """The chain a performer gets when it connects."""
        return self.global_chain or self.config.chain_for(pid)

    def performer(self, pid: str, source: str, fps: float | None = None, now: float | None = None) -> Performer:
        p = self.performers.get(pid)
        if p is None or p.state is State.GONE:
            chain = self.chain_for(pid)
            live, skipped = LiveParams(chain).merged(self.global_live)
            pending = self.pending.pop(pid, None)
            if pending is not None:
                live, more = live.merged(pending)
                skipped += more
            for e in skipped:  # a per-performer chain that cannot take an "every performer" change
                log.warning("performer %s: a live change does not fit its chain, left out: %s", pid, e)
            p = Performer(pid, source, live, fps, self.stale_s, self.gone_s,
                          last_input=self.clock() if now is None else now)
            p.preset = self.global_preset if (self.global_chain or pid not in self.config.performers) else None
            p.on_rebuild = self._announce
            if self.global_bypass or pid in self.bypass_next:
                p.set_bypass(True)
            self.performers[pid] = p
        elif fps is not None and p.fps is None:
            p.fps = p.declared_fps = fps
        return p

    def set_pending(self, pid: str, changes: Any) -> dict[str, dict[str, Any]]:
        """Keep live changes for a performer that is not here yet, validated now against the chain it will
        get (raises :class:`~stream_filter.errors.ConfigError` and keeps nothing if they do not fit).
        Returns the cleaned set."""
        base = self.pending.get(pid) or LiveParams(self.chain_for(pid))
        live, clean = base.with_changes(changes)
        self.pending[pid] = live
        self.pending.move_to_end(pid)
        while len(self.pending) > MAX_PENDING:
            self.pending.popitem(last=False)
        return clean

    def count(self, pid: str, kind: str, n: int = 1) -> None:
        """Attribute bad input (``malformed``, ``late``, ``dropped``) to a performer, if it is known yet."""
        p = self.performers.get(pid)
        if p is not None:
            setattr(p.counters, kind, getattr(p.counters, kind) + n)

    def _announce(self, p: Performer) -> None:
        for s in self.sinks:
            try:
                s.hello(p)
            except Exception as e:
                self._sink_failed(s, p, e)

    # -- frames ----------------------------------------------------------------------------------------
    def ingest(self, pid: str, source: str, frame: Frame, arrival: float, *, new_layout: bool = False,
               fps: float | None = None, extras: dict[str, Any] | None = None, seq: int | None = None,
               restart: bool = False) -> int:
        """One frame from a source; returns how many stylised frames went out now."""
        p = self.performer(pid, source, fps, arrival)
        if extras:
            p.extras.update(extras)
        try:
            out = p.ingest(frame, arrival, new_layout, seq, restart)
        except FrameError:
            return 0  # counted by the performer
        except Exception as e:
            self.faults.record("performer", e, f"performer {pid}")
            p.reset()
            return 0
        if p.tail or pid in self._paced:
            self._pace(p, p.take_tail(), arrival, now_all=bool(out))
        for cb in self.on_input:
            try:
                cb(p, frame)
            except Exception as e:
                self.faults.record("input-callback", e, f"performer {pid}")
        if out:
            self._emit(p, out, p.out_seqs, arrival)
        return len(out)

    def _emit(self, p: Performer, out: list[Frame], seqs: list[int], arrival: float) -> None:
        """Live output of ``p`` to the sinks, and its latency since the input's arrival."""
        self._deliver(p, out, seqs)
        lat = self.clock() - arrival
        self.latency.add(lat)
        stats = self.latency_by_performer.get(p.pid)
        if stats is None:
            stats = self.latency_by_performer[p.pid] = LatencyStats.create(1024)
        stats.add(lat)
        if self.observe_latency is not None:
            self.observe_latency(p.pid, lat)

    def _sink_failed(self, s: Sink, p: Performer, e: Exception) -> None:
        self.faults.record(f"sink:{getattr(s, 'name', type(s).__name__)}", e, f"performer {p.pid}")
        try:
            s.reset(p)
        except Exception as again:
            self.faults.record(f"sink:{getattr(s, 'name', type(s).__name__)}", again, f"reset for {p.pid}")

    def _deliver(self, p: Performer, frames: list[Frame], seqs: list[int]) -> None:
        for s in self.sinks:
            try:
                s.frames(p, frames, seqs)
            except Exception as e:
                self._sink_failed(s, p, e)
        for cb in self.on_output:
            try:
                cb(p, frames)
            except Exception as e:
                self.faults.record("output-callback", e, f"performer {p.pid}")

    def _pace(self, p: Performer, tail: list[tuple[Frame, int]], now: float, *, now_all: bool = False) -> None:
        """Queue drained frames to go out one frame period apart (the first at once). ``now_all``: live
        output follows, so whatever still waits goes first, all of it."""
        q = self._paced.get(p.pid)
        if q is None:
            q = self._paced[p.pid] = deque()
        fps = p.tail_fps or p.fps
        period = 1.0 / fps if fps else 0.0
        due = q[-1][0] + period if q else now
        for f, seq in tail:
            q.append((due, f, seq))
            due += period
        self._release(p, q, float("inf") if now_all else now)

    def _release(self, p: Performer, q: deque[tuple[float, Frame, int]], until: float) -> None:
        frames: list[Frame] = []
        seqs: list[int] = []
        while q and q[0][0] <= until:
            _, f, seq = q.popleft()
            frames.append(f)
            seqs.append(seq)
        if frames:
            self._deliver(p, frames, seqs)
        if not q:
            self._paced.pop(p.pid, None)

    def tick(self) -> None:
        """Lifecycle on the clock: stale performers drain (paced), gone ones are removed; paced frames that
        are due go out."""
        now = self.clock()
        for pid, p in list(self.performers.items()):
            try:
                p.tick(now)
                if p.tail:
                    self._pace(p, p.take_tail(), now)
                q = self._paced.get(pid)
                if q is not None:
                    self._release(p, q, float("inf") if p.state is State.GONE else now)
            except Exception as e:
                self.faults.record("performer", e, f"performer {pid} (tick)")
                p.reset()
            if p.state is State.GONE:
                self._paced.pop(pid, None)
                for s in self.sinks:
                    try:
                        s.gone(p)
                    except Exception as e:
                        self._sink_failed(s, p, e)
                for cb in self.on_gone:
                    try:
                        cb(p)
                    except Exception as e:
                        self.faults.record("gone-callback", e, f"performer {pid}")
                del self.performers[pid]
                self.latency_by_performer.pop(pid, None)

    def set_bypass(self, on: bool, pids: Iterable[str] | None = None) -> None:
        if pids is None:
            self.global_bypass = on
            targets: Iterable[Performer] = self.performers.values()
        else:
            targets = [self.performers[p] for p in pids if p in self.performers]
        for p in targets:
            p.set_bypass(on)
