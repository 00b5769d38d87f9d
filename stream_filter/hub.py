"""The hub: performers by id, frames in from any source, stylised frames out to every sink. No I/O.

Sources call :meth:`Hub.ingest` with a frame and its arrival time; the hub runs the performer's pipeline
and hands what comes out to each sink's ``frames`` method. Sinks are non-blocking by contract — they
copy what they need into a bounded place of their own (a UDP send, a subscriber's latest-frame slot, a
bounded publish queue) and return — so one slow consumer can never hold the pipeline up.
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from .config import ChainConfig, Config
from .errors import ConfigError, FrameError
from .performer import Performer, State
from .pose import Frame

__all__ = ["Hub", "Sink", "LatencyStats"]


class Sink(Protocol):
    name: str

    def hello(self, performer: Performer) -> None:
        """The performer's skeleton or frame layout is known or changed."""

    def frames(self, performer: Performer, frames: list[Frame]) -> None:
        """Stylised frames, in order. Must not block."""

    def gone(self, performer: Performer) -> None:
        """The performer was dropped."""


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
    def __init__(self, config: Config, clock: Callable[[], float]) -> None:
        self.config = config
        self.clock = clock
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
        self.pending_updates: dict[str, dict[str, dict[str, Any]]] = {}  # live changes for performers to come
        # what "every performer" commands set, so a performer that (re)connects later gets it too
        self.global_updates: dict[str, dict[str, Any]] = {}
        self.global_chain: ChainConfig | None = None
        self.global_preset: str | None = config.preset
        svc = config.section("service")
        self.stale_s = float(svc["stale_ms"]) / 1000.0
        self.gone_s = float(svc["gone_ms"]) / 1000.0

    # -- performers ------------------------------------------------------------------------------------
    def performer(self, pid: str, source: str, fps: float | None = None) -> Performer:
        p = self.performers.get(pid)
        if p is None or p.state is State.GONE:
            chain = self.global_chain or self.config.chain_for(pid)
            p = Performer(pid, source, chain, fps, self.stale_s, self.gone_s)
            p.preset = self.global_preset if (self.global_chain or pid not in self.config.performers) else None
            p.on_rebuild = self._announce
            if self.global_bypass:
                p.set_bypass(True)
            for changes in (self.global_updates, self.pending_updates.pop(pid, None)):
                if changes:
                    # only what this performer's chain has: a per-performer chain may lack a filter
                    with contextlib.suppress(ConfigError):
                        p.update({f: v for f, v in changes.items() if f in chain.order})
            self.performers[pid] = p
        elif fps is not None and p.fps is None:
            p.fps = fps
        return p

    def count(self, pid: str, kind: str, n: int = 1) -> None:
        """Attribute bad input (``malformed``, ``late``, ``dropped``) to a performer, if it is known yet."""
        p = self.performers.get(pid)
        if p is not None:
            setattr(p.counters, kind, getattr(p.counters, kind) + n)

    def _announce(self, p: Performer) -> None:
        for s in self.sinks:
            s.hello(p)

    # -- frames ----------------------------------------------------------------------------------------
    def ingest(self, pid: str, source: str, frame: Frame, arrival: float, *, new_layout: bool = False,
               fps: float | None = None, extras: dict[str, Any] | None = None, seq: int | None = None) -> int:
        """One frame from a source; returns how many stylised frames went out."""
        p = self.performer(pid, source, fps)
        if extras:
            p.extras.update(extras)
        try:
            out = p.ingest(frame, arrival, new_layout, seq)
        except FrameError:
            return 0
        for cb in self.on_input:
            cb(p, frame)
        if out:
            self._deliver(p, out)
            lat = self.clock() - arrival
            self.latency.add(lat)
            stats = self.latency_by_performer.get(pid)
            if stats is None:
                stats = self.latency_by_performer[pid] = LatencyStats.create(1024)
            stats.add(lat)
            if self.observe_latency is not None:
                self.observe_latency(pid, lat)
        return len(out)

    def _deliver(self, p: Performer, frames: list[Frame]) -> None:
        for s in self.sinks:
            s.frames(p, frames)
        for cb in self.on_output:
            cb(p, frames)

    def tick(self) -> None:
        """Lifecycle on the clock: stale performers flush, gone ones are removed."""
        now = self.clock()
        for pid, p in list(self.performers.items()):
            out = p.tick(now)
            if out:
                self._deliver(p, out)
            if p.state is State.GONE:
                for s in self.sinks:
                    s.gone(p)
                for cb in self.on_gone:
                    cb(p)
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

    def totals(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self.performers.values():
            for k, v in p.counters.as_dict().items():
                out[k] = out.get(k, 0) + v
        return out
