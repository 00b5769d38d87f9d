"""Garbage collection while the service runs: no long pause in reading the sockets.

A full (generation 2) collection walks every tracked object in the process — after importing numpy,
websockets and the rest, a few hundred thousand — and on this machine class takes tens of milliseconds,
during which no datagram is read. Once the service is up, :func:`settle` collects once and
:func:`gc.freeze` moves everything that exists into the permanent generation, which collections skip: what
start-up built (modules, configs, templates) is never walked again. Collections then walk only what was
made since — frames in flight, a performer's pipeline — and the young generation is collected less often
(a raised threshold: the relay's per-frame objects die by reference counting, so a young collection
finds little). :func:`release` undoes it when the service stops (so a process that runs several
services, like the tests, does not keep every frozen object forever).
"""

from __future__ import annotations

import gc
import threading
from typing import Final

__all__ = ["settle", "release", "THRESHOLDS"]

#: young-generation threshold and the two older ones while a service runs (CPython's default: 700, 10, 10)
THRESHOLDS: Final = (20_000, 20, 20)

_lock = threading.Lock()
_active = 0
_saved: tuple[int, int, int] | None = None


def settle() -> None:
    """After start-up: collect, freeze what exists, raise the thresholds. Nested calls are counted."""
    global _active, _saved
    with _lock:
        _active += 1
        if _active > 1:
            return
        _saved = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(*THRESHOLDS)


def release() -> None:
    """The service stopped: thresholds back, the frozen objects collectable again (after the last one)."""
    global _active, _saved
    with _lock:
        if _active == 0:
            return
        _active -= 1
        if _active:
            return
        saved, _saved = _saved, None
    gc.unfreeze()
    if saved is not None:
        gc.set_threshold(*saved)
