"""WebSocket ingest and subscribe with a real `websockets` client; the schema; slow subscribers."""

from __future__ import annotations

import asyncio
import json
import resource
import socket
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from conftest import MOCAP
from netutil import eventually, running_service
from websockets.asyncio.client import connect

from protocols.pose.codec import decode_message, encode_frame_binary, encode_frame_json, encode_hello
from stream_filter.app.replay import prepare, replay
from stream_filter.config import load_config
from stream_filter.synthetic import SyntheticPerformer

pytestmark = pytest.mark.timeout(90)
SCHEMA = json.loads((Path(__file__).resolve().parent.parent / "docs" / "schema" / "ws-v1.schema.json").read_text())
RUN = str(MOCAP / "cmu_09_01_run.bvh")


def _url(svc, path: str) -> str:  # type: ignore[no-untyped-def]
    host, port = svc.endpoints["http"]
    return f"ws://{host}:{port}{path}"


async def test_subscriber_gets_schema_valid_json_then_binary_frames() -> None:
    async with running_service("cartoony", extra={}) as svc:
        from stream_filter.app.service import SyntheticSource

        task = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, time.monotonic))
        try:
            async with connect(_url(svc, "/ws/subscribe?format=json")) as ws:
                hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
                jsonschema.validate(hello, SCHEMA)
                assert hello["type"] == "hello" and len(hello["skeleton"]["joints"]) == 55
                declared = load_config(preset="cartoony").chain.total_lookahead_ms()
                assert hello["lookahead_ms"] == pytest.approx(declared, abs=1)
                frames = [json.loads(await asyncio.wait_for(ws.recv(), 5)) for _ in range(20)]
                for f in frames:
                    jsonschema.validate(f, SCHEMA)
                assert [f["seq"] for f in frames] == sorted(f["seq"] for f in frames)
                rot = np.array(frames[-1]["rot"])
                assert rot.shape == (55, 4) and np.allclose(np.linalg.norm(rot, axis=1), 1, atol=1e-5)
                # switch to binary on the same connection
                await ws.send(json.dumps({"type": "subscribe", "format": "binary"}))
                binary = None
                for _ in range(50):
                    m = await asyncio.wait_for(ws.recv(), 5)
                    if isinstance(m, bytes):
                        binary = m
                        break
                assert binary is not None and binary[:2] == b"SF"
                msg = decode_message(binary)
                assert msg.rot.shape == (55, 4)  # type: ignore[union-attr]
                assert len(binary) < 0.6 * len(json.dumps(frames[-1]))
        finally:
            task.cancel()


async def test_ingest_frames_come_back_out_through_the_filters() -> None:
    async with running_service("neutral", sets=("chain=[]",)) as svc:
        async with connect(_url(svc, "/ws/subscribe?format=binary&performers=alice")) as sub:
            got: list = []  # type: ignore[type-arg]

            async def collect() -> None:
                async for m in sub:
                    if isinstance(m, bytes):
                        got.append(decode_message(m))

            reader = asyncio.create_task(collect())
            n = await replay(RUN, _url(svc, "/ws/ingest"), performer="alice", fmt="binary")
            # a subscriber that keeps up gets every frame (a slow one would skip the oldest of its queue)
            await eventually(lambda: len(got) == n, 5, what="every frame out")
            reader.cancel()
        src, _, _ = prepare(RUN)
        seqs = [g.seq for g in got]
        assert seqs == sorted(set(seqs))
        rot = np.array([g.rot for g in got], dtype=np.float32)
        assert np.array_equal(rot, src.rot[seqs].astype(np.float32))  # binary carries float32 exactly


async def test_ingest_rejects_bad_messages_with_reasons_and_keeps_going() -> None:
    perf = SyntheticPerformer(fps=60.0)
    frames = perf.frames(0, 40)
    async with running_service("neutral", sets=("chain=[]",)) as svc:
        async with connect(_url(svc, "/ws/ingest")) as ws:
            await ws.send(encode_hello("bob", perf.skeleton, 60.0).decode())
            await ws.send(encode_frame_json("bob", 0, frames.frame(0)).decode())
            await ws.send("{not json")
            await ws.send(json.dumps({"v": 1, "type": "frame", "performer": "bob", "seq": 1, "t": 0.1,
                                      "rot": [[0, 0, 0, 1]] * 3}))  # wrong joint count
            await ws.send(encode_frame_json("bob", 0, frames.frame(1)).decode())  # a repeated seq
            err = json.loads(await asyncio.wait_for(ws.recv(), 5))
            jsonschema.validate(err, SCHEMA)
            assert err["type"] == "error" and "JSON" in err["reason"]
            for i in range(2, 40):
                await ws.send(encode_frame_binary("bob", i, frames.frame(i)))
            p = svc.hub.performers["bob"]
            await eventually(lambda: p.counters.frames_in == 39, what="every good frame in")
        assert p.counters.malformed == 2 and p.counters.late == 1
        async with connect(_url(svc, "/ws/ingest")) as ws:
            await ws.send(json.dumps({"v": 2, "type": "hello"}))
            await asyncio.wait_for(ws.wait_closed(), 5)
            assert ws.close_code == 1007


async def test_a_stalled_subscriber_does_not_delay_another_and_memory_stays_bounded() -> None:
    """One client connects and never reads; another reads. The reader's frames keep arriving on time and
    the service's memory does not grow with what the stalled one leaves unread."""
    async with running_service("neutral", sets=("chain=[]",)) as svc:
        from stream_filter.app.service import SyntheticSource

        task = asyncio.create_task(SyntheticSource(fps=120.0).run(svc.hub, time.monotonic))
        try:
            host, port = svc.endpoints["http"]
            raw = socket.socket()
            raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a tiny window: it fills at once
            raw.setblocking(False)
            await asyncio.get_running_loop().sock_connect(raw, (host, port))
            stalled = await connect(_url(svc, "/ws/subscribe?format=json"), sock=raw, max_size=None)
            stalled.transport.pause_reading()  # never read: the server's send to it blocks
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            async with connect(_url(svc, "/ws/subscribe?format=json")) as reader:
                await reader.recv()  # hello
                gaps = []
                last = time.monotonic()
                for _ in range(600):  # 5 s of 120 Hz
                    await asyncio.wait_for(reader.recv(), 2)
                    now = time.monotonic()
                    gaps.append(now - last)
                    last = now
            rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            stats = svc.subscribers.stats()
            slow = [c for c in svc.subscribers.clients if c.skipped]
            assert slow, "the stalled client should be skipping frames"
            assert max(slow[0].slots.keys(), default="synthetic") == "synthetic" and len(slow[0].slots) <= 1
            assert np.median(gaps) < 0.02 and np.percentile(gaps, 99) < 0.15
            assert stats["skipped"] > 200
            assert rss1 - rss0 < 50_000  # kB: no queue grows for the stalled client
            stalled.transport.close()
        finally:
            task.cancel()


async def test_subscribe_rate_cap() -> None:
    async with running_service("neutral", sets=("chain=[]",)) as svc:
        from stream_filter.app.service import SyntheticSource

        task = asyncio.create_task(SyntheticSource(fps=120.0).run(svc.hub, time.monotonic))
        try:
            async with connect(_url(svc, "/ws/subscribe?format=binary&rate=20")) as ws:
                await ws.recv()
                t0 = time.monotonic()
                n = 0
                while time.monotonic() - t0 < 1.5:
                    m = await asyncio.wait_for(ws.recv(), 2)
                    n += isinstance(m, bytes)
            assert 20 <= n <= 36  # ~20 Hz, not 120
        finally:
            task.cancel()


async def test_http_endpoints() -> None:
    async with running_service("neutral") as svc:
        host, port = svc.endpoints["http"]
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET /healthz HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
        assert head.startswith(b"HTTP/1.1 503")  # nothing streaming yet: not ready
        writer.close()
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET /nope HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        assert (await asyncio.wait_for(reader.readuntil(b"\r\n"), 5)).startswith(b"HTTP/1.1 404")
        writer.close()
