"""The benchmark: every performance goal as a row, with its named baseline measured in the same run.

Run with ``make bench`` or ``stream-filter bench [--quick] [--json FILE] [--only SUITE]``. The process is
pinned to one core. Timings on a shared 2-core VM move by tens of percent between runs; medians over
many frames and same-run ratios are what to compare, never an absolute number from another day.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .data import mocap_dir

__all__ = ["Row", "Context", "suite", "main", "SUITES"]



@dataclass
class Row:
    """One measured figure. ``ratio`` is how many times better than ``baseline`` (higher is better)."""

    suite: str
    name: str
    value: float
    unit: str
    baseline: str | None = None
    baseline_value: float | None = None
    ratio: float | None = None
    goal: str | None = None
    ok: bool | None = None
    note: str = ""


@dataclass
class Context:
    quick: bool
    data_dir: Path
    extra: dict[str, Any] = field(default_factory=dict)


SUITES: dict[str, Callable[[Context], list[Row]]] = {}


def suite(name: str) -> Callable[[Callable[[Context], list[Row]]], Callable[[Context], list[Row]]]:
    def register(fn: Callable[[Context], list[Row]]) -> Callable[[Context], list[Row]]:
        SUITES[name] = fn
        return fn

    return register


def median_us(samples_ns: list[int]) -> float:
    return statistics.median(samples_ns) / 1000.0


def pin_one_core() -> str:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return f"pinned to cpu {cpus[-1]} of {len(cpus)}"
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return "not pinned"


def _fmt(v: float | None) -> str:
    if v is None:
        return ""
    if v == 0 or abs(v) >= 100:
        return f"{v:,.0f}"
    if abs(v) >= 10:
        return f"{v:.1f}"
    return f"{v:.2f}"


def print_table(rows: list[Row]) -> None:
    head = f"{'suite':<8} {'measure':<52} {'value':>10} {'unit':<8} {'baseline':>10} {'ratio':>8}  goal"
    print(head)
    print("-" * len(head))
    for r in rows:
        ok = "" if r.ok is None else ("  ok" if r.ok else "  MISSED")
        goal = (r.goal or "") + ok
        print(f"{r.suite:<8} {r.name:<52} {_fmt(r.value):>10} {r.unit:<8} {_fmt(r.baseline_value):>10} "
              f"{(_fmt(r.ratio) + 'x') if r.ratio else '':>8}  {goal}")
        if r.note:
            print(f"{'':<8}   {r.note}")


def main(quick: bool = False, json_path: str | None = None, only: list[str] | None = None) -> int:
    # the suites register themselves on import
    from . import chain_cost  # noqa: F401

    for extra in ("codec", "relay", "mqtt_relay"):  # suites of the later issues
        with contextlib.suppress(ImportError):
            __import__(f"bench.{extra}")
    pinned = pin_one_core()
    ctx = Context(quick=quick, data_dir=mocap_dir())
    info = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "pinning": pinned,
        "quick": quick,
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    print(f"stream-filter benchmark ({'quick' if quick else 'full'}) — python {info['python']}, numpy "
          f"{info['numpy']}, {info['cpus']} cpus, {pinned}")
    print("figures on a shared VM vary between runs; compare the ratios, which are measured side by side\n")
    rows: list[Row] = []
    for name, fn in SUITES.items():
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        got = fn(ctx)
        rows += got
        print(f"[{name}: {len(got)} rows in {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    print_table(rows)
    if json_path:
        Path(json_path).write_text(json.dumps({"info": info, "rows": [asdict(r) for r in rows]}, indent=2))
        print(f"\nwrote {json_path}")
    return 0


def temp_path(suffix: str) -> str:
    fd, path = tempfile.mkstemp(suffix=suffix)
    os.close(fd)
    return path
