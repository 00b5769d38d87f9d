"""MQTT relay capacity through a private Mosquitto: N performers, 55 bones at 120 Hz, raw → styled.

The relay (this process, one core) speaks binary frames end to end — no python-osc anywhere on the
path. A child process on the other core publishes the raw frames (paho-mqtt, an independent client) and
counts the styled ones that come back. Mosquitto runs as its own process; its CPU is read from /proc
and reported beside ours.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

from stream_filter.app.service import Service
from stream_filter.config import load_config

from .harness import Context, Row, suite
from .relay import _cpus

FPS = 120.0
ROOT = Path(__file__).resolve().parent.parent


def _proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _publisher(n: int, seconds: float, port: int, ready_q: Any, result_q: Any, go: Any, cpu: int | None) -> None:
    if cpu is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cpu})
    import paho.mqtt.client as paho

    from protocols.pose.codec import encode_frame_binary, encode_hello
    from stream_filter.synthetic import SyntheticPerformer

    perf = SyntheticPerformer(fps=FPS)
    frames = perf.frames(0, 240)
    payloads = [[encode_frame_binary(f"b{k}", i, frames.frame(i % 240)) for i in range(240)] for k in range(n)]
    received = [0]
    sub = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)  # type: ignore[attr-defined]
    sub.on_message = lambda c, u, m: received.__setitem__(0, received[0] + 1)
    sub.connect("127.0.0.1", port)
    sub.subscribe("bench/+/styled", qos=0)
    sub.loop_start()
    pub = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)  # type: ignore[attr-defined]
    pub.connect("127.0.0.1", port)
    pub.loop_start()
    for k in range(n):
        pub.publish(f"bench/b{k}/skeleton", encode_hello(f"b{k}", perf.skeleton, FPS), qos=1, retain=True)
    ready_q.put(True)
    go.wait(60)
    total = int(seconds * FPS)
    import struct

    t0 = time.monotonic()
    for i in range(total):
        for k in range(n):
            p = bytearray(payloads[k][i % 240])
            struct.pack_into("<I", p, 8, i)  # seq must increase across the loop
            pub.publish(f"bench/b{k}/raw", bytes(p), qos=0)
        delay = t0 + (i + 1) / FPS - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    send_s = time.monotonic() - t0
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and received[0] < total * n:
        time.sleep(0.05)
    result_q.put({"sent": total * n, "received": received[0], "send_s": send_s, "total_s": time.monotonic() - t0})
    pub.loop_stop()
    sub.loop_stop()


async def _trial(n: int, seconds: float, broker_port: int, broker_pid: int, relay_cpu: int | None,
                 gen_cpu: int | None) -> dict[str, Any]:
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    cfg = load_config(preset="cartoony", extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": []}, "http": {"listen": ""}, "control": {"osc_listen": ""},
        "service": {"stats_s": 0, "stale_ms": 500},
        "mqtt": {"broker": f"127.0.0.1:{broker_port}", "prefix": "bench", "node_id": "bench", "settle_s": 0.0,
                 "max_queue": 100_000},
    })
    svc = Service(cfg)
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    ctx = mp.get_context("spawn")
    ready_q, res_q, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_publisher, args=(n, seconds, broker_port, ready_q, res_q, go, gen_cpu), daemon=True)
    proc.start()
    await asyncio.to_thread(ready_q.get, True, 60)
    assert svc.mqtt is not None
    deadline = time.monotonic() + 10
    while len(svc.mqtt.owned) < n and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    cpu0, b0 = time.process_time(), _proc_cpu(broker_pid)
    go.set()
    result = await asyncio.to_thread(res_q.get, True, seconds + 60)
    result["cpu_s"] = time.process_time() - cpu0
    result["broker_cpu_s"] = _proc_cpu(broker_pid) - b0
    st = svc.mqtt.link.stats
    result["dropped"] = st.dropped_full + st.dropped_offline + st.dropped_inbound
    svc.stop()
    await task
    proc.join(5)
    return result


@suite("mqtt")
def mqtt_relay(ctx: Context) -> list[Row]:
    sys.path.insert(0, str(ROOT / "tests"))
    from brokers import Broker  # type: ignore[import-not-found]  # the same private broker the tests use

    seconds = 2.0 if ctx.quick else 5.0
    steps = [16] if ctx.quick else [8, 12, 16, 20, 24, 32]
    relay_cpu, gen_cpu = _cpus()
    best = 0
    notes = []
    with Broker() as broker:
        assert broker.proc is not None
        for n in steps:
            try:
                import uvloop

                r = uvloop.run(_trial(n, seconds, broker.port, broker.proc.pid, relay_cpu, gen_cpu))
            except ImportError:  # pragma: no cover
                r = asyncio.run(_trial(n, seconds, broker.port, broker.proc.pid, relay_cpu, gen_cpu))
            span = r["total_s"]
            notes.append(f"N={n}: {r['received']}/{r['sent']}, relay cpu {r['cpu_s'] / span:.0%}, "
                         f"mosquitto cpu {r['broker_cpu_s'] / span:.0%}")
            if r["received"] >= r["sent"]:
                best = n
            else:
                break
    return [Row("mqtt", "cartoony through Mosquitto: performers without loss", best, "perf", goal=">= 16",
                ok=best >= 16, note="; ".join(notes))]
