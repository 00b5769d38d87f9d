"""Hand-overs under faults: three ``stream-filter run --mqtt`` instances share eight performers through a
private Mosquitto, every performer streaming at its frame rate, while one node is stopped (SIGSTOP for
10 s, then SIGCONT), or killed (SIGKILL) and started again. Measured per moved performer, from the
source's own frame numbers: frames lost while it moved, and frames two nodes both emitted.

The goals (issue 21.2, 16.13): a planned move — a node joining, or resuming — loses at most 2 frames per
performer; a death loses at most 1 s of frames once it is seen (at once for a Last Will; after
``node_timeout_s`` for a frozen node, whose heartbeats merely stop); after a node resumes, no performer is
emitted twice for more than 100 ms. Every bound is derived from what the host delivered in the same run,
never a fixed speed: the frames a performer loses in a steady phase without moves (a loaded host drops
some anywhere) are allowed on top, and a wait on the broker is allowed the latency the styled frames
showed in that phase. Every wait is on an event (what the peer received), never a sleep then an assert.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import struct
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import pytest
from brokers import Broker
from conftest import CLIP_FILES
from test_mqtt import CliNode, Peer, eventually

from protocols.pose.codec import decode_message, encode_frame_binary, encode_hello
from stream_filter.app.replay import prepare

pytestmark = pytest.mark.timeout(240)
FREEZE_S = 10.0
STEADY_S = 3.0  # the phase without moves that the bounds are derived from
NODE_TIMEOUT_S = 2.0  # the default mqtt.node_timeout_s
PLANNED_LOST = 2  # frames a planned move may lose per performer (the goal)
DEATH_LOST_S = 1.0  # of frames a death may lose per performer, once it is seen
DOUBLE_S = 0.1  # of frames two nodes may both emit after a hand-over
PIDS = [f"p{i}" for i in range(8)]
#: frames per second of every performer (the clips' frames, re-timed): what is measured is ownership, and
#: eight performers at the clips' 120 fps through three nodes on two busy cores measure the host instead
#: (on a 2-core VM shared with other work, three nodes kept up with 8 × 30 fps, not 8 × 60)
FPS = 30.0
ARGS = ("--set", "mqtt.settle_s=0.2")


@dataclass
class Source:
    """The capture app: every performer at the same frame rate on an absolute schedule, looping its take
    with increasing seq; :attr:`sent` is when each seq went out (a stalled publisher skips ahead)."""

    peer: Peer
    takes: dict[str, Any]
    fps: float
    sent: dict[int, float] = field(default_factory=dict)
    stop: asyncio.Event = field(default_factory=asyncio.Event)

    async def run(self) -> None:
        start = time.monotonic()
        i = 0
        while not self.stop.is_set():
            for pid, (frames, _, _) in self.takes.items():
                payload = bytearray(encode_frame_binary(pid, i, frames.frame(i % len(frames))))
                struct.pack_into("<d", payload, 12, i / self.fps)  # the capture time, offset 12 (WEBSOCKET.md)
                self.peer.publish(f"stream-filter/{pid}/raw", bytes(payload))
            self.sent[i] = time.monotonic()
            i += 1
            delay = start + i / self.fps - time.monotonic()
            if delay < -1.0:  # this process stalled: skip ahead rather than burst
                start, delay = time.monotonic() - i / self.fps, 0.0
            await asyncio.sleep(max(delay, 0.0))

    def seqs(self, since: float, until: float = math.inf) -> set[int]:
        return {s for s, t in list(self.sent.items()) if since <= t < until}


class Styled:
    """What the peer received on the styled topics: per performer, per source frame, the nodes that
    emitted it and when it first arrived — read incrementally (:meth:`feed`), each message once."""

    def __init__(self, peer: Peer) -> None:
        self.peer = peer
        self.by: dict[str, dict[int, set[str]]] = defaultdict(lambda: defaultdict(set))
        self.at: dict[str, dict[int, float]] = defaultdict(dict)
        self._read = 0

    def feed(self) -> Styled:
        n = min(len(self.peer.messages), len(self.peer.times))
        for i in range(self._read, n):
            topic, payload, _, props = self.peer.messages[i]
            if topic.endswith("/styled"):
                pid = topic.split("/")[1]
                seq = decode_message(payload).seq  # type: ignore[union-attr]
                self.by[pid][seq].add(props.get("node", "?"))
                self.at[pid].setdefault(seq, self.peer.times[i])
        self._read = n
        return self

    def gaps(self, pid: str, seqs: set[int]) -> str:
        """For a report: the frames lost, and who emitted the frames around them."""
        lost = sorted(q for q in seqs if q not in self.by[pid])
        if not lost:
            return "none"
        before, after = self.by[pid].get(lost[0] - 1, set()), self.by[pid].get(lost[-1] + 1, set())
        return f"{lost[0]}..{lost[-1]} ({len(lost)}; {sorted(before)} before, {sorted(after)} after)"

    def lost(self, pid: str, seqs: set[int]) -> int:
        return sum(1 for s in seqs if s not in self.by[pid])

    def twice(self, pid: str, seqs: set[int]) -> int:
        return sum(1 for s in seqs if len(self.by[pid].get(s, ())) > 1)

    def owners(self, seqs: set[int]) -> dict[str, set[str]]:
        return {pid: set().union(*(self.by[pid].get(s, set()) for s in seqs)) for pid in self.by}


class Cluster:
    """Three nodes, the source and the peer; waits are on what the peer receives."""

    def __init__(self, port: int, takes: dict[str, Any]) -> None:
        self.port = port
        # the peer hears only what is measured — styled frames, the nodes' statuses — never the raw frames it
        # sends itself: a test process that lags behind the broker would read as nodes that stopped emitting
        self.peer = Peer(port, "stream-filter/+/styled").start()
        self.peer.c.subscribe("stream-filter/nodes/+/status", qos=1)
        self.nodes = {n: CliNode(port, n, *ARGS, preset="neutral") for n in ("a", "b", "c")}
        self.source = Source(self.peer, takes, FPS)
        self.takes = takes
        self.styled = Styled(self.peer)
        self.lag = 1.0  # how long ago "recent" frames were sent: their styled frames have arrived by then
        self.task: asyncio.Task[None] | None = None

    def statuses(self) -> dict[str, dict[str, Any]]:
        return {t.split("/")[2]: json.loads(p) for t, p, *_ in list(self.peer.messages)
                if t.endswith("/status") and "/nodes/" in t}

    def recent(self, window: float) -> set[int]:
        """The frames sent over ``window`` s, :attr:`lag` ago (their styled frames have had time to arrive)."""
        now = time.monotonic()
        return self.source.seqs(now - window - self.lag, now - self.lag)

    def spread(self, nodes: set[str]) -> bool:
        """Over the last second: every performer emitted by exactly one node, each of ``nodes`` emitting."""
        owners = self.styled.feed().owners(self.recent(1.0))
        return (set(owners) == set(self.takes) and all(len(o) == 1 for o in owners.values())
                and {n for o in owners.values() for n in o} == nodes)

    def shares(self) -> dict[str, str]:
        """Over the last second: the one node that emitted each performer (those with one)."""
        return {pid: next(iter(o)) for pid, o in self.styled.feed().owners(self.recent(1.0)).items() if len(o) == 1}

    async def start(self) -> None:
        await eventually(lambda: all(n.started for n in self.nodes.values()), 30, "three nodes started")
        await eventually(lambda: {n for n, s in self.statuses().items() if s["state"] == "online"} >= set(self.nodes),
                         15, "all three nodes online")
        for pid, (frames, _, _) in self.takes.items():
            self.peer.publish(f"stream-filter/{pid}/skeleton", encode_hello(pid, frames.layout.skeleton, FPS),
                              retain=True, qos=1)
        self.task = asyncio.create_task(self.source.run())
        await eventually(lambda: self.spread(set(self.nodes)), 30, "every performer on one node, each node a share")

    def diagnose(self) -> str:
        """For a failure: who emitted what over the last second, the statuses, the nodes' warnings."""
        owners = self.styled.feed().owners(self.recent(1.0))
        logs = {n: [ln for ln in node.lines if "WARNING" in ln or "INFO stream_filter.mqtt:" in ln][-12:]
                for n, node in self.nodes.items()}
        last = max(self.source.sent, default=-1)
        age = time.monotonic() - self.source.sent[last] if last >= 0 else -1
        return (f"source at seq {last}, {age:.2f} s ago; over the last second {owners}; "
                f"statuses {self.statuses()}; logs {json.dumps(logs, indent=1)}")

    async def steady(self) -> Baseline:
        """A phase without moves: the host's own frame loss and styled-frame latency, to derive bounds from."""
        t0 = time.monotonic()
        await eventually(lambda: time.monotonic() - t0 >= STEADY_S + 0.5, STEADY_S + 5, "the steady phase")
        seqs = self.source.seqs(t0, t0 + STEADY_S)
        styled = self.styled.feed()
        lost = max(styled.lost(pid, seqs) for pid in self.takes)
        lat = sorted(styled.at[pid][s] - self.source.sent[s] for pid in self.takes for s in seqs
                     if s in styled.at[pid])
        p99 = lat[int(0.99 * (len(lat) - 1))] if lat else 0.0
        self.lag = max(1.0, 2 * p99)  # what this host delivered
        return Baseline(lost / STEADY_S, p99, self.source.fps)

    async def drained(self) -> None:
        """Wait until the styled frames stop coming (the look-ahead flushed), at most 10 s."""
        seen = [len(self.peer.messages), time.monotonic()]

        def quiet() -> bool:
            if len(self.peer.messages) != seen[0]:
                seen[:] = [len(self.peer.messages), time.monotonic()]
            return time.monotonic() - seen[1] > 0.5

        await eventually(quiet, 10, "the styled frames drained")

    async def stop(self) -> None:
        """Stop the source once every frame sent so far has come out styled (or a second's worth of
        frames after it has passed, for frames that were lost): the pipelines' look-ahead holds the latest
        frames, which the measurement windows must not count as lost."""
        last = max(self.source.sent, default=-1)

        def through() -> bool:
            st = self.styled.feed()
            newest = max(self.source.sent, default=-1)
            return all(max(st.by[p], default=-1) >= last or newest > last + self.source.fps * (1 + self.lag)
                       for p in self.takes)

        await eventually(through, 30, "the frames sent so far styled")
        self.source.stop.set()
        if self.task is not None:
            await asyncio.wait_for(self.task, 10)

    def close(self) -> None:
        self.source.stop.set()
        if self.task is not None:
            self.task.cancel()
        for n in self.nodes.values():
            n.signal(signal.SIGCONT)
        times = {name: n.terminate() for name, n in self.nodes.items()}
        self.peer.stop()
        for name, n in self.nodes.items():
            n.close()
            assert "Traceback" not in n.output, (name, n.output[-4000:])
        assert all(t < 5 for t in times.values()), times


@dataclass
class Baseline:
    loss_per_s: float  # frames per second the worst performer lost without any move
    latency: float  # p99 from a frame's publication to its styled frame, seconds
    fps: float

    def allow(self, seconds: float) -> int:
        """The frames a performer loses anyway over ``seconds`` on this host, in this run."""
        return math.ceil(self.loss_per_s * seconds)


def _victim(shares: dict[str, str]) -> tuple[str, list[str]]:
    count = Counter(shares.values())
    victim = max(sorted(count), key=count.__getitem__)
    return victim, sorted(p for p, n in shares.items() if n == victim)


async def _taken_back(cl: Cluster, victim: str, moved: list[str], t0: float) -> None:
    """Wait for ``victim`` to emit its share again, and for one node per performer over a second after."""
    def back() -> bool:
        shares = cl.shares()
        return cl.spread(set(cl.nodes)) and {p for p, n in shares.items() if n == victim} == set(moved)

    await eventually(back, 30, f"{victim} takes its share back, every performer on one node")
    await eventually(lambda: time.monotonic() - t0 > 1.0 and back(), 10, "and stays so")


def _report(what: str, figures: dict[str, Any]) -> None:
    print(f"\n{what}: " + "; ".join(f"{k} {v}" for k, v in figures.items()))


async def test_a_frozen_node_hands_over_and_takes_its_share_back_make_before_break() -> None:
    """SIGSTOP for 10 s: the others take its performers once its heartbeats stop (a death: at most
    node_timeout_s + 1 s of frames); at SIGCONT it notices, drops everything and its backlog, and takes its
    share back make-before-break (a planned move: at most 2 frames, at most 100 ms emitted twice)."""
    takes = {pid: prepare(str(path)) for pid, path in zip(PIDS, CLIP_FILES[:8], strict=True)}
    with Broker() as broker:
        cl = Cluster(broker.port, takes)
        try:
            await cl.start()
            base = await cl.steady()
            victim, moved = _victim(cl.shares())
            cl.nodes[victim].signal(signal.SIGSTOP)
            t_stop = time.monotonic()

            def taken() -> bool:
                owners = cl.styled.feed().owners(cl.recent(0.3))
                return all(owners.get(p) and victim not in owners[p] for p in moved)

            await eventually(taken, NODE_TIMEOUT_S + 10, "the frozen node's performers emitted by the others")
            t_taken = time.monotonic()
            await eventually(lambda: time.monotonic() - t_stop >= FREEZE_S, FREEZE_S + 5, "the freeze")
            cl.nodes[victim].signal(signal.SIGCONT)
            t_cont = time.monotonic()
            await _taken_back(cl, victim, moved, t_cont)
            t_back = time.monotonic()
            await cl.stop()
            await cl.drained()
            st = cl.styled.feed()
            during = cl.source.seqs(t_stop, t_cont)
            after = cl.source.seqs(t_cont, t_back)
            lost_freeze = {p: st.lost(p, during) for p in moved}
            lost_back = {p: st.lost(p, after) for p in moved}
            print("\ntake-back gaps:", {p: st.gaps(p, after) for p in moved})
            twice = {p: st.twice(p, after | during) for p in takes}
            _report(f"frozen node {victim} ({len(moved)} performers {moved}), fps {base.fps:g}, steady loss "
                    f"{base.loss_per_s:.1f}/s, p99 latency {base.latency * 1000:.0f} ms",
                    {"moved after": f"{t_taken - t_stop:.2f} s", "frames lost while frozen": lost_freeze,
                     "frames lost at the take-back": lost_back, "frames emitted twice": twice})
            detect = NODE_TIMEOUT_S + base.latency
            assert max(lost_freeze.values()) <= (detect + DEATH_LOST_S) * base.fps + base.allow(FREEZE_S), lost_freeze
            assert max(lost_back.values()) <= PLANNED_LOST + base.allow(t_back - t_cont), lost_back
            assert max(twice.values()) <= math.ceil((DOUBLE_S + base.latency) * base.fps), twice
            out = cl.nodes[victim].output
            assert "stalled" in out or "membership lapsed" in out, out[-3000:]
        except AssertionError as e:
            raise AssertionError(f"{e}\n{cl.diagnose()}") from None
        finally:
            cl.close()


async def test_a_killed_node_is_replaced_and_a_restarted_one_takes_its_share_back() -> None:
    """SIGKILL: its Last Will moves its performers at once (a death: at most 1 s of frames); started again
    under the same node id it joins, and its share comes back make-before-break (a planned move: at most
    2 frames per performer, at most 100 ms emitted twice)."""
    takes = {pid: prepare(str(path)) for pid, path in zip(PIDS, CLIP_FILES[:8], strict=True)}
    with Broker() as broker:
        cl = Cluster(broker.port, takes)
        try:
            await cl.start()
            base = await cl.steady()
            victim, moved = _victim(cl.shares())
            cl.nodes[victim].signal(signal.SIGKILL)
            t_kill = time.monotonic()

            def taken() -> bool:
                return {p for p, n in cl.shares().items() if n != victim} == set(takes)

            await eventually(taken, 15, "the killed node's performers emitted by the others")
            t_taken = time.monotonic()
            cl.nodes[victim].close()
            cl.nodes[victim] = CliNode(cl.port, victim, *ARGS, preset="neutral")
            await eventually(lambda: cl.nodes[victim].started, 30, "the node started again")
            t_join = time.monotonic()
            await _taken_back(cl, victim, moved, t_join)
            t_back = time.monotonic()
            await cl.stop()
            await cl.drained()
            st = cl.styled.feed()
            lost_kill = {p: st.lost(p, cl.source.seqs(t_kill, t_join)) for p in moved}
            joined = cl.source.seqs(t_join, t_back)
            lost_join = {p: st.lost(p, joined) for p in moved}
            print("\nre-join gaps:", {p: st.gaps(p, joined) for p in moved})
            twice = {p: st.twice(p, joined) for p in takes}
            _report(f"killed node {victim} ({len(moved)} performers {moved}), fps {base.fps:g}, steady loss "
                    f"{base.loss_per_s:.1f}/s, p99 latency {base.latency * 1000:.0f} ms",
                    {"moved after": f"{t_taken - t_kill:.2f} s", "frames lost at the kill": lost_kill,
                     "frames lost at the re-join": lost_join, "frames emitted twice": twice})
            assert max(lost_kill.values()) <= (DEATH_LOST_S + base.latency) * base.fps + base.allow(t_join - t_kill), \
                lost_kill
            assert max(lost_join.values()) <= PLANNED_LOST + base.allow(t_back - t_join), lost_join
            assert max(twice.values()) <= math.ceil((DOUBLE_S + base.latency) * base.fps), twice
        except AssertionError as e:
            raise AssertionError(f"{e}\n{cl.diagnose()}") from None
        finally:
            cl.close()
