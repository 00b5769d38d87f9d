"""Relay capacity and latency over real loopback: N performers, 55 bones at 120 Hz, VMC in and out.

The relay under test runs in this process, pinned to one core; the load generator (N UDP senders, one
socket each, pre-encoded chunked frames on an absolute schedule) and the receiver that counts every
``Blend/Apply`` run in a child process on the other core. A trial passes when every frame sent comes
out. The baseline is the same relay built from python-osc (its asyncio UDP server, dispatcher and
builders; identity, no filters) under the same load.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import os
import socket
import time
from typing import Any

import numpy as np

from protocols.vmc.codec import EncoderOptions, VmcEncoder
from stream_filter.app.service import Service
from stream_filter.config import load_config
from stream_filter.humanoid import HUMAN_BONES

from .codec import _frame
from .harness import Context, Row, suite

FPS = 120.0
NAMES = list(HUMAN_BONES)


# -- the load generator (child process) --------------------------------------------------------------------
def _generator(n: int, seconds: float, relay_port: int, recv_port_q: Any, result_q: Any, start_evt: Any,
               cpu: int | None) -> None:
    if cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpu})
    recv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    recv.bind(("127.0.0.1", 0))
    recv.setblocking(False)
    recv_port_q.put(recv.getsockname()[1])
    frames = [_frame(i) for i in range(16)]
    enc = VmcEncoder(EncoderOptions(bundling="chunked", ok_every=0))
    sent_mask = np.ones(55, dtype=bool)
    payloads = []
    for k, f in enumerate(frames):
        payloads.append([bytes(d) for d in enc.encode(f, sent_mask, NAMES, k / FPS)])
    import struct

    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    start_evt.wait(30)
    total = int(seconds * FPS)
    t_pos = []  # byte offset of the float of /VMC/Ext/T in each frame's last datagram
    for dgs in payloads:
        last = dgs[-1]
        t_pos.append(last.index(b"/VMC/Ext/T\x00\x00,f\x00\x00") + 16)
    applies = 0
    apply = b"/VMC/Ext/Blend/Apply"
    t0 = time.monotonic()
    for i in range(total):
        k = i % len(payloads)
        last_dg = bytearray(payloads[k][-1])
        struct.pack_into(">f", last_dg, t_pos[k], i / FPS)  # sender time must advance
        for s in socks:
            for d in payloads[k][:-1]:
                s.sendto(d, ("127.0.0.1", relay_port))
            s.sendto(last_dg, ("127.0.0.1", relay_port))
        while True:
            try:
                data = recv.recv(65536)
                applies += data.count(apply)
            except BlockingIOError:
                break
        delay = t0 + (i + 1) / FPS - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    send_s = time.monotonic() - t0
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        try:
            data = recv.recv(65536)
            applies += data.count(apply)
        except BlockingIOError:
            time.sleep(0.005)
    result_q.put({"sent": total * n, "received": applies, "send_s": send_s, "total_s": time.monotonic() - t0})


def _spawn(n: int, seconds: float, relay_port: int, cpu: int | None) -> tuple[Any, Any, Any, int]:
    ctx = mp.get_context("spawn")
    recv_q, res_q, evt = ctx.Queue(), ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_generator, args=(n, seconds, relay_port, recv_q, res_q, evt, cpu), daemon=True)
    proc.start()
    return proc, res_q, evt, recv_q.get(timeout=60)


def _cpus() -> tuple[int | None, int | None]:
    try:
        cpus = sorted(os.sched_getaffinity(0) | set(range(os.cpu_count() or 1)))
    except AttributeError:  # pragma: no cover
        return None, None
    if len(cpus) < 2:
        return None, None
    return cpus[-1], cpus[0]


# -- our relay ---------------------------------------------------------------------------------------------
async def _trial_ours(preset: str, n: int, seconds: float, relay_cpu: int | None,
                      gen_cpu: int | None) -> dict[str, Any]:
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    cfg = load_config(preset=preset, extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": [], "performer_by": "address", "rate_limit": 0},
        "http": {"listen": ""}, "control": {"osc_listen": ""}, "service": {"stats_s": 0, "stale_ms": 500},
    })
    svc = Service(cfg)
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    port = svc.endpoints["vmc_in"][0][1]
    proc, res_q, evt, recv_port = await asyncio.to_thread(_spawn, n, seconds, port, gen_cpu)
    svc.vmc_sink.default_targets[:] = [("127.0.0.1", recv_port)]
    cpu0 = time.process_time()
    evt.set()
    result = await asyncio.to_thread(res_q.get, True, seconds + 60)
    cpu = time.process_time() - cpu0
    lat = svc.hub.latency
    result.update(p50=lat.percentile(50), p99=lat.percentile(99), cpu_s=cpu,
                  stats=svc.vmc_source.stats())
    svc.stop()
    await task
    proc.join(5)
    return result


def _run_ours(preset: str, n: int, seconds: float) -> dict[str, Any]:
    relay_cpu, gen_cpu = _cpus()
    try:
        import uvloop

        return uvloop.run(_trial_ours(preset, n, seconds, relay_cpu, gen_cpu))
    except ImportError:  # pragma: no cover
        return asyncio.run(_trial_ours(preset, n, seconds, relay_cpu, gen_cpu))


# -- the python-osc relay (baseline) -----------------------------------------------------------------------
async def _trial_python_osc(n: int, seconds: float, relay_cpu: int | None, gen_cpu: int | None) -> dict[str, Any]:
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder
    from pythonosc.osc_server import AsyncIOOSCUDPServer

    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target: list[tuple[str, int]] = []
    state: dict[tuple[str, int], dict[str, tuple[Any, ...]]] = {}

    def bone(addr: tuple[str, int], address: str, *args: Any) -> None:
        state.setdefault(addr, {})[args[0]] = args[1:]

    def apply(addr: tuple[str, int], address: str, *args: Any) -> None:
        bones = state.pop(addr, {})
        b = OscBundleBuilder(IMMEDIATELY)
        for name, vals in bones.items():
            m = OscMessageBuilder("/VMC/Ext/Bone/Pos")
            m.add_arg(name)
            for v in vals:
                m.add_arg(float(v), "f")
            b.add_content(m.build())
        b.add_content(OscMessageBuilder("/VMC/Ext/Blend/Apply").build())
        if target:
            out.sendto(b.build().dgram, target[0])

    d = Dispatcher()
    d.map("/VMC/Ext/Bone/Pos", bone, needs_reply_address=True)
    d.map("/VMC/Ext/Blend/Apply", apply, needs_reply_address=True)
    server = AsyncIOOSCUDPServer(("127.0.0.1", 0), d, asyncio.get_running_loop())  # type: ignore[arg-type]
    transport, _ = await server.create_serve_endpoint()
    from protocols.osc.udp import set_rcvbuf

    set_rcvbuf(transport.get_extra_info("socket"), 16 * 1024 * 1024)  # the same buffer as ours: a fair fight
    port = transport.get_extra_info("sockname")[1]
    proc, res_q, evt, recv_port = await asyncio.to_thread(_spawn, n, seconds, port, gen_cpu)
    target.append(("127.0.0.1", recv_port))
    cpu0 = time.process_time()
    evt.set()
    result = await asyncio.to_thread(res_q.get, True, seconds + 60)
    result["cpu_s"] = time.process_time() - cpu0
    transport.close()
    proc.join(5)
    return result


def _ladder(run: Any, steps: list[int]) -> tuple[int, list[tuple[int, dict[str, Any]]]]:
    """The largest N in ``steps`` (increasing) with no loss, stopping at the first loss."""
    best = 0
    trials = []
    for n in steps:
        r = run(n)
        trials.append((n, r))
        if r["received"] >= r["sent"]:
            best = n
        else:
            break
    return best, trials


def _describe(trials: list[tuple[int, dict[str, Any]]]) -> str:
    return "; ".join(f"N={n}: {r['received']}/{r['sent']} frames, relay cpu "
                     f"{1e6 * r['cpu_s'] / max(r['received'], 1):.0f} us per frame relayed" for n, r in trials)


@suite("relay")
def relay(ctx: Context) -> list[Row]:
    seconds = 2.0 if ctx.quick else 5.0
    rows: list[Row] = []
    ident_steps = [48] if ctx.quick else [16, 32, 48, 56, 64, 80]
    cart_steps = [24] if ctx.quick else [8, 16, 24, 28, 32, 40]
    base_steps = [2, 4] if ctx.quick else [1, 2, 4, 6, 8, 12, 16]
    ours_ident, t1 = _ladder(lambda n: _run_ours("neutral", n, seconds), ident_steps)
    rows.append(Row("relay", "identity chain: performers relayed without loss", ours_ident, "perf",
                    goal=">= 48", ok=ours_ident >= 48, note=_describe(t1)))
    ours_cart, t2 = _ladder(lambda n: _run_ours("cartoony", n, seconds), cart_steps)
    rows.append(Row("relay", "cartoony chain: performers relayed without loss", ours_cart, "perf",
                    goal=">= 24", ok=ours_cart >= 24, note=_describe(t2)))
    relay_cpu, gen_cpu = _cpus()
    base, t3 = _ladder(lambda n: asyncio.run(_trial_python_osc(n, seconds, relay_cpu, gen_cpu)), base_steps)
    rows.append(Row("relay", "python-osc relay (baseline, identity)", base, "perf",
                    baseline="python-osc", baseline_value=base, ratio=ours_ident / base if base else None,
                    note=_describe(t3)))
    for n in (1, 24):
        r = _run_ours("cartoony", n, seconds)
        look = load_config(preset="cartoony").chain.total_lookahead_ms()
        rows.append(Row("relay", f"added latency beyond the {look} ms look-ahead, {n} performer(s), p50",
                        r["p50"] * 1000, "ms"))
        rows.append(Row("relay", f"added latency beyond the look-ahead, {n} performer(s), p99", r["p99"] * 1000, "ms",
                        goal="<= 2 ms" if n == 1 else None, ok=(r["p99"] <= 0.002) if n == 1 else None,
                        note="arrival of the datagram that completes the frame to the hand-off to the socket"))
    return rows
