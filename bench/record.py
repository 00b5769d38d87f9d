"""Recording's cost: the relay's CPU per frame with 8 performers at 120 Hz through the neutral chain, recording
every performer (raw and styled takes) against the same without recording, in the same run.

The relay process is pinned to one core and the load generator to the other (bench/relay.py's harness);
the take writer is a process of its own (it formats the BVH text), so its CPU is reported beside the relay's,
not in it: the goal is about what recording costs the relay (the tap copies rows and hands batches over).
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from stream_filter.app.service import Service
from stream_filter.config import load_config
from stream_filter.control import Command

from .harness import Context, Row, suite
from .relay import _cpus, _Load

PERFORMERS = 8
#: the neutral chain: a stylising chain for 8 performers at 120 Hz saturates the relay's core on this VM
#: class, and a saturated relay's CPU per frame says nothing about what recording adds
PRESET = "neutral"


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc), 0 when it cannot be read."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


async def _trial(record: bool, seconds: float, folder: str) -> dict[str, Any]:
    relay_cpu, gen_cpu = _cpus()
    if relay_cpu is not None:
        os.sched_setaffinity(0, {relay_cpu})
    load = await asyncio.to_thread(_Load, "ours", PERFORMERS, seconds, gen_cpu)  # first: its port is a target
    cfg = load_config(preset=PRESET, extra={
        "vmc": {"listen": ["127.0.0.1:0"], "targets": [f"127.0.0.1:{load.recv_port}"], "performer_by": "address",
                "rate_limit": 0},
        "http": {"listen": ""}, "control": {"osc_listen": ""}, "service": {"stats_s": 0, "stale_ms": 500},
        "record": {"dir": folder},
    })
    svc = Service(cfg)
    task = asyncio.create_task(svc.run())
    await svc.wait_ready(task)
    if record:  # every performer, from its first frame
        svc.controller.run("bench", "bench", Command("record", None, on=True))
        await asyncio.sleep(2.0)  # the writer process starts (spawn) before the clock does
    writer = svc.recorder._proc.pid if svc.recorder._proc is not None else None
    if writer is not None and gen_cpu is not None:  # it inherited the relay's pinned core: off it
        os.sched_setaffinity(writer, {gen_cpu})
    cpu0 = time.process_time()
    w0 = _proc_cpu(writer) if writer else 0.0
    load.go(svc.endpoints["vmc_in"][0][1])
    result = await asyncio.to_thread(load.result)
    cpu = time.process_time() - cpu0
    wcpu = (_proc_cpu(writer) - w0) if writer else 0.0
    takes = dict(svc.recorder.counts)
    # frames the relay stylised and handed on (the hub's count: what the generator got back is in "received")
    result["relayed"] = sum(p.counters.frames_out for p in svc.hub.performers.values())
    svc.stop()
    await task
    result.update(cpu_s=cpu, writer_cpu_s=wcpu, takes=takes)
    return result


def _run(record: bool, seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="sf-bench-takes-") as folder:
        try:
            import uvloop

            return uvloop.run(_trial(record, seconds, folder))
        except ImportError:  # pragma: no cover
            return asyncio.run(_trial(record, seconds, folder))


@suite("record")
def record(ctx: Context) -> list[Row]:
    seconds = 3.0 if ctx.quick else 8.0
    reps = 1 if ctx.quick else 3
    plain: list[float] = []
    rec: list[float] = []
    writer: list[float] = []
    lost = []
    for _ in range(reps):  # interleaved, so drift on a shared VM hits both alike
        a = _run(False, seconds)
        b = _run(True, seconds)
        plain.append(1e6 * a["cpu_s"] / max(a["relayed"], 1))
        rec.append(1e6 * b["cpu_s"] / max(b["relayed"], 1))
        writer.append(1e6 * b["writer_cpu_s"] / max(b["relayed"], 1))
        lost.append((a["sent"] - a["relayed"], b["sent"] - b["relayed"], b["takes"]["frames_dropped"]))
    p, r = sorted(plain)[len(plain) // 2], sorted(rec)[len(rec) // 2]
    added = (r - p) / p * 100.0 if p else float("nan")
    note = (f"{PERFORMERS} performers at 120 Hz, {PRESET}; per run (not recording / recording us per frame): "
            + ", ".join(f"{x:.0f}/{y:.0f}" for x, y in zip(plain, rec, strict=True))
            + f"; frames lost (plain, recording, not queued): {lost}")
    return [
        Row("record", f"relay CPU per frame, {PERFORMERS} performers at 120 Hz, not recording", p, "us"),
        Row("record", f"relay CPU per frame, {PERFORMERS} performers at 120 Hz, recording every performer", r, "us",
            baseline="not recording", baseline_value=p, ratio=p / r if r else None, goal="<= +10%",
            ok=added <= 10.0, note=f"{added:+.1f}%; " + note),
        Row("record", "take writer process CPU per frame (formatting the BVH text, another core)",
            sorted(writer)[len(writer) // 2], "us", note="not in the relay's figure above"),
    ]
