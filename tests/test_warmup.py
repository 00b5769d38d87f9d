"""Start-up while the filters compile (issue 17): the ports are bound and ``/healthz`` answers 503
"compiling filters", no input is read, a stop ends the service at once; once compiled, the service is
ready and reads what queued. The compiler is held with an event (a stand-in for a cold cache, which on
this machine takes a minute), the rest is the real service on real loopback sockets."""

from __future__ import annotations

import asyncio
import http.client
import json
import socket
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from netutil import eventually
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from stream_filter import jit
from stream_filter.app.service import Service
from stream_filter.config import load_config

pytestmark = pytest.mark.timeout(60)


def healthz(port: int) -> tuple[int, dict[str, Any]]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", "/healthz")
        r = conn.getresponse()
        return r.status, json.loads(r.read())
    finally:
        conn.close()


def vmc_datagram() -> bytes:
    """``/VMC/Ext/Root/Pos "root" 0 0 0 0 0 0 1`` followed by ``/VMC/Ext/OK 1``, as one bundle."""

    def s(x: str) -> bytes:
        b = x.encode() + b"\0"
        return b + b"\0" * (-len(b) % 4)

    def msg(addr: str, tags: str, args: bytes) -> bytes:
        body = s(addr) + s("," + tags) + args
        return len(body).to_bytes(4, "big") + body

    import struct

    root = msg("/VMC/Ext/Root/Pos", "s" + "f" * 7, s("root") + struct.pack(">7f", 0, 0, 0, 0, 0, 0, 1))
    ok = msg("/VMC/Ext/OK", "i", struct.pack(">i", 1))
    return s("#bundle") + b"\0" * 8 + root + ok


@pytest.fixture
def held_compiler(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[threading.Event, list[int]]]:
    """``jit.warm`` as if the cache were cold: it reports progress, then waits for ``release``. The
    compiler thread has ended before the fixture's patches are undone."""
    release, ended = threading.Event(), threading.Event()
    calls: list[int] = []
    warmed = [False]

    def slow_warm(progress: Callable[[int, int, str], None] | None = None, only: str | None = None) -> int:
        calls.append(1)
        try:
            if progress is not None:
                progress(1, 3, "stream_filter.filters.cartoon._cartoon")
            release.wait(30)
            warmed[0] = True
            return 3
        finally:
            ended.set()

    monkeypatch.setattr(jit, "warmed", lambda: warmed[0])
    monkeypatch.setattr(jit, "warm", slow_warm)
    yield release, calls
    release.set()
    assert ended.wait(10) or not calls, "the compiler thread did not end"


def service() -> Service:
    return Service(load_config(preset="neutral", extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": []}, "http": {"listen": "127.0.0.1:0"},
        "control": {"osc_listen": ""}, "service": {"stats_s": 0}}))


async def test_healthz_says_compiling_and_no_input_is_read_until_the_filters_are_ready(
        held_compiler: tuple[threading.Event, list[int]]) -> None:
    release, calls = held_compiler
    svc = service()
    task = asyncio.create_task(svc.run())
    try:
        await eventually(lambda: svc.http is not None and svc.compiling is not None, 10, "the port bound")
        assert svc.http is not None
        port = svc.http.port
        status, body = await asyncio.to_thread(healthz, port)
        assert status == 503 and not body["ready"]
        assert any("compiling filters (1/3 kernels)" in r for r in body["reasons"]), body
        assert not svc.ready.is_set()
        with pytest.raises(InvalidStatus) as refused:  # a WebSocket sender is told to come back
            async with connect(f"ws://127.0.0.1:{port}/ws/ingest?performer=early"):
                pass
        assert refused.value.response.status_code == 503
        # a sender that starts early: its datagrams wait in the socket, no performer exists yet
        (host, vmc_port), = svc.endpoints["vmc_in"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for _ in range(3):
                tx.sendto(vmc_datagram(), (host, vmc_port))
            await asyncio.sleep(0.2)
            assert not svc.hub.performers
            release.set()
            await svc.wait_ready(task, 10)
            assert svc.compiling is None
            await eventually(lambda: bool(svc.hub.performers), 5, "the early sender's frames read")
        status, body = await asyncio.to_thread(healthz, port)
        assert not any("compiling" in r for r in body["reasons"]), body
        assert calls == [1]
    finally:
        release.set()
        svc.stop()
        await asyncio.wait_for(task, 10)


async def test_a_stop_while_compiling_ends_the_service_at_once(
        held_compiler: tuple[threading.Event, list[int]]) -> None:
    release, _ = held_compiler
    svc = service()
    task = asyncio.create_task(svc.run())
    try:
        await eventually(lambda: svc.compiling is not None, 10, "compiling")
        svc.stop()
        await asyncio.wait_for(task, 5)  # the compiler is still held: the stop did not wait for it
        assert not svc.ready.is_set()
    finally:
        release.set()
