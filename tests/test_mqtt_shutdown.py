"""SIGTERM ends ``stream-filter run --mqtt`` within 2 s whatever the link is doing: overloaded by a flood of
raw frames, with the broker killed, or with the broker stopped (SIGSTOP: TCP accepts, nothing answers).
The CLI as a subprocess, a private Mosquitto, real signals; several trials each."""

from __future__ import annotations

import asyncio
import json
import signal
from collections.abc import Iterator

import pytest
from brokers import Broker
from test_mqtt import FACTOR, RUN, CliNode, Flooder, Peer, eventually

from protocols.pose.codec import encode_hello
from stream_filter.app.replay import prepare

pytestmark = pytest.mark.timeout(180)
PIDS = [f"f{i:02d}" for i in range(24)]
LIMIT_S = 2.0  # the requirement: SIGTERM to exit, under any load
TRIALS = 5


def node_overloaded(node: CliNode) -> bool:
    """The node says so itself: its inbound queue overflowed (the broker had more for it than it took)."""
    return "the relay is overloaded" in node.output


@pytest.fixture(scope="module")
def take() -> object:
    return prepare(RUN)


@pytest.fixture
def broker() -> Iterator[Broker]:
    with Broker() as b:
        yield b


def _announce(peer: Peer, frames: object, fps: float) -> None:
    for pid in PIDS:
        peer.publish(f"stream-filter/{pid}/skeleton", encode_hello(pid, frames.layout.skeleton, fps),  # type: ignore[attr-defined]
                     retain=True, qos=1)


async def _streaming_node(broker: Broker, peer: Peer, name: str) -> CliNode:
    """A node that owns every performer (alone on the broker), relaying with an empty chain."""
    node = CliNode(broker.port, name, "--set", "chain=[]", "--set", "mqtt.settle_s=0", preset="neutral")
    try:
        await eventually(lambda: node.started, 30, "the startup line")

        def owns_all() -> bool:
            st = [json.loads(p) for _, p, _, _ in peer.on(f"/nodes/{name}/status")]
            return bool(st) and st[-1]["state"] == "online" and set(st[-1]["performers"]) == set(PIDS)

        await eventually(owns_all, 20, "the node to own every performer")
    except BaseException:
        node.close()
        raise
    return node


def _check_exit(node: CliNode, took: float, what: str) -> None:
    out = node.output
    assert node.proc.returncode == 0, (what, node.proc.returncode, out[-3000:])
    assert took < LIMIT_S * FACTOR, f"{what}: SIGTERM took {took:.2f} s to exit\n{out[-3000:]}"
    assert "stream-filter: stopped" in out and "Traceback" not in out, out[out.find("Traceback") - 1500:][:6000]


async def test_sigterm_exits_within_2_s_under_an_overloaded_link(broker: Broker, take: object) -> None:
    frames, _, fps = take  # type: ignore[misc]
    peer = Peer(broker.port, "stream-filter/nodes/#").start()
    _announce(peer, frames, fps)
    trials: list[tuple[CliNode, float, str]] = []
    try:
        for trial in range(TRIALS):
            node = await _streaming_node(broker, peer, f"over{trial}")
            flood = Flooder(broker.port, PIDS, frames).start()
            try:
                await eventually(lambda: node_overloaded(node), 20, "the node to be overloaded")  # noqa: B023
                took = node.terminate()
            finally:
                flood.stop()
                node.close()
            trials.append((node, took, f"trial {trial}, {flood.sent} frames flooded"))
    finally:
        peer.stop()
        print(f"\nSIGTERM to exit, overloaded link: {', '.join(f'{t:.2f}' for _, t, _ in trials)} s")
    for node, took, what in trials:
        _check_exit(node, took, what)


@pytest.mark.parametrize("after", [0.1, 1.0, 3.0])
async def test_sigterm_exits_within_2_s_with_the_broker_killed(broker: Broker, take: object, after: float) -> None:
    frames, _, fps = take  # type: ignore[misc]
    peer = Peer(broker.port, "stream-filter/nodes/#").start()
    _announce(peer, frames, fps)
    node = await _streaming_node(broker, peer, "killed")
    flood = Flooder(broker.port, PIDS, frames).start()
    try:
        await eventually(lambda: node_overloaded(node), 20, "the node to be overloaded")
        peer.stop()
        broker.stop()  # SIGKILL: the connection drops, reconnection is refused
        await asyncio.sleep(after)
        took = node.terminate()
    finally:
        flood.stop()
        node.close()
    print(f"\nSIGTERM to exit, {after:g} s after the broker was killed: {took:.2f} s")
    _check_exit(node, took, f"broker killed {after:g} s before")


@pytest.mark.parametrize("after", [0.3, 2.0, 9.0])
async def test_sigterm_exits_within_2_s_with_the_broker_stopped(broker: Broker, take: object, after: float) -> None:
    """SIGSTOP: the broker's socket buffers fill, nothing is acknowledged, keepalives go unanswered (after
    9 s the client has given the connection up and is reconnecting to a broker that accepts TCP but never
    answers CONNECT)."""
    frames, _, fps = take  # type: ignore[misc]
    peer = Peer(broker.port, "stream-filter/nodes/#").start()
    _announce(peer, frames, fps)
    node = await _streaming_node(broker, peer, "stopped")
    flood = Flooder(broker.port, PIDS, frames).start()
    assert broker.proc is not None
    try:
        await eventually(lambda: node_overloaded(node), 20, "the node to be overloaded")
        broker.proc.send_signal(signal.SIGSTOP)
        await asyncio.sleep(after)
        took = node.terminate()
    finally:
        broker.proc.send_signal(signal.SIGCONT)
        flood.stop()
        node.close()
        peer.stop()
    print(f"\nSIGTERM to exit, {after:g} s after the broker was stopped: {took:.2f} s")
    _check_exit(node, took, f"broker stopped {after:g} s before")
