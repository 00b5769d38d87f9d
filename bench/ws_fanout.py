"""WebSocket fan-out: one performer at 120 Hz to K binary subscribers on one core.

The service (this process, pinned to one core) gets one performer at 120 Hz (16 precomputed synthetic
frames in turn, handed to the hub on an absolute schedule) through the identity chain; K subscribers
connect to ``/ws/subscribe?format=binary`` from a child process on the other core. The subscribers are
bare sockets that do the WebSocket handshake and then only count the binary messages (no websockets
library: a client that parses less than the server sends, so that the clients' core is not what runs
out). A trial passes when no subscriber skipped a frame: the service's own ``skipped`` count (a slow
client's queue overflowing) is zero and every client got every frame. The CPU per frame per subscriber
is the service's CPU over the trial, less a trial with no subscribers, over frames times K.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import multiprocessing as mp
import os
import selectors
import socket
import time
from typing import Any

from stream_filter.app.service import Service
from stream_filter.config import load_config
from stream_filter.hub import Hub
from stream_filter.pose import Frame
from stream_filter.synthetic import SyntheticPerformer

from .harness import Context, Row, suite
from .relay import _cpus

FPS = 120.0


def _clients(k: int, port: int, seconds: float, ready_q: Any, result_q: Any, go: Any, stop: Any,
             cpu: int | None) -> None:
    if cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpu})
    key = base64.b64encode(os.urandom(16)).decode()
    req = (f"GET /ws/subscribe?format=binary HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    socks = []
    bufs: list[bytearray] = []
    counts = [0] * k
    for _ in range(k):
        s = socket.create_connection(("127.0.0.1", port), timeout=30)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.sendall(req)
        head = b""
        while b"\r\n\r\n" not in head:
            got = s.recv(4096)
            if not got:
                raise RuntimeError("subscriber refused")
            head += got
        if not head.startswith(b"HTTP/1.1 101"):
            raise RuntimeError(head.split(b"\r\n", 1)[0].decode(errors="replace"))
        s.setblocking(False)
        socks.append(s)
        bufs.append(bytearray(head.split(b"\r\n\r\n", 1)[1]))
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    ready_q.put(True)
    go.wait(60)

    def parse(i: int) -> None:
        b = bufs[i]
        at = 0
        n = len(b)
        while n - at >= 2:
            op = b[at] & 0x0F
            ln = b[at + 1] & 0x7F
            hd = 2
            if ln == 126:
                if n - at < 4:
                    break
                ln = int.from_bytes(b[at + 2 : at + 4], "big")
                hd = 4
            elif ln == 127:
                if n - at < 10:
                    break
                ln = int.from_bytes(b[at + 2 : at + 10], "big")
                hd = 10
            if n - at < hd + ln:
                break
            if op == 2:
                counts[i] += 1
            at += hd + ln
        del b[:at]

    end = time.monotonic() + seconds + 60.0
    quiet_from: float | None = None  # told to stop: read on until nothing came for 0.3 s
    while time.monotonic() < end:
        events = sel.select(0.05)
        if stop.is_set():
            if events:
                quiet_from = None
            elif quiet_from is None:
                quiet_from = time.monotonic()
            elif time.monotonic() - quiet_from > 0.3:
                break
        for skey, _ in events:
            i = skey.data
            try:
                while True:
                    got = socks[i].recv(1 << 18)
                    if not got:
                        break
                    bufs[i] += got
            except BlockingIOError:
                pass
            parse(i)
    for s in socks:
        s.close()
    result_q.put(counts)


async def _performer(hub: Hub, clock: Any, seconds: float) -> float:
    """Frames on an absolute schedule; returns how far behind it the last one went out (seconds)."""
    block = SyntheticPerformer(fps=FPS).frames(0, 16)
    frames = [block.frame(i) for i in range(16)]
    start = clock()
    behind = 0.0
    for i in range(int(seconds * FPS)):
        f = frames[i % 16]
        meta = f.meta.copy()
        meta[0] = i / FPS
        hub.ingest("fanout", "bench", Frame(f.layout, meta, f.data), clock(), fps=FPS)
        delay = start + (i + 1) / FPS - clock()
        behind = max(behind, -delay)
        await asyncio.sleep(max(delay, 0.0))
    return behind


async def _trial(k: int, seconds: float, relay_cpu: int | None, gen_cpu: int | None) -> dict[str, Any]:
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    cfg = load_config(preset="neutral", extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": []}, "http": {"listen": "127.0.0.1:0", "max_subscribers": 10000},
        "control": {"osc_listen": ""}, "service": {"stats_s": 0},
    })
    svc = Service(cfg)
    out = [0]
    svc.hub.on_output.append(lambda p, frames: out.__setitem__(0, out[0] + len(frames)))
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    assert svc.http is not None
    ctx = mp.get_context("spawn")
    ready_q, res_q, go, stop = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
    proc = None
    if k:
        proc = ctx.Process(target=_clients, args=(k, svc.http.port, seconds, ready_q, res_q, go, stop, gen_cpu),
                           daemon=True)
        proc.start()
        while ready_q.empty():  # the handshakes are served by this loop: keep it running meanwhile
            await asyncio.sleep(0.02)
        ready_q.get()
    await asyncio.sleep(0.2)
    cpu0 = time.process_time()
    t0 = time.monotonic()
    go.set()
    behind = await _performer(svc.hub, svc.clock, seconds)
    await asyncio.sleep(0.3)  # the last frames reach the clients
    cpu = time.process_time() - cpu0
    wall = time.monotonic() - t0
    frames = out[0]
    stop.set()
    direct = sum(c.direct for c in svc.subscribers.clients)
    st = svc.subscribers.stats()
    counts: list[int] = []
    if proc is not None:
        counts = await asyncio.to_thread(res_q.get, True, seconds + 60)
        proc.join(5)
    svc.stop()
    await task
    return {"k": k, "frames": frames, "cpu_s": cpu, "wall_s": wall, "skipped": st["skipped"],
            "min_got": min(counts) if counts else frames, "sent": st["sent"], "direct": direct,
            "behind_s": behind}


def _run(k: int, seconds: float) -> dict[str, Any]:
    relay_cpu, gen_cpu = _cpus()
    try:
        import uvloop

        return uvloop.run(_trial(k, seconds, relay_cpu, gen_cpu))
    except ImportError:  # pragma: no cover
        return asyncio.run(_trial(k, seconds, relay_cpu, gen_cpu))


def _ok(r: dict[str, Any]) -> bool:
    """No skipped frame, every client got every frame, and the 120 Hz schedule held (a core that cannot
    keep up slows the source down instead of skipping: that is a failure too)."""
    return bool(r["skipped"] == 0 and r["frames"] > 0 and r["min_got"] >= r["frames"] and r["behind_s"] < 0.1)


@suite("ws")
def ws_fanout(ctx: Context) -> list[Row]:
    seconds = 2.0 if ctx.quick else 3.0
    steps = [100] if ctx.quick else [100, 200, 300, 400, 600]
    base = _run(0, seconds)
    base_us = 1e6 * base["cpu_s"] / max(base["frames"], 1)
    best = 0
    notes = []
    per_sub: float | None = None
    for k in steps:
        got = []
        for _ in range(1 if ctx.quick else 3):
            got.append(_run(k, seconds))
            if sum(map(_ok, got)) >= 2 or len(got) - sum(map(_ok, got)) >= 2 or ctx.quick:
                break
        passed = sum(map(_ok, got)) >= (1 if ctx.quick else 2)
        r = got[0]
        us = (1e6 * r["cpu_s"] / max(r["frames"], 1) - base_us) / k
        notes.append(f"K={k}: " + ", ".join(f"skipped {x['skipped']}, least got {x['min_got']}/{x['frames']}, "
                                            f"{1000 * x['behind_s']:.0f} ms behind" for x in got)
                     + f", {us:.1f} us/frame/subscriber, {100 * r['cpu_s'] / r['wall_s']:.0f}% of a core")
        if not passed:
            break
        best = k
        per_sub = us
    rows = [Row("ws", "fan-out, 1 performer at 120 Hz: binary subscribers, no skip", best, "subs", goal=">= 200",
                ok=best >= 200, note="; ".join(notes) + f"; no subscribers: {base_us:.0f} us/frame")]
    if per_sub is not None:
        rows.append(Row("ws", "fan-out: CPU per frame per subscriber", per_sub, "us",
                        note=f"at K={best}, less the same trial with no subscribers"))
    return rows
