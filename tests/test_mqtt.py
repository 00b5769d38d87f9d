"""MQTT against a real Mosquitto (a private broker per test): relay, retained topics, live config,
broker restart, and scale-out with failover across instances."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho
import pytest
from brokers import Broker
from conftest import CLIP_FILES, MOCAP
from netutil import EPHEMERAL, TIMEOUT_FACTOR, eventually, running_service

from protocols.pose.codec import decode_message, encode_frame_binary, encode_hello
from stream_filter.app.replay import prepare
from stream_filter.config import load_config
from stream_filter.offline.apply import apply_frames

pytestmark = pytest.mark.timeout(120)
RUN = str(MOCAP / "cmu_09_01_run.bvh")
EXE = str(Path(sys.executable).parent / "stream-filter")
#: every wait in these tests scales by this (a loaded CI machine: STREAM_FILTER_TIMEOUT_FACTOR=3)
FACTOR = TIMEOUT_FACTOR


class Peer:
    """An independent MQTT client (paho), recording everything under the prefix."""

    def __init__(self, port: int, topic: str = "stream-filter/#") -> None:
        self.messages: list[tuple[str, bytes, bool, dict[str, str]]] = []
        self.times: list[float] = []  # when each message arrived (time.monotonic)
        self.c = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
        self.c.on_message = self._on
        self.port = port
        self.topic = topic

    def _on(self, c: Any, u: Any, m: Any) -> None:
        props = dict(getattr(m.properties, "UserProperty", []) or [])
        self.times.append(time.monotonic())
        self.messages.append((m.topic, bytes(m.payload), bool(m.retain), props))

    def start(self) -> Peer:
        self.c.connect("127.0.0.1", self.port)
        self.c.subscribe(self.topic, qos=1)
        self.c.loop_start()
        return self

    def publish(self, topic: str, payload: bytes, retain: bool = False, qos: int = 0) -> None:
        self.c.publish(topic, payload, qos=qos, retain=retain)

    def on(self, suffix: str) -> list[tuple[str, bytes, bool, dict[str, str]]]:
        return [m for m in self.messages if m[0].endswith(suffix)]

    def stop(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


def _mqtt(port: int, node: str = "n1", **kw: Any) -> dict[str, Any]:
    return {"mqtt": {"broker": f"127.0.0.1:{port}", "node_id": node, "settle_s": 0.1, **kw}}





class CliNode:
    """``stream-filter run --mqtt`` as a subprocess (real signals: SIGTERM, SIGSTOP, SIGKILL), its output
    read by a thread so that a chatty log never blocks it on a full pipe."""

    def __init__(self, port: int, node: str, *args: str, preset: str = "subtle") -> None:
        self.node = node
        self.proc = subprocess.Popen(
            [EXE, "run", "--preset", preset, "--mqtt", f"127.0.0.1:{port}", "--http", "off", *EPHEMERAL,
             "--set", f"mqtt.node_id='{node}'", "--set", "vmc.targets=[]", *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    @property
    def started(self) -> bool:
        return any(line.startswith("stream-filter: ") and " mqtt " in line for line in self.lines)

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def terminate(self, timeout: float = 10.0) -> float:
        """SIGTERM, then wait; the seconds it took to exit (``inf`` if it had to be killed)."""
        t0 = time.monotonic()
        self.signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            return float("inf")
        finally:
            self._reader.join(5)
        return time.monotonic() - t0

    def close(self) -> None:
        if self.proc.poll() is None:
            self.signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(5)
        self._reader.join(5)


def _mqtt_string(s: str | bytes) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return struct.pack(">H", len(b)) + b


def _mqtt_packet(kind: int, body: bytes) -> bytes:
    n, length = len(body), b""
    while True:  # the remaining length, 7 bits a byte (MQTT 3.1.1 §2.2.3)
        n, digit = divmod(n, 128)
        length += bytes([digit | (128 if n else 0)])
        if not n:
            return bytes([kind]) + length + body


class Flooder:
    """Raw frames for many performers as fast as the broker takes them: a thread writing MQTT 3.1.1 QoS 0
    PUBLISH packets straight onto a TCP socket (written here, not through any client library), each frame
    with its own increasing ``seq`` and time (patched into the binary frame's header, WEBSOCKET.md)."""

    def __init__(self, port: int, pids: list[str], frames: Any, rate: float = 20_000.0, batch: int = 8) -> None:
        self.port, self.pids, self.batch, self.rate = port, pids, batch, rate  # rate: frames/s, all performers
        self.templates = {pid: [bytearray(encode_frame_binary(pid, 0, frames.frame(i))) for i in range(64)]
                          for pid in pids}
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.sock: socket.socket | None = None

    def start(self) -> Flooder:
        self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=5)
        connect = _mqtt_string("MQTT") + bytes([4, 0x02]) + struct.pack(">H", 60) + _mqtt_string(f"flood-{self.port}")
        self.sock.sendall(_mqtt_packet(0x10, connect))
        assert self.sock.recv(4)[:1] == b"\x20"  # CONNACK
        self.sock.settimeout(0.5)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self.sock is not None
        seq = 0
        topics = {pid: _mqtt_string(f"stream-filter/{pid}/raw") for pid in self.pids}
        t0 = time.monotonic()
        while not self._stop.is_set():
            ahead = t0 + self.sent / self.rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            out = []
            for k in range(self.batch):
                for pid in self.pids:
                    buf = self.templates[pid][(seq + k) % 64]
                    struct.pack_into("<Id", buf, 8, seq + k, (seq + k) / 120.0)
                    out.append(_mqtt_packet(0x30, topics[pid] + bytes(buf)))
            seq += self.batch
            data = b"".join(out)
            while data and not self._stop.is_set():
                try:
                    n = self.sock.send(data)
                except TimeoutError:
                    continue  # the broker is not reading (stopped): try again, or stop
                except OSError:
                    return  # the broker is gone
                data = data[n:]
            self.sent += len(out)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        if self.sock is not None:
            self.sock.close()


async def _publish_take(peer: Peer, pid: str, frames: Any, fps: float, first: int = 0, count: int | None = None,
                        start: float | None = None) -> None:
    t0 = time.monotonic() if start is None else start
    end = len(frames) if count is None else min(len(frames), first + count)
    for i in range(first, end):
        peer.publish(f"stream-filter/{pid}/raw", encode_frame_binary(pid, i, frames.frame(i)))
        await asyncio.sleep(max(0.0, t0 + (i - first + 1) / fps - time.monotonic()))


async def test_raw_frames_come_back_styled_equal_to_offline_with_retained_topics() -> None:
    frames, _, fps = prepare(RUN)
    with Broker() as broker:
        peer = Peer(broker.port).start()
        try:
            async with running_service("cartoony", extra=_mqtt(broker.port)) as svc:
                await eventually(lambda: peer.on("/nodes/n1/status"), 5, "the node status")
                peer.publish("stream-filter/alice/skeleton", encode_hello("alice", frames.layout.skeleton, fps),
                             retain=True, qos=1)
                await eventually(lambda: "alice" in svc.mqtt.owned, 5, "ownership")  # type: ignore[union-attr]
                await _publish_take(peer, "alice", frames, fps)
                await eventually(lambda: len(peer.on("/alice/styled")) >= len(frames), 10, "every styled frame")
            styled = [decode_message(p) for _, p, _, props in peer.on("/alice/styled")]
            assert [m.seq for m in styled] == list(range(len(frames)))  # type: ignore[union-attr]
            assert all(props.get("node") == "n1" for *_, props in peer.on("/alice/styled"))
            offline = apply_frames(frames, load_config(preset="cartoony").chain, fps).frames
            got = np.array([m.rot for m in styled], dtype=np.float32)  # type: ignore[union-attr]
            assert np.max(np.abs(got - offline.rot.astype(np.float32))) <= 2 * np.finfo(np.float32).eps
            status = json.loads(peer.on("/nodes/n1/status")[0][1])
            assert status["state"] == "online" and status["performers"] in ([], ["alice"])
        finally:
            peer.stop()
        # a late subscriber sees the retained skeleton and the node's last word
        late = Peer(broker.port).start()
        await asyncio.sleep(0.5)
        late.stop()
        skel = late.on("/alice/skeleton")
        assert skel and skel[0][2] and decode_message(skel[0][1]).performer == "alice"  # type: ignore[union-attr]
        last_word = late.on("/nodes/n1/status")[-1]
        assert last_word[2] and json.loads(last_word[1])["state"] == "offline"  # retained, said on a clean stop


async def test_service_performers_are_published_with_their_skeleton() -> None:
    with Broker() as broker:
        peer = Peer(broker.port).start()
        try:
            async with running_service("neutral", extra=_mqtt(broker.port, format="json")) as svc:
                from stream_filter.app.service import SyntheticSource

                task = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, time.monotonic))
                await eventually(lambda: len(peer.on("/synthetic/styled")) >= 30, 10, "styled frames")
                task.cancel()
            hello = json.loads(peer.on("/synthetic/skeleton")[0][1])
            assert hello["type"] == "hello" and len(hello["skeleton"]["joints"]) == 55
            frame = json.loads(peer.on("/synthetic/styled")[-1][1])
            assert frame["type"] == "frame" and len(frame["rot"]) == 55
        finally:
            peer.stop()


async def test_retained_config_changes_a_parameter_live_and_rejects_invalid_ones() -> None:
    frames, _, fps = prepare(RUN)
    with Broker() as broker:
        peer = Peer(broker.port).start()
        try:
            async with running_service("cartoony", extra=_mqtt(broker.port)) as svc:
                peer.publish("stream-filter/alice/skeleton", encode_hello("alice", frames.layout.skeleton, fps),
                             retain=True, qos=1)
                await eventually(lambda: "alice" in svc.mqtt.owned, 5, "ownership")  # type: ignore[union-attr]
                await _publish_take(peer, "alice", frames, fps, count=60)
                peer.publish("stream-filter/alice/config", json.dumps({"exaggerate": {"amount": 2.0}}).encode(),
                             retain=True, qos=1)
                await eventually(lambda: peer.on("/alice/config/status"), 5, "the config answer")
                ok = json.loads(peer.on("/alice/config/status")[-1][1])
                assert ok["ok"] and ok["applied"] == {"exaggerate": {"amount": 2.0}}
                p = svc.hub.performers["alice"]
                assert p.pipeline is not None and p.pipeline.filter("exaggerate").params["amount"] == 2.0
                n = len(peer.on("/alice/config/status"))
                peer.publish("stream-filter/alice/config", json.dumps({"exaggerate": {"amount": 99}}).encode(),
                             retain=True, qos=1)
                await eventually(lambda: len(peer.on("/alice/config/status")) > n, 5, "the rejection")
                bad = json.loads(peer.on("/alice/config/status")[-1][1])
                assert not bad["ok"] and "exaggerate.amount = 99" in bad["reason"] and "[0, 5]" in bad["reason"]
                assert p.pipeline.filter("exaggerate").params["amount"] == 2.0  # unchanged
                peer.publish("stream-filter/alice/config", b"{oops", retain=True, qos=1)
                await eventually(lambda: len(peer.on("/alice/config/status")) > n + 1, 5, "the JSON rejection")
                assert "not JSON" in json.loads(peer.on("/alice/config/status")[-1][1])["reason"]
        finally:
            peer.stop()


async def test_only_a_retained_empty_skeleton_retires_a_performer(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 21.1: an empty message on the skeleton topic that is not retained clears nothing on the broker,
    so it must not stop a performer whose frames still arrive; a retained one (what clears the broker's
    copy) retires it."""
    frames, _, fps = prepare(RUN)
    with Broker() as broker:
        peer = Peer(broker.port).start()
        try:
            with caplog.at_level(logging.WARNING):
                async with running_service("neutral", extra=_mqtt(broker.port)) as svc:
                    mqtt = svc.mqtt
                    assert mqtt is not None
                    peer.publish("stream-filter/alice/skeleton", encode_hello("alice", frames.layout.skeleton, fps),
                                 retain=True, qos=1)
                    await eventually(lambda: "alice" in mqtt.owned, 5, "ownership")
                    await _publish_take(peer, "alice", frames, fps, count=30)
                    await eventually(lambda: len(peer.on("/alice/styled")) >= 30, 10, "the first 30 styled frames")
                    # any capture client may: the frames after it come on the same connection, so in order
                    peer.publish("stream-filter/alice/skeleton", b"", retain=False, qos=1)
                    await _publish_take(peer, "alice", frames, fps, first=30, count=90)
                    await eventually(lambda: len(peer.on("/alice/styled")) >= 120, 10 * FACTOR,
                                     "every frame after the non-retained empty message styled")
                    seqs = [decode_message(p).seq for _, p, _, _ in peer.on("/alice/styled")]  # type: ignore[union-attr]
                    assert seqs == list(range(120))
                    assert "alice" in mqtt.owned and "alice" in mqtt.inputs.hellos
                    assert mqtt.describe().get("skeleton_ignored") == 1
                    peer.publish("stream-filter/alice/skeleton", b"", retain=True, qos=1)  # the source retires it
                    await eventually(lambda: "alice" not in mqtt.inputs.hellos and "alice" not in mqtt.owned, 5,
                                     "a retained empty skeleton retires the performer")
            lines = [r.getMessage() for r in caplog.records if "empty skeleton not retained" in r.getMessage()]
            assert len(lines) == 1 and "stream-filter/alice/skeleton" in lines[0], lines
        finally:
            peer.stop()


async def test_a_viewer_cannot_knock_a_node_off_with_the_client_ids_it_could_guess() -> None:
    """Issue 21.4: frames name their node, so client ids made from the node id alone let any client
    (an engine with read-only rights) take them over — the broker drops the older connection. The ids
    carry a random part, new at every start."""
    from stream_filter.app.bridges.mqtt.bridge import client_id

    assert client_id("n1") != client_id("n1") and client_id("n1").startswith("stream-filter-n1-")
    with Broker() as broker:
        async with running_service("neutral", extra=_mqtt(broker.port)) as svc:
            mqtt = svc.mqtt
            assert mqtt is not None
            await eventually(lambda: mqtt.link.connected and mqtt.control.connected, 5, "both connections")
            assert "n1" not in mqtt.client_id.removeprefix("stream-filter-n1")  # the rest is random
            for _ in range(5):  # the ids a viewer could guess from "node": "n1"
                for guess in ("stream-filter-n1", "stream-filter-n1.nodes"):
                    c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=guess, protocol=paho.MQTTv5)
                    c.connect("127.0.0.1", broker.port)
                    c.loop_start()
                    await asyncio.sleep(0.1)
                    c.loop_stop()
                    c.disconnect()
            await asyncio.sleep(0.3)
            assert mqtt.link.stats.disconnects == 0 and mqtt.control.stats.disconnects == 0
            assert mqtt.link.connected and mqtt.control.connected


async def test_a_broker_at_max_connections_is_named_in_healthz_and_the_log(
        caplog: pytest.LogCaptureFixture) -> None:
    """Issue 21.5: a broker at its connection limit refused one of the node's two connections; the log
    said only "Operation timed out" and /healthz answered 200 while another input streamed. Now /healthz
    says 503 whatever streams, with the link's state, the broker and the last error, and the log names the
    broker and what it did."""
    import urllib.error
    import urllib.request

    from stream_filter.app.service import SyntheticSource

    with Broker() as broker:
        broker.stop()
        broker.conf.write_text(broker.conf.read_text() + "max_connections 1\n")
        broker.start()
        hogs = []
        for i in range(3):  # fill the broker up, whatever its count allows (2.0.11 admits one more than set)
            c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"hog{i}", protocol=paho.MQTTv5)
            c.connect("127.0.0.1", broker.port)
            c.loop_start()
            hogs.append(c)
        await eventually(lambda: sum(c.is_connected() for c in hogs) >= 1, 5, "the broker full")
        for c in hogs[1:]:  # leave exactly the room the broker gave: one of the node's connections may fit
            if not c.is_connected():
                c.loop_stop()
        try:
            with caplog.at_level(logging.WARNING):
                async with running_service("neutral", extra=_mqtt(broker.port)) as svc:
                    task = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, time.monotonic))
                    mqtt = svc.mqtt
                    assert mqtt is not None
                    await eventually(lambda: any(p.state.value == "streaming" for p in svc.hub.performers.values()),
                                     10, "another input streaming")
                    links = (mqtt.link, mqtt.control)
                    await eventually(lambda: sum(ln.stats.connect_failures for ln in links) >= 2, 10,
                                     "refused connections")
                    host, port = svc.endpoints["http"]

                    def get() -> tuple[int, dict[str, Any]]:
                        try:
                            with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=5) as r:
                                return r.status, json.loads(r.read())
                        except urllib.error.HTTPError as e:
                            return e.code, json.loads(e.read())

                    status, body = await asyncio.to_thread(get)
                    task.cancel()
            assert status == 503, body
            link = body["mqtt"]
            assert link["state"] in ("offline", "partial") and link["broker"] == f"127.0.0.1:{broker.port}"
            assert "max_connections" in link["last_error"], link
            assert any(f"127.0.0.1:{broker.port} is not connected" in r for r in body["reasons"]), body["reasons"]
            lines = [r.getMessage() for r in caplog.records if "cannot connect" in r.getMessage()]
            assert lines and f"127.0.0.1:{broker.port}" in lines[0] and "max_connections" in lines[0], lines
        finally:
            for c in hogs:
                c.loop_stop()
                c.disconnect()


async def test_broker_restart_reconnects_and_resumes() -> None:
    frames, _, fps = prepare(str(MOCAP / "cmu_02_04_jump_balance.bvh"))
    with Broker() as broker:
        async with running_service("neutral", sets=("chain=[]",), extra=_mqtt(broker.port)) as svc:
            assert svc.mqtt is not None
            peer = Peer(broker.port).start()
            peer.publish("stream-filter/bob/skeleton", encode_hello("bob", frames.layout.skeleton, fps),
                         retain=True, qos=1)
            await eventually(lambda: "bob" in svc.mqtt.owned, 5, "ownership")  # type: ignore[union-attr]
            await _publish_take(peer, "bob", frames, fps, count=120)
            out_before = svc.hub.performers["bob"].counters.frames_out
            peer.stop()
            broker.stop()  # killed mid-stream
            await eventually(lambda: not svc.mqtt.link.connected, 5, "the outage to be noticed")  # type: ignore[union-attr]
            assert svc.health()["mqtt"]["state"] == "offline"
            await asyncio.sleep(1.0)  # the service carries on without it (frames for MQTT are dropped)
            broker.start()
            # both connections (frames and membership) come back, each on its own: online once both have
            await eventually(lambda: svc.health()["mqtt"]["state"] == "online", 8, "reconnection of both links")
            peer = Peer(broker.port).start()
            await eventually(lambda: peer.on("/nodes/n1/status"), 5, "the status again")
            assert json.loads(peer.on("/nodes/n1/status")[-1][1])["state"] == "online"
            # the retained skeleton died with the broker (no persistence): announce again, stream again
            peer.publish("stream-filter/bob/skeleton", encode_hello("bob", frames.layout.skeleton, fps),
                         retain=True, qos=1)
            await asyncio.sleep(0.5)
            await _publish_take(peer, "bob", frames, fps, first=120, count=120)
            def resumed() -> bool:
                return svc.hub.performers["bob"].counters.frames_out > out_before + 100

            await eventually(resumed, 5, "resumed output")
            assert svc.mqtt.link.stats.disconnects >= 1  # type: ignore[union-attr]
            peer.stop()


async def test_output_resumes_after_the_broker_stalls_for_longer_than_a_publish_may_wait() -> None:
    """The broker stopped (SIGSTOP) for 6.5 s — longer than a publish waits, shorter than the keep-alive
    gives up — then resumed: styled output resumes (the writer must not die of a publish timeout)."""
    frames, _, fps = prepare(RUN)
    with Broker() as broker:
        peer = Peer(broker.port).start()
        try:
            async with running_service("neutral", sets=("chain=[]",), extra=_mqtt(broker.port)) as svc:
                assert svc.mqtt is not None and broker.proc is not None
                peer.publish("stream-filter/bob/skeleton", encode_hello("bob", frames.layout.skeleton, fps),
                             retain=True, qos=1)
                await eventually(lambda: "bob" in svc.mqtt.owned, 10, "ownership")  # type: ignore[union-attr]
                await _publish_take(peer, "bob", frames, fps, count=120)
                broker.proc.send_signal(signal.SIGSTOP)
                try:
                    for k in range(65):  # styled frames keep coming (another source), enough to fill the socket
                        for j in range(200):
                            svc.hub.ingest("local", "test", frames.frame(j % len(frames)), time.monotonic(), fps=fps,
                                           seq=k * 200 + j)
                        await asyncio.sleep(0.1)
                finally:
                    broker.proc.send_signal(signal.SIGCONT)
                t_cont = time.monotonic()
                mark = len(peer.messages)

                async def stream() -> None:  # the take again, numbered on
                    for i in range(120, 1320):
                        frame = frames.frame(i % len(frames))
                        peer.publish("stream-filter/bob/raw", encode_frame_binary("bob", i, frame))
                        await asyncio.sleep(1 / fps)

                resumed = asyncio.create_task(stream())
                await eventually(lambda: any(t.endswith("/bob/styled") for t, *_ in peer.messages[mark:]), 10,
                                 "styled output after the stall")
                print(f"\nbroker stalled 6.5 s: styled output again {time.monotonic() - t_cont:.2f} s after it "
                      f"resumed; {svc.mqtt.link.stats.connects} connection(s)")
                resumed.cancel()
        finally:
            peer.stop()


def _start_node(port: int, node: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [EXE, "run", "--preset", "subtle", "--mqtt", f"127.0.0.1:{port}", "--http", "off", "--vmc-in", "127.0.0.1:0",
         "--set", f"mqtt.node_id='{node}'", "--set", "mqtt.settle_s=0.2", "--set", "vmc.targets=[]",
         "--set", "control.osc_listen=127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


async def test_scale_out_three_instances_eight_performers_and_failover() -> None:
    """Each performer's styled stream comes from exactly one instance, complete and in order; kill one
    instance and its performers resume on the others within 5 s."""
    takes = {f"p{i}": prepare(str(path)) for i, path in enumerate(CLIP_FILES[:8])}
    with Broker() as broker:
        peer = Peer(broker.port).start()
        nodes = {n: _start_node(broker.port, n) for n in ("a", "b", "c")}
        try:
            await eventually(lambda: {json.loads(p)["node"] for t, p, *_ in peer.on("/status")
                                 if json.loads(p)["state"] == "online"} >= set(nodes), 20, "three nodes online")
            for pid, (frames, _, fps) in takes.items():
                peer.publish(f"stream-filter/{pid}/skeleton", encode_hello(pid, frames.layout.skeleton, fps),
                             retain=True, qos=1)
            def spread() -> bool:  # the nodes' latest statuses: every performer owned once, every node a share
                latest = {json.loads(p)["node"]: json.loads(p) for t, p, *_ in peer.on("/status")}
                shares = [st["performers"] for st in latest.values() if st["state"] == "online"]
                owned = [pid for share in shares for pid in share]
                return sorted(owned) == sorted(takes) and len(shares) == 3 and all(shares)

            await eventually(spread, 15, "every performer owned by one node, each node a share")
            start = time.monotonic()
            phase1 = 360  # 3 s at 120 Hz

            def styled_seqs() -> dict[str, list[int]]:
                out: dict[str, list[int]] = defaultdict(list)
                for topic, payload, _, _ in peer.on("/styled"):
                    out[topic.split("/")[1]].append(decode_message(payload).seq)  # type: ignore[union-attr]
                return out

            await asyncio.gather(*(_publish_take(peer, pid, f, fps, count=phase1, start=start)
                                   for pid, (f, _, fps) in takes.items()))
            # the look-ahead of the last frames drains once inputs pause (stale)
            def drained() -> bool:
                seqs = styled_seqs()
                return all(len(seqs[pid]) >= min(phase1, len(f)) for pid, (f, _, _) in takes.items())

            await eventually(drained, 10, "every styled frame of the first phase")
            owners: dict[str, set[str]] = defaultdict(set)
            seqs: dict[str, list[int]] = defaultdict(list)
            for topic, payload, _, props in peer.on("/styled"):
                pid = topic.split("/")[1]
                owners[pid].add(props["node"])
                seqs[pid].append(decode_message(payload).seq)  # type: ignore[union-attr]
            assert set(owners) == set(takes)
            assert all(len(o) == 1 for o in owners.values()), owners  # exactly one instance per performer
            for pid, (f, _, _) in takes.items():
                assert seqs[pid] == list(range(min(phase1, len(f)))), pid  # complete and in order
            counts = defaultdict(int)
            for o in owners.values():
                counts[next(iter(o))] += 1
            victim = max(counts, key=counts.__getitem__)
            moved = [pid for pid, o in owners.items() if victim in o and len(takes[pid][0]) > phase1 + 600]
            nodes[victim].send_signal(signal.SIGKILL)  # no goodbye: the broker sends its Last Will
            t_kill = time.monotonic()
            mark = len(peer.messages)
            start = time.monotonic()
            await asyncio.gather(*(_publish_take(peer, pid, f, fps, first=phase1, count=720, start=start)
                                   for pid, (f, _, fps) in takes.items() if len(f) > phase1))

            def resumed() -> bool:
                after = {m[0].split("/")[1] for m in peer.messages[mark:] if m[0].endswith("/styled")}
                return set(moved) <= after

            await eventually(resumed, 5, "every moved performer resumed")
            await asyncio.sleep(0.5)  # and its drain
            after = [m for m in peer.messages[mark:] if m[0].endswith("/styled")]
            lost = {}
            for pid in moved:
                got = [decode_message(p).seq for t, p, _, props in after if t.split("/")[1] == pid]  # type: ignore[union-attr]
                new_owner = {props["node"] for t, _, _, props in after if t.split("/")[1] == pid}
                assert got, f"{pid} never resumed"
                assert victim not in new_owner and len(new_owner) == 1
                assert got == sorted(got)  # in order on the new owner
                first_seq = got[0]
                resumed_after = (first_seq - phase1) / takes[pid][2]
                assert resumed_after < 5.0, (pid, resumed_after)
                lost[pid] = first_seq - phase1
            print(f"\nhandover: killed {victim}, {len(moved)} performers moved, frames lost per performer: {lost}, "
                  f"detected after {time.monotonic() - t_kill:.1f} s")
        finally:
            for p in nodes.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in nodes.values():
                try:
                    out, _ = p.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    out = ""
                assert "Traceback" not in (out or ""), out
            peer.stop()


async def test_a_real_inbound_overflow_is_counted_and_logged_once(monkeypatch: pytest.MonkeyPatch,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    """A relay that falls behind a real broker: aiomqtt's inbound queue fills and it warns once per dropped
    message; the link counts every drop and lets one line through (the filter below, on the real thing)."""

    import protocols.mqtt.adapter as adapter

    monkeypatch.setattr(adapter, "INBOUND_MAX", 32)  # a small queue, so a short flood overflows it
    with Broker() as broker:
        link = adapter.MqttLink("127.0.0.1", broker.port, "overflow-test", label="frames")
        await link.subscribe("flood/#")
        flooded = asyncio.Event()
        got = 0

        async def consume() -> None:
            nonlocal got
            async for _ in link.messages():
                got += 1
                if got == 1:
                    await flooded.wait()  # the relay is busy: nothing is taken off the queue meanwhile

        with caplog.at_level(logging.WARNING):
            task = asyncio.create_task(consume())
            await eventually(lambda: link.connected, 10, "the link up")
            peer = Peer(broker.port, "nothing/#").start()
            peer.publish("flood/x", b"first")
            await eventually(lambda: got == 1, 10, "the first message")
            for i in range(3000):
                peer.publish("flood/x", b"%d" % i)
            await eventually(lambda: link.stats.dropped_inbound >= 1000, 20, "the queue to overflow")
            flooded.set()
            link.stop()
            task.cancel()
            peer.stop()
            await asyncio.wait({task}, timeout=3)
    lines = [r.getMessage() for r in caplog.records if "inbound queue full" in r.getMessage()]
    assert link.stats.dropped_inbound >= 1000 and 1 <= len(lines) <= 2, (link.stats.dropped_inbound, lines)
    assert not [r for r in caplog.records if adapter.QUEUE_FULL in r.getMessage()]  # the raw warning never passes


def test_the_client_libraries_overload_warning_is_counted_not_flooded() -> None:
    """aiomqtt warns once per dropped message when its inbound queue is full; the link counts them and
    lets one line through per interval."""
    import logging

    from protocols.mqtt.adapter import QUEUE_FULL, LinkStats, _ClientLog

    now = [0.0]
    stats = LinkStats()
    flt = _ClientLog(stats, interval=5.0, clock=lambda: now[0])

    def rec(msg: str) -> logging.LogRecord:
        return logging.LogRecord("aiomqtt", logging.WARNING, __file__, 1, msg, None, None)

    passed = []
    for i in range(1000):
        now[0] = i * 0.01  # 1000 drops over 10 s
        r = rec(QUEUE_FULL + ". Discarding message.")
        if flt.filter(r):
            passed.append(r.getMessage())
    assert stats.dropped_inbound == 1000
    assert len(passed) == 2 and "inbound queue full" in passed[0] and "499 more" in passed[1]
    assert flt.filter(rec("some other warning"))  # everything else passes untouched
    # aiomqtt's traceback for an acknowledgement that came after its call timed out: one counted line
    late = logging.LogRecord("aiomqtt", logging.ERROR, __file__, 1, 'Unexpected message ID "%d" in on_unsubscribe',
                             (891,), (KeyError, KeyError(891), None))
    assert flt.filter(late) and late.exc_info is None and late.levelno == logging.WARNING
    assert "acknowledged a request after it had timed out (1 so far)" in late.getMessage()
    assert not flt.filter(logging.LogRecord("aiomqtt", logging.ERROR, __file__, 1, 'Unexpected message ID "2"',
                                            None, None))
    assert stats.late_acks == 2


def test_membership_is_fresh_heartbeats_bounded_and_ended_only_by_the_right_session() -> None:
    from stream_filter.membership import Membership

    m = Membership(timeout=2.0, max_nodes=3)
    assert m.status("ghost", "online", "", 0.0) == "" and m.online(0.0) == set()  # a status grants nothing
    assert m.claims(0.0) == {"ghost"}
    assert m.beat("a", "s.1", 0.0) is True and m.beat("a", "s.1", 0.5) is False
    assert m.beat("a", "s.1", 1.0, candidate=False) is True  # candidacy flipped: owners may change
    assert m.online(1.0) == {"a"} and m.online(1.0, candidates_only=True) == set()
    assert m.beat("a", "s.1", 1.5) is True and m.online(3.4) == {"a"} and m.online(3.5) == set()
    assert m.beat("a", "s.2", 4.0) is True
    assert m.status("a", "offline", "s.1", 4.1) == "mismatch" and m.online(4.1) == {"a"}  # an old Last Will
    assert m.status("a", "offline", "s.2", 4.2) == "left" and m.online(4.2) == set()
    assert m.beat("b", "x", 5.0) is True and m.beat("c", "x", 5.0) is True
    # full of live nodes: a new one is refused; once one is silent, the longest-silent gives way
    assert m.beat("d", "x", 5.1) is True and set(m.nodes) == {"b", "c", "d"}  # "ghost", then "a", gave way
    assert m.beat("e", "x", 5.2) is None and m.refused == 1 and len(m.nodes) == 3
    assert m.beat("e", "x", 7.15) is True and len(m.nodes) == 3
    m.forget(100.0, silent_for=60.0)
    assert m.nodes == {}


def test_heartbeat_payloads_round_trip_and_bad_ones_raise_decode_errors() -> None:
    from protocols.mqtt.codec import Topics, heartbeat_payload, parse_heartbeat, parse_status, status_payload
    from stream_filter.errors import DecodeError

    hb = parse_heartbeat(heartbeat_payload("a", "f00d.3", 7, 12.5, candidate=False))
    assert (hb.node, hb.session, hb.seq, hb.t, hb.candidate) == ("a", "f00d.3", 7, 12.5, False)
    assert hb.claims == {}
    claims = {"p": -1, "q": 120}
    assert parse_heartbeat(heartbeat_payload("a", "s.1", 1, 0.0, claims=claims)).claims == claims
    assert parse_status(status_payload("a", "offline", session="f00d.3"))["session"] == "f00d.3"
    assert Topics("p").parse("p/nodes/a/heartbeat") == ("node:a", "heartbeat")
    for bad in (b"", b"[]", b'{"v": 1}', b'{"v": 1, "node": "a", "session": "", "seq": 1, "t": 0}',
                b'{"v": 1, "node": "a", "session": "s", "seq": -1, "t": 0}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": "now"}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": 0, "candidate": 1}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": 0, "claims": []}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": 0, "claims": {"p": -2}}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": 0, "claims": {"p": 1.5}}',
                b'{"v": 1, "node": "a", "session": "s", "seq": 1, "t": 0, "claims": {"a/b": 1}}'):
        with pytest.raises(DecodeError):
            parse_heartbeat(bad)
