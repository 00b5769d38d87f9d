"""Decoding fairness on one shared VMC port (issue 16, item 10): good performers beside hostile sources.

Four good performers stream 60 fps (a bundle of ``/VMC/Ext/T``, eight bones and ``Blend/Apply`` each
frame, the same layout every frame: the fast path) to one VMC port with ``performer_by = "address"``,
through the neutral relay, while 16 hostile sources send the mix of issue 16 to the same port — arrays
nested 2,000 deep, bundles of 300 messages, bit-flipped frames, random bytes, a quarter each — at a total
rate, each source under the 4,000/s flood limit. The relay runs in this process pinned to one core; the
senders and the receiver run in a child process on the other core (one clock: ``time.monotonic`` is the
system's).

Each good frame carries its performer and frame number in Hips' position (the neutral relay is bit-exact),
so the receiver knows every frame it gets. A row per hostile rate: the good frames lost, and the p99 of
their extra delay — receive time less send time, less the median of that at no hostile traffic in the same
run (the look-ahead, which the neutral chain reserves, is in both). The rate each row names is what the
sender reached. The baseline rows run the same load with fair decoding off (``VmcSource.fair = False``:
every datagram decoded in arrival order, as before issue 16).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import multiprocessing as mp
import os
import random
import socket
import statistics
import struct
import time
from typing import Any

from protocols.osc import codec as osc
from protocols.vmc.codec import BLEND_APPLY, BONE, TIME
from stream_filter.app.service import Service
from stream_filter.config import load_config

from .harness import Context, Row, suite
from .relay import _cpus

GOOD = 4
HOSTILE = 16
FPS = 60.0
BONES = ("Hips", "Spine", "Chest", "Head", "LeftUpperArm", "LeftLowerArm", "RightUpperArm", "RightHand")
#: where a receiver finds Hips' seven floats in the relay's output
HIPS = osc.encode_string(BONE) + osc.encode_string(",sfffffff") + osc.encode_string("Hips")
ID_Y = 1000.0  # Hips' y is ID_Y + performer: no hostile frame has it


def good_frame(k: int, i: int) -> bytes:
    """Frame ``i`` of good performer ``k``: Hips at (i, ID_Y + k, 0) names it."""
    msgs = [osc.encode_message(TIME, [i / FPS])]
    for b, name in enumerate(BONES):
        pos = (float(i), ID_Y + k, 0.0) if b == 0 else (0.01 * b, 0.1, -0.02 * b)
        half = 0.5 * math.sin(0.05 * i + 0.3 * b)
        msgs.append(osc.encode_message(BONE, [name, *pos, math.sin(half) * 0.6, math.sin(half) * 0.8, 0.0,
                                              math.cos(half)]))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)])


def hostile_pool(seed: int = 16, n: int = 400) -> list[bytes]:
    """The hostile mix: nested arrays, 300-message bundles, bit flips, random bytes, a quarter each."""
    r = random.Random(seed)
    deep = osc.encode_string("/VMC/Ext/Thru") + osc.encode_string("," + "[" * 2000 + "]" * 2000)
    big = osc.encode_bundle([osc.encode_message(f"/x/{j}", [j]) for j in range(300)])
    out = []
    for j in range(n):
        kind = j % 4
        if kind == 0:
            out.append(deep)
        elif kind == 1:
            out.append(big)
        elif kind == 2:
            d = bytearray(good_frame(r.randrange(GOOD), r.randrange(10_000)))
            for _ in range(r.randrange(1, 6)):
                d[r.randrange(len(d))] ^= 1 << r.randrange(8)
            out.append(bytes(d))
        else:
            out.append(r.randbytes(r.randrange(1, 1500)))
    r.shuffle(out)
    return out


def _who(d: bytes) -> tuple[int, int] | None:
    at = d.find(HIPS)
    if at < 0:
        return None
    x, y = struct.unpack_from(">2f", d, at + len(HIPS))
    k = int(y - ID_Y)
    return (k, int(x)) if y >= ID_Y and 0 <= k < GOOD else None


def _generator(rate: float, seconds: float, drain_s: float, port_q: Any, recv_port_q: Any, result_q: Any,
               start_evt: Any, cpu: int | None) -> None:
    if cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpu})
    recv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    recv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    recv.bind(("127.0.0.1", 0))
    recv.setblocking(False)
    recv_port_q.put(recv.getsockname()[1])

    def udp() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    good = [udp() for _ in range(GOOD)]
    bad = [udp() for _ in range(HOSTILE)]
    pool = hostile_pool()
    total = int(seconds * FPS)
    # the senders go on for a second after the measured frames, so that those leave the look-ahead as they do
    # while a stream goes on (not when it stops and the look-ahead drains)
    sent_total = total + int(FPS)
    frames = [[good_frame(k, i) for i in range(sent_total)] for k in range(GOOD)]
    relay = ("127.0.0.1", port_q.get(timeout=60))
    start_evt.wait(60)
    sent_at: list[float] = []
    got: dict[tuple[int, int], float] = {}

    def drain() -> None:
        while True:
            try:
                d = recv.recv(65536)
            except BlockingIOError:
                return
            who = _who(d)
            if who is not None and who not in got:
                got[who] = time.monotonic()

    t0 = time.monotonic()
    i = 0
    hostile_sent = 0
    while i < sent_total:
        now = time.monotonic()
        while i < sent_total and t0 + i / FPS <= now:
            sent_at.append(time.monotonic())
            for k, s in enumerate(good):
                s.sendto(frames[k][i], relay)
            i += 1
        due = int((now - t0) * rate) - hostile_sent
        for _ in range(max(0, due)):
            with contextlib.suppress(OSError):
                bad[hostile_sent % HOSTILE].sendto(pool[hostile_sent % len(pool)], relay)
            hostile_sent += 1
        drain()
        time.sleep(0.0005)
    send_s = time.monotonic() - t0
    deadline = time.monotonic() + drain_s
    while time.monotonic() < deadline and sum(j < total for _, j in got) < total * GOOD:
        drain()
        time.sleep(0.002)
    delays = [got[(k, j)] - sent_at[j] for (k, j) in got if j < total]
    result_q.put({"sent": total * GOOD, "received": len(delays), "delays": delays, "hostile": hostile_sent,
                  "rate": hostile_sent / send_s, "send_s": send_s})


async def _trial(rate: float, seconds: float, fair: bool) -> dict[str, Any]:
    relay_cpu, gen_cpu = _cpus()
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    ctx = mp.get_context("spawn")
    port_q, recv_q, res_q, evt = ctx.Queue(), ctx.Queue(), ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_generator, args=(rate, seconds, 4.0, port_q, recv_q, res_q, evt, gen_cpu),
                       daemon=True)
    proc.start()
    recv_port = await asyncio.to_thread(recv_q.get, True, 60)
    cfg = load_config(preset="neutral", extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": [f"127.0.0.1:{recv_port}"], "performer_by": "address"},
        "http": {"listen": ""}, "control": {"osc_listen": ""}, "service": {"stats_s": 0},
    })
    svc = Service(cfg)
    svc.vmc_source.fair = fair
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    await asyncio.sleep(0.2)
    cpu0 = time.process_time()
    port_q.put(svc.endpoints["vmc_in"][0][1])
    evt.set()
    result: dict[str, Any] = await asyncio.to_thread(res_q.get, True, seconds + 90)
    result["cpu_s"] = time.process_time() - cpu0
    result["stats"] = svc.vmc_source.stats()
    svc.stop()
    await task
    await asyncio.to_thread(proc.join, 5)
    return result


def run_trial(rate: float, seconds: float, fair: bool = True) -> dict[str, Any]:
    try:
        import uvloop

        return uvloop.run(_trial(rate, seconds, fair))
    except ImportError:  # pragma: no cover
        return asyncio.run(_trial(rate, seconds, fair))


def _p(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q / 100 * len(xs)))] if xs else float("nan")


@suite("fairness")
def fairness(ctx: Context) -> list[Row]:
    seconds = 3.0 if ctx.quick else 6.0
    rates = [2400, 10000] if ctx.quick else [2400, 4800, 10000]
    rows: list[Row] = []
    calm = run_trial(0, seconds)
    base = statistics.median(calm["delays"]) if calm["delays"] else 0.0
    rows.append(Row("fairness", "no hostile traffic: good frames lost", 100 * (1 - calm["received"] / calm["sent"]),
                    "%", note=f"{calm['received']}/{calm['sent']} frames; median delay {1000 * base:.1f} ms (the "
                              f"reference of the extra delay), p99 {1000 * _p(calm['delays'], 99):.1f} ms"))
    for rate in rates:
        got = {fair: run_trial(rate, seconds, fair) for fair in (True, False)}
        r, b = got[True], got[False]
        lost = 100 * (1 - r["received"] / r["sent"])
        lost_b = 100 * (1 - b["received"] / b["sent"])
        extra = 1000 * (_p(r["delays"], 99) - base)
        extra_b = 1000 * (_p(b["delays"], 99) - base)
        goal = rate <= 10000
        st = r["stats"]
        rows.append(Row("fairness", f"hostile {r['rate']:,.0f}/s: good frames lost", lost, "%", baseline="unfair",
                        baseline_value=lost_b, goal="0" if goal else None, ok=(r["received"] >= r["sent"]) if goal
                        else None, note=f"{r['received']}/{r['sent']} frames (unfair: {b['received']}/{b['sent']}); "
                        f"hostile datagrams dropped over their share {st.get('share', 0):,}, flood "
                        f"{st.get('flood', 0):,}, overflow {st.get('overflow', 0):,}; relay CPU "
                        f"{100 * r['cpu_s'] / r['send_s']:.0f}% of its core"))
        rows.append(Row("fairness", f"hostile {r['rate']:,.0f}/s: good frames' p99 extra delay", extra, "ms",
                        baseline="unfair", baseline_value=extra_b, goal="<= 20 ms" if goal else None,
                        ok=(extra <= 20.0) if goal else None,
                        note=f"max {1000 * (max(r['delays'], default=base) - base):.1f} ms (unfair: p99 "
                             f"{extra_b:.1f} ms, max {1000 * (max(b['delays'], default=base) - base):.1f} ms)"))
    return rows


if __name__ == "__main__":  # ``python -m bench.fairness [--quick]``: this suite alone. The guard matters: the
    # sender runs in a spawned process, which imports this module again (as ``__mp_main__``)
    import sys

    from .run import main

    sys.exit(main(quick="--quick" in sys.argv, only=["fairness"]))
