"""Fault boundaries: an unexpected exception in one performer, connection or sink stays there.

Bad input is expected and has its own accounting (``malformed``, ``dropped``, ``late``…). What this module
is for is the *unexpected*: a bug that one odd packet, message or command reaches. The rule is that no such
exception ever travels from the component that raised it into the code that called it — a sink's failure
must not end the source that fed it, and nothing may reach the service's TaskGroup, which would stop the
show. Every source loop and every sink call sits inside ``try … except Exception`` and hands what it
caught to :meth:`Faults.record`, which

* counts it by component (``stream_filter_internal_errors_total{component}`` in ``/metrics``),
* logs it with its traceback the first time a given (component, exception type, raising line) is seen —
  a bug is worth one traceback, not one per frame — and afterwards at most one line per ``interval`` with
  the count,

and the caller then resets the performer or connection involved (its own business: a pipeline rebuilt,
a decoder forgotten, a socket closed) and carries on. ``try`` costs nothing in CPython 3.11 until
something raises, so the boundaries sit directly on the hot path.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable
from typing import Final

from .logs import get_logger

__all__ = ["Faults"]

#: distinct (component, type, line) signatures remembered for the once-with-traceback rule
MAX_SIGNATURES: Final = 1024


class Faults:
    """Counts and logs unexpected exceptions caught at a fault boundary (see the module docstring)."""

    def __init__(self, clock: Callable[[], float], logger: logging.Logger | None = None,
                 interval: float = 5.0) -> None:
        self.logger = logger or get_logger("faults")
        self.interval = interval
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._seen: set[tuple[str, str, str]] = set()
        self._last_line: dict[str, float] = {}
        self._quiet: dict[str, int] = {}

    def stats(self) -> dict[str, int]:
        """Component → unexpected exceptions caught."""
        return dict(self.counts)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def record(self, component: str, exc: BaseException, context: str = "") -> None:
        """Count ``exc`` against ``component`` and log it (see the module docstring). Never raises."""
        self.counts[component] = self.counts.get(component, 0) + 1
        tb = exc.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        where = f"{tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}" if tb is not None else "?"
        sig = (component, type(exc).__name__, where)
        what = f"{component}{' ' + context if context else ''}"
        if sig not in self._seen:
            if len(self._seen) >= MAX_SIGNATURES:
                self._seen.clear()
            self._seen.add(sig)
            self.logger.error("internal error in %s (reset; everything else goes on): %s: %s\n%s", what,
                              type(exc).__name__, exc, "".join(traceback.format_exception(exc)).rstrip())
            self._last_line[component] = self.clock()
            return
        now = self.clock()
        if now - self._last_line.get(component, -1e300) < self.interval:
            self._quiet[component] = self._quiet.get(component, 0) + 1
            return
        more = self._quiet.pop(component, 0)
        self._last_line[component] = now
        self.logger.error("internal error in %s again: %s: %s%s", what, type(exc).__name__, exc,
                          f" (and {more} more in the last {self.interval:g} s)" if more else "")
