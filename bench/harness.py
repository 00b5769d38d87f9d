"""The benchmark's harness: a measured row, the run's context, the suite registry, pinning and printing.

Suites (``bench/chain_cost.py``, ``bench/codec.py``, ``bench/relay.py``, ``bench/mqtt_relay.py``) import
this and register themselves with :func:`suite`; ``bench/run.py`` imports every suite by name, so a suite
that does not import is an error of the run, never a silently missing table.
"""

from __future__ import annotations

import os
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Row", "Context", "suite", "SUITES", "median_us", "pin_one_core", "print_table", "temp_path"]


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


def temp_path(suffix: str) -> str:
    fd, path = tempfile.mkstemp(suffix=suffix)
    os.close(fd)
    return path
