"""A frozen node: three ``stream-filter run --mqtt`` instances share eight performers through a private
Mosquitto; one is stopped (SIGSTOP) for 10 s. Its performers must move to the others within 5 s, and when
it resumes it must notice (its clock jumped, its own heartbeats lapsed) and give them up before it
handles the backlog, so that no performer is emitted by two nodes at once for more than 1 s."""

from __future__ import annotations

import asyncio
import json
import signal
import struct
import time
from collections import Counter, defaultdict
from typing import Any

import pytest
from brokers import Broker
from conftest import CLIP_FILES
from test_mqtt import FACTOR, CliNode, Peer, eventually

from protocols.pose.codec import encode_frame_binary, encode_hello
from stream_filter.app.replay import prepare

pytestmark = pytest.mark.timeout(150)
FREEZE_S = 10.0
MOVE_LIMIT_S = 5.0  # the frozen node's performers resume on another node within this
OVERLAP_LIMIT_S = 1.0  # after it resumes: two nodes emitting one performer, at most this long


async def _stream(peer: Peer, takes: dict[str, Any], stop: asyncio.Event) -> None:
    """Every performer at its frame rate, on an absolute schedule, looping its take with increasing seq
    and time (what a capture app does), until ``stop``."""
    fps = min(t[2] for t in takes.values())
    start = time.monotonic()
    i = 0
    while not stop.is_set():
        for pid, (frames, _, _) in takes.items():
            frame = frames.frame(i % len(frames))
            payload = bytearray(encode_frame_binary(pid, i, frame))
            struct.pack_into("<d", payload, 12, i / fps)  # the capture time, offset 12 (WEBSOCKET.md)
            peer.publish(f"stream-filter/{pid}/raw", bytes(payload))
        i += 1
        delay = start + i / fps - time.monotonic()
        if delay < -1.0:  # this process stalled: skip ahead rather than burst
            start, delay = time.monotonic() - i / fps, 0.0
        await asyncio.sleep(max(delay, 0.0))


def _styled(peer: Peer, since: float = -1.0, until: float = float("inf")) -> list[tuple[float, str, str]]:
    """(arrival, performer, emitting node) of every styled frame that arrived in [since, until)."""
    out = []
    for t, (topic, _, _, props) in zip(peer.times, list(peer.messages), strict=False):
        if since <= t < until and topic.endswith("/styled"):
            out.append((t, topic.split("/")[1], props.get("node", "?")))
    return out


def _owners(peer: Peer, window: float) -> dict[str, set[str]]:
    now = time.monotonic()
    owners: dict[str, set[str]] = defaultdict(set)
    for _, pid, node in _styled(peer, now - window):
        owners[pid].add(node)
    return owners


def _overlap(events: list[tuple[float, str, str]]) -> dict[str, float]:
    """Per performer: for how long two nodes emitted it at once — the total length of the intersections
    of each node's span (first to last styled frame) with every other node's."""
    spans: dict[str, dict[str, list[float]]] = defaultdict(dict)
    for t, pid, node in events:
        span = spans[pid].setdefault(node, [t, t])
        span[0], span[1] = min(span[0], t), max(span[1], t)
    out = {}
    for pid, by_node in spans.items():
        nodes = sorted(by_node)
        total = 0.0
        for i, a in enumerate(nodes):
            for b in nodes[i + 1:]:
                (a0, a1), (b0, b1) = by_node[a], by_node[b]
                total += max(0.0, min(a1, b1) - max(a0, b0))
        out[pid] = total
    return out


async def test_a_frozen_node_hands_over_and_yields_without_lasting_duplicates() -> None:
    takes = {f"p{i}": prepare(str(path)) for i, path in enumerate(CLIP_FILES[:8])}
    with Broker() as broker:
        peer = Peer(broker.port).start()
        # the neutral chain: what is tested is ownership, and three nodes running a stylising chain for eight
        # performers on two cores starve each other (dropped frames would read as a failed hand-over)
        nodes = {n: CliNode(broker.port, n, "--set", "mqtt.settle_s=0.2", preset="neutral") for n in ("a", "b", "c")}
        stop = asyncio.Event()
        streaming: asyncio.Task[None] | None = None
        try:
            await eventually(lambda: all(n.started for n in nodes.values()), 30, "three nodes started")

            def online() -> set[str]:
                last = {t.split("/")[2]: json.loads(p)["state"] for t, p, *_ in list(peer.messages)
                        if t.endswith("/status") and "/nodes/" in t}
                return {n for n, state in last.items() if state == "online"}

            await eventually(lambda: online() >= set(nodes), 10, "all three nodes online")
            for pid, (frames, _, fps) in takes.items():
                peer.publish(f"stream-filter/{pid}/skeleton", encode_hello(pid, frames.layout.skeleton, fps),
                             retain=True, qos=1)
            streaming = asyncio.create_task(_stream(peer, takes, stop))

            def steady() -> bool:
                owners = _owners(peer, 0.5)
                return set(owners) == set(takes) and all(len(o) == 1 for o in owners.values())

            await eventually(steady, 15, "every performer emitted by exactly one node")
            await asyncio.sleep(1.0)
            assert steady()
            before = {pid: next(iter(o)) for pid, o in _owners(peer, 0.5).items()}
            share = Counter(before.values())
            victim = max(share, key=share.__getitem__)
            moved = sorted(pid for pid, n in before.items() if n == victim)

            nodes[victim].signal(signal.SIGSTOP)
            t_stop = time.monotonic()
            await asyncio.sleep(FREEZE_S)
            nodes[victim].signal(signal.SIGCONT)
            t_cont = time.monotonic()
            during = _styled(peer, t_stop, t_cont)
            took, takers = {}, {}
            for pid in moved:
                others = [(t, n) for t, p, n in during if p == pid and n != victim]
                took[pid] = others[0][0] - t_stop if others else float("inf")
                takers[pid] = {n for _, n in others}

            def settled() -> bool:  # the resumed node yields what it held, then takes its share again
                owners = _owners(peer, 1.0)
                return (set(owners) == set(takes) and all(len(o) == 1 for o in owners.values())
                        and {pid for pid, o in owners.items() if victim in o} == set(moved))

            await eventually(settled, 15, "every performer on one node again, the resumed node's share back")
            await asyncio.sleep(1.0)
            stop.set()
            await asyncio.wait_for(streaming, 5)
            await asyncio.sleep(1.0)
            after = _styled(peer, t_cont)
            overlap = _overlap(after)
            print(f"\nfrozen node {victim} ({len(moved)} performers: {moved}); taken over after "
                  + ", ".join(f"{p} {t:.2f} s" for p, t in sorted(took.items()))
                  + "; after it resumed, two nodes at once for " + ", ".join(f"{p} {t:.2f} s"
                                                                          for p, t in sorted(overlap.items())))
            assert max(took.values()) <= MOVE_LIMIT_S * FACTOR, took
            assert all(len(t) == 1 for t in takers.values()), takers  # each moved to one other node
            assert max(overlap.values()) <= OVERLAP_LIMIT_S, overlap
            out = nodes[victim].output
            assert "stalled" in out or "membership lapsed" in out, out[-3000:]
        finally:
            stop.set()
            if streaming is not None:
                streaming.cancel()
            for n in nodes.values():
                n.signal(signal.SIGCONT)
            times = {name: n.terminate() for name, n in nodes.items()}
            peer.stop()
            for name, n in nodes.items():
                n.close()
                assert "Traceback" not in n.output, (name, n.output[-4000:])
            assert all(t < 5 for t in times.values()), times
            print(" statuses:", json.dumps({name: n.proc.returncode for name, n in nodes.items()}))
