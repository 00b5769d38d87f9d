"""The architecture rules that are cheap to check: the core does no I/O; filters have neutral defaults."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from stream_filter.filters import DEFAULT_ORDER, FILTERS
from stream_filter.synthetic import SyntheticPerformer

CORE = Path(__file__).resolve().parent.parent / "stream_filter"
IO_MODULES = {"socket", "asyncio", "selectors", "ssl", "http", "urllib", "websockets", "aiomqtt", "pythonosc",
              "time", "threading", "subprocess"}
# the composition root and the command line may do I/O; nothing else in the core
EDGE = {"service.py", "cli.py", "control.py", "access.py", "logs.py", "replay.py", "vmc.py", "ws.py", "mqtt.py"}


def test_core_modules_import_no_io_or_clock() -> None:
    offenders = []
    for path in CORE.rglob("*.py"):
        if path.name in EDGE:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module.split(".")[0]]
            offenders += [f"{path.relative_to(CORE)}: {n}" for n in names if n in IO_MODULES]
    assert offenders == []


def test_default_order_covers_every_filter() -> None:
    assert set(DEFAULT_ORDER) == set(FILTERS)


def test_synthetic_performer_is_deterministic_and_well_formed() -> None:
    a = SyntheticPerformer(fps=60.0).frames(100, 50)
    b = SyntheticPerformer(fps=60.0).frames(0, 200)[100:150]
    assert np.array_equal(a.data, b.data)
    assert a.layout.skeleton.n_joints == 55
    assert np.allclose(np.linalg.norm(a.rot, axis=-1), 1.0)
    assert a.curves.min() >= 0 and a.curves.max() <= 1
