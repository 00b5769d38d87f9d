"""`stream-filter demo` as a user runs it: a subprocess that serves stylised frames within seconds and
exits cleanly on Ctrl-C (SIGINT) and SIGTERM."""

from __future__ import annotations

import asyncio
import json
import signal
import time

import pytest
from netutil import StrictReceiver, UdpReceiver, start_cli
from websockets.asyncio.client import connect

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM])
async def test_demo_serves_stylised_frames_and_stops_cleanly(stop: signal.Signals) -> None:
    rx = UdpReceiver().start()
    proc, port, _ = start_cli("demo", "--vmc-out", rx.addr)
    try:
        t0 = time.monotonic()
        async with connect(f"ws://127.0.0.1:{port}/ws/subscribe?format=json") as ws:
            kinds = []
            while len(kinds) < 10:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                kinds.append(msg["type"])
        assert kinds[0] == "hello" and kinds.count("frame") >= 9
        assert time.monotonic() - t0 < 10
        await rx.wait_for(20)
        strict = StrictReceiver()
        for d, _ in rx.datagrams:
            strict.feed(d)
        assert strict.frames and strict.dropped == 0  # VMC to the receiver, float32 only
        proc.send_signal(stop)
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out
        assert "stopped" in out
        assert "Traceback" not in out
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
