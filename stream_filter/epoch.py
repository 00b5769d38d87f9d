"""Stream epochs: the ordering state of one stream, and when it starts over. Sans-I/O: arrival times are
handed in.

A stream's frames carry a sender clock — VMC's ``/VMC/Ext/T`` (seconds), the pose schema's ``seq`` (frame
numbers). Frames whose clock does not advance are late or duplicated and are dropped. But a sender that
restarts (a capture app relaunched, a phone reconnecting) starts its clock again from zero, and one stray
value far in the future would otherwise make every later frame look late: ordering state without an end
is a stream that dies for good. So an :class:`Order` decides per frame:

* ``OK`` — the clock advanced;
* ``LATE`` — it went back by less than the restart threshold, or repeated: a reordered or duplicated frame,
  dropped and counted;
* ``RESTART`` — it went back by more than the threshold, or the stream was silent for longer than
  ``gap_s`` (the performer's ``stale_ms``): a new *epoch* begins. The frame is accepted, the ordering
  starts from it, and the caller resets what it holds for the stream (the performer's rate estimate and
  pipeline, a VMC sender's latest-state table), counted as ``restarts``.

A value that cannot be a clock at all (NaN, infinite, absurdly large) is the caller's malformed input and
never reaches the order: see :func:`plausible_time`.
"""

from __future__ import annotations

import enum
import math
from typing import Final

__all__ = ["Verdict", "Order", "plausible_time", "MAX_SENDER_TIME_S", "RESTART_BACK_S", "RESTART_BACK_FRAMES"]

#: a sender-relative time beyond this is no clock (VMC's T is float32: at 1e6 s its step is 1/16 s)
MAX_SENDER_TIME_S: Final = 1e6
#: going back further than this is a sender that restarted, not a reordered frame
RESTART_BACK_S: Final = 1.0
RESTART_BACK_FRAMES: Final = 120


class Verdict(enum.Enum):
    OK = "ok"
    LATE = "late"
    RESTART = "restart"


def plausible_time(t: float) -> bool:
    """Can ``t`` be a sender-relative time in seconds?"""
    return math.isfinite(t) and abs(t) <= MAX_SENDER_TIME_S


class Order:
    """The ordering of one stream's sender clock (see the module docstring). ``back`` is the restart
    threshold in the clock's own units (seconds for T, frames for seq); ``gap_s`` the silence, in arrival
    seconds, after which any value starts a new epoch."""

    __slots__ = ("back", "gap_s", "last", "last_arrival")

    def __init__(self, back: float, gap_s: float) -> None:
        self.back = back
        self.gap_s = gap_s
        self.last: float | None = None
        self.last_arrival = -math.inf

    def peek(self, value: float, arrival: float) -> Verdict:
        """What :meth:`check` would say, without moving the order."""
        last = self.last
        if last is None:
            return Verdict.OK
        if arrival - self.last_arrival > self.gap_s or last - value > self.back:
            return Verdict.RESTART
        return Verdict.OK if value > last else Verdict.LATE

    def check(self, value: float, arrival: float) -> Verdict:
        """Classify one frame's clock value arriving at ``arrival``; ``OK`` and ``RESTART`` move the order
        to it, ``LATE`` leaves it where it was."""
        verdict = self.peek(value, arrival)
        self.last_arrival = arrival
        if verdict is not Verdict.LATE:
            self.last = value
        return verdict

    def reset(self) -> None:
        self.last = None
        self.last_arrival = -math.inf
