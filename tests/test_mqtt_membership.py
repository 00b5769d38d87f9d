"""Membership cannot be forged for free: retained "online" statuses of nodes that do not exist grant
nothing (before or after a restart), a forged "offline" without the node's session ends nothing, a
retained heartbeat proves nothing, and a spray of node ids is bounded. Real Mosquitto, real in-process
services, an independent paho client as the attacker."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any

import pytest
from brokers import Broker
from netutil import running_service
from test_mqtt import RUN, Peer, _mqtt, _publish_take, eventually

from protocols.pose.codec import encode_hello
from stream_filter.app.replay import prepare

pytestmark = pytest.mark.timeout(120)
PIDS = [f"p{i}" for i in range(8)]


def status_payload(node: str, state: str) -> bytes:  # what an attacker writes (docs/MQTT.md), by hand
    return json.dumps({"v": 1, "node": node, "state": state, "performers": []}).encode()


def heartbeat_payload(node: str, session: str, seq: int, t: float) -> bytes:
    return json.dumps({"v": 1, "node": node, "session": session, "seq": seq, "t": t, "candidate": True}).encode()


def _skeletons(peer: Peer, frames: Any, fps: float) -> None:
    for pid in PIDS:
        peer.publish(f"stream-filter/{pid}/skeleton", encode_hello(pid, frames.layout.skeleton, fps),
                     retain=True, qos=1)


async def _relayed(peer: Peer, frames: Any, fps: float, first: int) -> set[str]:
    """Stream every performer for half a second; the performers whose styled frames came back."""
    mark = len(peer.messages)
    start = time.monotonic()
    await asyncio.gather(*(_publish_take(peer, pid, frames, fps, first=first, count=60, start=start) for pid in PIDS))
    await asyncio.sleep(0.5)
    return {t.split("/")[1] for t, *_ in peer.messages[mark:] if t.endswith("/styled")}


def _owned(*svcs: Any) -> list[set[str]]:
    return [set(s.mqtt.owned) for s in svcs]


async def test_retained_phantom_statuses_win_nothing_even_after_a_restart(caplog: pytest.LogCaptureFixture) -> None:
    frames, _, fps = prepare(RUN)
    caplog.set_level(logging.WARNING)
    with Broker() as broker:
        attacker = Peer(broker.port, "nothing/#").start()
        for i in range(50):  # 50 nodes that do not exist say they are online, retained
            attacker.publish(f"stream-filter/nodes/ghost{i}/status", status_payload(f"ghost{i}", "online"),
                             retain=True, qos=1)
        peer = Peer(broker.port).start()
        _skeletons(peer, frames, fps)
        try:
            for restart in range(2):  # retained, the phantoms outlive a restart of the service
                async with running_service("neutral", sets=("chain=[]",), http=False,
                                           extra=_mqtt(broker.port, "n1")) as svc:
                    await eventually(lambda: _owned(svc)[0] == set(PIDS), 10,
                                     "n1 to own every performer despite 50 phantom nodes")
                    assert svc.mqtt is not None and svc.mqtt.online_nodes() == {"n1"}
                    got = await _relayed(peer, frames, fps, first=restart * 100)
                    assert got == set(PIDS), f"restart {restart}: relayed {len(got)} of {len(PIDS)}"
                    await eventually(lambda: "send no heartbeat" in caplog.text, 5, "the phantoms logged")
                    assert len(svc.mqtt.members.nodes) <= 50
        finally:
            attacker.stop()
            peer.stop()
    lines = [r.getMessage() for r in caplog.records if "send no heartbeat" in r.getMessage()]
    assert lines and "50 node(s)" in lines[0], lines  # one line for all of them, not fifty


async def test_forged_offline_and_retained_heartbeats_change_no_ownership(caplog: pytest.LogCaptureFixture) -> None:
    frames, _, fps = prepare(RUN)
    caplog.set_level(logging.WARNING)
    with Broker() as broker:
        attacker = Peer(broker.port, "nothing/#").start()
        peer = Peer(broker.port).start()
        _skeletons(peer, frames, fps)
        try:
            async with running_service("neutral", sets=("chain=[]",), http=False,
                                       extra=_mqtt(broker.port, "n1")) as s1, \
                    running_service("neutral", sets=("chain=[]",), http=False,
                                    extra=_mqtt(broker.port, "n2")) as s2:

                def split() -> bool:
                    a, b = _owned(s1, s2)
                    return a | b == set(PIDS) and not a & b and bool(a) and bool(b)

                await eventually(split, 10, "the performers shared by n1 and n2")
                before = _owned(s1, s2)
                # "n1 is offline" without n1's session, and a retained heartbeat of a node that does not exist
                attacker.publish("stream-filter/nodes/n1/status", status_payload("n1", "offline"), retain=True, qos=1)
                attacker.publish("stream-filter/nodes/ghost/heartbeat", heartbeat_payload("ghost", "x.1", 1, 0.0),
                                 retain=True, qos=1)
                await asyncio.sleep(1.0)
                assert _owned(s1, s2) == before
                assert s2.mqtt is not None and s2.mqtt.online_nodes() == {"n1", "n2"}
                await eventually(lambda: "stale offline" in caplog.text and "retained heartbeat" in caplog.text, 5,
                                 "the forgeries noticed")
                got = await _relayed(peer, frames, fps, first=0)
                assert got == set(PIDS)
                # n1 stops cleanly: its own "offline" names its session, and n2 takes everything at once
                t0 = time.monotonic()
                await s1.mqtt.goodbye()  # type: ignore[union-attr]
                await eventually(lambda: _owned(s2)[0] == set(PIDS), 5, "n2 to take n1's performers")
                print(f"\nclean stop of n1: n2 owned everything after {time.monotonic() - t0:.2f} s")
        finally:
            attacker.stop()
            peer.stop()


async def test_a_spray_of_node_ids_is_bounded(caplog: pytest.LogCaptureFixture) -> None:
    frames, _, fps = prepare(RUN)
    caplog.set_level(logging.WARNING)
    with Broker() as broker:
        attacker = Peer(broker.port, "nothing/#").start()
        peer = Peer(broker.port).start()
        _skeletons(peer, frames, fps)
        try:
            async with running_service("neutral", sets=("chain=[]",), http=False,
                                       extra=_mqtt(broker.port, "n1", max_nodes=32)) as svc:
                assert svc.mqtt is not None
                await eventually(lambda: _owned(svc)[0] == set(PIDS), 10, "n1 to own every performer")
                peak = 0
                for i in range(2000):  # heartbeats and retained statuses of 2000 different ids
                    attacker.publish(f"stream-filter/nodes/s{i}/heartbeat", heartbeat_payload(f"s{i}", "x.1", 1, 0.0))
                    attacker.publish(f"stream-filter/nodes/r{i}/status", status_payload(f"r{i}", "online"), retain=True)
                    if i % 100 == 0:
                        peak = max(peak, len(svc.mqtt.members.nodes))
                        await asyncio.sleep(0.01)
                await eventually(lambda: "node table full" in caplog.text, 5, "the full table logged")
                peak = max(peak, len(svc.mqtt.members.nodes))
                assert peak <= 32, peak
                # the sprayed heartbeats were real for node_timeout_s; then n1 owns everything again
                await eventually(lambda: _owned(svc)[0] == set(PIDS), 10, "n1 to own every performer again")
                assert len(svc.mqtt.members.nodes) <= 32
                assert svc.mqtt.online_nodes() == {"n1"}
                assert await _relayed(peer, frames, fps, first=0) == set(PIDS)
                stats: dict[str, Any] = svc.mqtt.describe()
                print(f"\nafter 4000 sprayed ids: {stats['nodes_known']} nodes known, peak {peak}; "
                      f"{json.dumps({k: stats[k] for k in ('nodes_online', 'owned')})}")
        finally:
            attacker.stop()
            peer.stop()
