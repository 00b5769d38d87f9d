"""Relay capacity, cost and latency over real loopback: N performers, 55 bones at 120 Hz, VMC in and out.

The relay under test runs in this process, pinned to one core; the load generator (N UDP senders, one
socket each, pre-encoded frames on an absolute schedule) and the receiver that counts every
``Blend/Apply`` run in a child process on the other core. Two independent senders:

* ``ours``: frames from this project's encoder, chunked bundles of <= 1,200 bytes (5 datagrams a frame);
* ``python-osc``: frames built with python-osc's builders the common way, 8 datagrams a frame — the root
  message, 5 bundles of 11 bones, one bundle of the blend values and ``Blend/Apply``, and ``/VMC/Ext/T``.

A trial passes when every frame sent comes out. The ladder runs up to 3 trials at each N and passes N
when 2 of them lose nothing (so that one host stall does not decide capacity); it stops at the first N
that does not pass. The baseline is the same relay built from python-osc (its asyncio UDP server,
dispatcher and builders; identity, no filters) under the same load.

The cost breakdown (``bench/probe.py``) comes from separate trials with timers wrapped around the
service's methods, so that the timers' own cost never lowers the capacity figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import os
import socket
import struct
import time
from typing import Any

import numpy as np

from protocols.vmc.codec import EncoderOptions, VmcEncoder
from stream_filter.app.service import Service
from stream_filter.config import load_config
from stream_filter.humanoid import HUMAN_BONES

from .codec import vmc_frame as _frame
from .harness import Context, Row, suite
from .probe import CATEGORIES, Probe

FPS = 120.0
NAMES = list(HUMAN_BONES)
APPLY = b"/VMC/Ext/Blend/Apply"
SENDERS = ("ours", "python-osc")


# -- the load generator (child process) --------------------------------------------------------------------
def _payloads_ours() -> tuple[list[list[bytes]], list[int]]:
    """Per distinct frame: its datagrams, and where in the last one the float of /VMC/Ext/T sits."""
    enc = VmcEncoder(EncoderOptions(bundling="chunked", ok_every=0))
    sent_mask = np.ones(55, dtype=bool)
    out, t_pos = [], []
    for k in range(16):
        dgs = [bytes(d) for d in enc.encode(_frame(k), sent_mask, NAMES, k / FPS)]
        out.append(dgs)
        t_pos.append(dgs[-1].index(b"/VMC/Ext/T\x00\x00,f\x00\x00") + 16)
    return out, t_pos


def _payloads_python_osc() -> tuple[list[list[bytes]], list[int]]:
    """The same frames built with python-osc, 8 datagrams each; T is the last (a bare message)."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    out, t_pos = [], []
    for k in range(16):
        f = _frame(k)
        dgs: list[bytes] = []
        m = OscMessageBuilder("/VMC/Ext/Root/Pos")
        m.add_arg("root")
        for v in [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]:
            m.add_arg(v, "f")
        dgs.append(m.build().dgram)
        for chunk in range(5):
            b = OscBundleBuilder(IMMEDIATELY)
            for j in range(chunk * 11, chunk * 11 + 11):
                m = OscMessageBuilder("/VMC/Ext/Bone/Pos")
                m.add_arg(NAMES[j])
                assert f.pos is not None
                for v in np.concatenate([f.root if j == 0 else f.pos[j], f.rot[j]]).tolist():
                    m.add_arg(v, "f")
                b.add_content(m.build())
            dgs.append(b.build().dgram)
        b = OscBundleBuilder(IMMEDIATELY)
        for c, v in zip(f.layout.skeleton.curve_names, f.curves.tolist(), strict=True):
            m = OscMessageBuilder("/VMC/Ext/Blend/Val")
            m.add_arg(c)
            m.add_arg(v, "f")
            b.add_content(m.build())
        b.add_content(OscMessageBuilder("/VMC/Ext/Blend/Apply").build())
        dgs.append(b.build().dgram)
        m = OscMessageBuilder("/VMC/Ext/T")
        m.add_arg(k / FPS, "f")
        dgs.append(m.build().dgram)
        out.append(dgs)
        t_pos.append(len(dgs[-1]) - 4)
    return out, t_pos


def _generator(kind: str, n: int, seconds: float, port_q: Any, recv_port_q: Any, result_q: Any, start_evt: Any,
               cpu: int | None) -> None:
    if cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpu})
    recv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    recv.bind(("127.0.0.1", 0))
    recv.setblocking(False)
    recv_port_q.put(recv.getsockname()[1])
    payloads, t_pos = _payloads_ours() if kind == "ours" else _payloads_python_osc()
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    relay = ("127.0.0.1", port_q.get(timeout=60))
    start_evt.wait(60)
    total = int(seconds * FPS)
    applies = 0
    t0 = time.monotonic()
    for i in range(total):
        k = i % len(payloads)
        last_dg = bytearray(payloads[k][-1])
        struct.pack_into(">f", last_dg, t_pos[k], i / FPS)  # sender time must advance
        head = payloads[k][:-1]
        for s in socks:
            for d in head:
                s.sendto(d, relay)
            s.sendto(last_dg, relay)
        while True:
            try:
                applies += recv.recv(65536).count(APPLY)
            except BlockingIOError:
                break
        delay = t0 + (i + 1) / FPS - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    send_s = time.monotonic() - t0
    # frames still in the look-ahead come out when the performer goes stale (stale_ms) and drains
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline and applies < total * n:
        try:
            applies += recv.recv(65536).count(APPLY)
        except BlockingIOError:
            time.sleep(0.002)
    result_q.put({"sent": total * n, "received": applies, "send_s": send_s, "total_s": time.monotonic() - t0,
                  "late_s": max(0.0, send_s - seconds)})


class _Load:
    """The child process: started first (its receive port goes into the relay's config), then told the
    relay's port, then started."""

    def __init__(self, kind: str, n: int, seconds: float, cpu: int | None) -> None:
        ctx = mp.get_context("spawn")
        self.port_q, recv_q, self.res_q, self.evt = ctx.Queue(), ctx.Queue(), ctx.Queue(), ctx.Event()
        self.proc = ctx.Process(target=_generator, args=(kind, n, seconds, self.port_q, recv_q, self.res_q, self.evt,
                                                         cpu), daemon=True)
        self.proc.start()
        self.recv_port: int = recv_q.get(timeout=60)
        self.seconds = seconds

    def go(self, relay_port: int) -> None:
        self.port_q.put(relay_port)
        self.evt.set()

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = self.res_q.get(True, self.seconds + 60)
        self.proc.join(5)
        return out


def _cpus() -> tuple[int | None, int | None]:
    try:
        cpus = sorted(os.sched_getaffinity(0) | set(range(os.cpu_count() or 1)))
    except AttributeError:  # pragma: no cover
        return None, None
    if len(cpus) < 2:
        return None, None
    return cpus[-1], cpus[0]


# -- our relay ---------------------------------------------------------------------------------------------
async def _trial_ours(preset: str, n: int, seconds: float, sender: str, probe: Probe | None) -> dict[str, Any]:
    relay_cpu, gen_cpu = _cpus()
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    load = await asyncio.to_thread(_Load, sender, n, seconds, gen_cpu)
    cfg = load_config(preset=preset, extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": [f"127.0.0.1:{load.recv_port}"], "performer_by": "address",
                "rate_limit": 0},
        "http": {"listen": ""}, "control": {"osc_listen": ""}, "service": {"stats_s": 0, "stale_ms": 500},
    })
    svc = Service(cfg)
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    await asyncio.sleep(0.2)  # start-up settled (the service's own post-start work, if any)
    if probe is not None:
        probe.reset()
    cpu0 = time.process_time()
    load.go(svc.endpoints["vmc_in"][0][1])
    result = await asyncio.to_thread(load.result)
    cpu = time.process_time() - cpu0
    lat = svc.hub.latency
    result.update(p50=lat.percentile(50), p99=lat.percentile(99), cpu_s=cpu, stats=svc.vmc_source.stats())
    svc.stop()
    await task
    return result


def _run_ours(preset: str, n: int, seconds: float, sender: str = "ours", probe: Probe | None = None) -> dict[str, Any]:
    try:
        import uvloop

        return uvloop.run(_trial_ours(preset, n, seconds, sender, probe))
    except ImportError:  # pragma: no cover
        return asyncio.run(_trial_ours(preset, n, seconds, sender, probe))


# -- the python-osc relay (baseline) -----------------------------------------------------------------------
async def _trial_python_osc(n: int, seconds: float, sender: str = "ours") -> dict[str, Any]:
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder
    from pythonosc.osc_server import AsyncIOOSCUDPServer

    relay_cpu, gen_cpu = _cpus()
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    load = await asyncio.to_thread(_Load, sender, n, seconds, gen_cpu)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", load.recv_port)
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
        out.sendto(b.build().dgram, target)

    d = Dispatcher()
    d.map("/VMC/Ext/Bone/Pos", bone, needs_reply_address=True)
    d.map("/VMC/Ext/Blend/Apply", apply, needs_reply_address=True)
    server = AsyncIOOSCUDPServer(("127.0.0.1", 0), d, asyncio.get_running_loop())  # type: ignore[arg-type]
    transport, _ = await server.create_serve_endpoint()
    from protocols.osc.udp import set_rcvbuf

    set_rcvbuf(transport.get_extra_info("socket"), 16 * 1024 * 1024)  # the same buffer as ours: a fair fight
    cpu0 = time.process_time()
    load.go(transport.get_extra_info("sockname")[1])
    result = await asyncio.to_thread(load.result)
    result["cpu_s"] = time.process_time() - cpu0
    transport.close()
    out.close()
    return result


# -- the ladder ----------------------------------------------------------------------------------------------
def _lossless(r: dict[str, Any]) -> bool:
    return bool(r["received"] >= r["sent"])


def _ladder(run: Any, steps: list[int], trials: int = 3) -> tuple[int, list[tuple[int, list[dict[str, Any]]]]]:
    """The largest N in ``steps`` (increasing) where at least 2 of ``trials`` trials lose nothing (a majority
    when ``trials`` is 1), stopping at the first N that does not pass. Trials stop once the verdict is
    known (2 passes, or too many losses for 2)."""
    need = trials // 2 + 1
    best = 0
    out = []
    for n in steps:
        got: list[dict[str, Any]] = []
        while len(got) < trials:
            got.append(run(n))
            ok = sum(_lossless(r) for r in got)
            if ok >= need or (len(got) - ok) > trials - need:
                break
        out.append((n, got))
        if sum(_lossless(r) for r in got) >= need:
            best = n
        else:
            break
    return best, out


def _per_frame_us(r: dict[str, Any]) -> float:
    return 1e6 * r["cpu_s"] / max(r["received"], 1)


def _describe(steps: list[tuple[int, list[dict[str, Any]]]]) -> str:
    parts = []
    for n, rs in steps:
        trials = ", ".join(f"{r['received']}/{r['sent']}" for r in rs)
        cpu = sorted(_per_frame_us(r) for r in rs)[len(rs) // 2]
        parts.append(f"N={n}: {trials} frames, {cpu:.0f} us cpu/frame")
    return "; ".join(parts)


def _best_cpu(steps: list[tuple[int, list[dict[str, Any]]]], best: int) -> tuple[float, int] | None:
    """The least CPU per frame relayed among the lossless trials at the largest N that passed — or, when no
    N passed, among the trials at the first N (CPU per frame *relayed* still compares) — and that N."""
    for n, rs in steps:
        if n == best:
            return min(_per_frame_us(r) for r in rs if _lossless(r)), n
    if steps:
        return min(_per_frame_us(r) for r in steps[0][1]), steps[0][0]
    return None


def breakdown(preset: str, n: int, seconds: float) -> dict[str, Any]:
    """One probed trial: microseconds per relayed frame by category, read gaps, latency."""
    probe = Probe()
    with probe.installed():
        r = _run_ours(preset, n, seconds, "ours", probe)
    frames = max(r["received"], 1)
    r["breakdown"] = probe.breakdown(r["cpu_s"], frames)
    r["detail"] = probe.detail(frames)
    r["calls_per_frame"] = probe.calls_per_frame(frames)
    r["probe_ns"] = probe.overhead_ns()
    r["gap_p99_ms"], r["gap_max_ms"] = probe.gaps()
    r["contended"] = probe.contended(r["cpu_s"])
    return r


@suite("relay")
def relay(ctx: Context) -> list[Row]:
    seconds = 2.0 if ctx.quick else 4.0
    trials = 1 if ctx.quick else 3
    rows: list[Row] = []

    # where a relayed frame's CPU goes, at 1, 16 and 48 performers
    look = load_config(preset="cartoony").chain.total_lookahead_ms()
    lat: dict[int, dict[str, Any]] = {}
    for preset in ("neutral", "cartoony"):
        for n in (1, 16, 48):
            r = breakdown(preset, n, seconds)
            if preset == "cartoony":
                lat[n] = r
            b = r["breakdown"]
            total = sum(b.values())
            cells = ", ".join(f"{k} {b[k]:.0f}" for k in CATEGORIES)
            top = ", ".join(f"{k} {v:.1f}" for k, v in list(r["detail"].items())[:6])
            warn = ("; HOST CONTENTION: the probed methods' wall time exceeded the process CPU, so these are "
                    "inflated and rest is unknown" if r["contended"] else "")
            rows.append(Row("relay", f"{'identity' if preset == 'neutral' else preset}: us per frame, N={n}", total,
                            "us", note=f"{cells} (us/frame; {r['received']}/{r['sent']} frames; "
                            f"{r['calls_per_frame']:.0f} probed calls/frame at {r['probe_ns']:.0f} ns each, in "
                            f"the figures; top: {top}{warn})"))
            if n in (1, 48):
                rows.append(Row("relay", f"{'identity' if preset == 'neutral' else preset}: longest read gap, N={n}",
                                r["gap_max_ms"], "ms", goal="< 20 ms" if n == 48 else None,
                                ok=(r["gap_max_ms"] < 20.0) if n == 48 else None,
                                note=f"p99 {r['gap_p99_ms']:.2f} ms between two reads of the VMC socket (frames "
                                     f"arrive in bursts every 8.3 ms, so an idle loop shows up to that)"))

    # capacity: identity and cartoony, with each sender
    ident_steps = [32] if ctx.quick else [16, 32, 48, 64, 80, 100, 128]
    cart_steps = [16] if ctx.quick else [8, 16, 24, 32, 48, 64, 80, 100]
    cpu_ours: tuple[float, int] | None = None
    for preset, steps, goal in (("neutral", ident_steps, 100), ("cartoony", cart_steps, 64)):
        for sender in SENDERS:
            best, t = _ladder(lambda n, p=preset, s=sender: _run_ours(p, n, seconds, s), steps, trials)
            label = "identity" if preset == "neutral" else preset
            rows.append(Row("relay", f"{label}, {sender} sender: performers without loss", best, "perf",
                            goal=f">= {goal}", ok=best >= goal, note=_describe(t)))
            if preset == "neutral" and sender == "ours":
                cpu_ours = _best_cpu(t, best)

    # the python-osc relay: its capacity, and its CPU per frame against ours
    base_steps = [2] if ctx.quick else [1, 2, 4, 6, 8, 12]
    base, t3 = _ladder(lambda n: asyncio.run(_trial_python_osc(n, seconds)), base_steps, trials)
    rows.append(Row("relay", "python-osc relay (baseline, identity): performers", base, "perf",
                    note=_describe(t3)))
    cpu_base = _best_cpu(t3, base) if base else None
    if cpu_ours and cpu_base:
        ratio = cpu_base[0] / cpu_ours[0]
        rows.append(Row("relay", "relay CPU per frame, identity (vs python-osc relay)", cpu_ours[0], "us",
                        baseline="python-osc", baseline_value=cpu_base[0], ratio=ratio, goal=">= 16x", ok=ratio >= 16,
                        note=f"ours at N={cpu_ours[1]}, python-osc at N={cpu_base[1]}: each at the largest N it "
                             "relays without loss in this run (or its first N when none), CPU per frame relayed"))

    for n in (1, 48):
        r = lat[n]
        rows.append(Row("relay", f"added latency beyond the {look} ms look-ahead, {n} performer(s), p50",
                        r["p50"] * 1000, "ms"))
        rows.append(Row("relay", f"added latency beyond the look-ahead, {n} performer(s), p99", r["p99"] * 1000,
                        "ms", goal="<= 2 ms" if n == 1 else "<= 4 ms",
                        ok=r["p99"] <= (0.002 if n == 1 else 0.004),
                        note="cartoony; arrival of the datagram that completes the frame to the hand-off to the "
                             "socket (the probed trials)"))
    return rows
