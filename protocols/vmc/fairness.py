"""Fair decoding on a shared port: what the general decoder spends its time on when many sources send to one
listener. Pure: no clock, no sockets; times and measurements are handed in.

Theory of operation
-------------------
A datagram in a layout its source sent before is decoded on the fast path for next to nothing
(:meth:`~protocols.vmc.decode.VmcDecoder.fast`). Everything else — a source's first datagram, a new layout,
pass-through messages, anything malformed — needs the general decoder, which costs about 10 µs a message
plus more per byte of arguments: a bundle of 300 messages a few milliseconds, one 64 KiB datagram tens.
Sixteen sources sending such datagrams faster than a core decodes them delayed every good frame on the
port by seconds and lost a sixth of them (issue 16). So the VMC source runs the fast-path datagrams of a
loop turn first, in order, and asks :class:`DecodeShares` which of the rest the general decoder may take.

*Standing.* A source is **innocent** until the general decoder has seen a datagram of it fail (malformed,
or messages of the wrong types) or decode into something it will have to decode again (not a layout the
fast path can learn: pass-through messages); it is **trusted** again once it has had
:data:`TRUSTED_HITS` fast-path hits, a share of at least :data:`TRUSTED_SHARE` and no such datagram for
:data:`CLEAN_S`. Innocent and trusted sources are *in good standing*: every datagram of theirs is decoded
(a performer that joins, or shows a new layout, is never turned away), charged to the budget below, which
may go into debt for them. The others share what is left.

*The budget.* The others' general decoding is a token bucket of wall-clock time — measured by the caller
around each decode, so a slower or busier host gets fewer decodes, not a larger part of its core spent on
them — at most :data:`BURST` at once, refilled at a rate that follows the listener's backlog: while the
kernel holds more than :data:`BEHIND_BYTES` unread for the port, the relay is falling behind and the
rate halves (down to :data:`RATE_MIN`); while it keeps up, the rate climbs back to :data:`RATE_MAX` over
:data:`RECOVER_S`. A datagram's time is predicted before it is decoded (:func:`estimate_cost`, a count
known without decoding, times what a unit of it has taken lately on this host), so an expensive one is
refused before it costs anything; a full bucket takes any one datagram (into debt), so a source alone on a
quiet port is not refused for its size. What does not fit is dropped, counted as ``share``; a datagram of more
than :data:`MAX_COST` is never decoded, whoever sends it (``costly``).

*The share* of each source, in (0, 1], orders the turn's general-path datagrams — weighted fair queueing:
the source that spent least lately (:data:`HALF_LIFE_S`) for its share goes first — so when the budget runs
out it runs out for the sources that took most for their share. The share halves with each datagram that
fails, shrinks by a fifth with each that decodes but will need the general decoder again (down to
:data:`GENERAL_FLOOR`: a sender of pass-through messages is no attacker), and grows back with each
fast-path hit and each layout learnt. A new source starts at :data:`NEW_SHARE`.

The fast path pays nothing for this: its hits are counted by the source's decoder anyway, and folded into
the share the next time the source needs the general decoder. Sources are remembered in a bounded table
(:data:`MAX_SOURCES`, the longest known forgotten first).
"""

from __future__ import annotations

import enum
from collections import OrderedDict
from collections.abc import Hashable
from typing import Final

__all__ = ["DecodeShares", "Standing", "Outcome", "Admission", "estimate_cost", "RATE_MAX", "RATE_MIN", "BURST",
           "BEHIND_BYTES", "RECOVER_S", "MAX_COST", "UNIT_S", "NEW_SHARE", "GENERAL_FLOOR", "MIN_SHARE",
           "TRUSTED_SHARE", "TRUSTED_HITS", "CLEAN_S", "HALF_LIFE_S", "MAX_SOURCES"]

#: the budget for sources not in good standing: at most this fraction of the wall-clock time ...
RATE_MAX: Final = 0.05
#: ... at least this while the relay is behind ...
RATE_MIN: Final = 0.002
#: ... and at most this many seconds at once
BURST: Final = 0.010
#: how far sources in good standing may take the budget into debt (seconds)
MAX_DEBT: Final = 1.0
#: unread bytes in the kernel's queue for the port (the kernel's accounting: a small datagram takes about
#: 2 KiB) beyond which the relay is behind; and how long the rate takes to climb back once it is not
BEHIND_BYTES: Final = 256 * 1024
RECOVER_S: Final = 5.0
#: the most :func:`estimate_cost` a datagram may have to be decoded at all (about 2,000 messages, or 40 KB
#: of arguments: tens of milliseconds of the general decoder)
MAX_COST: Final = 20_000
#: seconds a unit of :func:`estimate_cost` is taken to cost before anything was measured, and the bounds of
#: what the measurements may make of it
UNIT_S: Final = 1e-6
UNIT_BOUNDS: Final = (1e-8, 1e-4)
NEW_SHARE: Final = 0.5
#: a source whose datagrams decode but need the general decoder each time shrinks no further than this
GENERAL_FLOOR: Final = 1 / 8
MIN_SHARE: Final = 1 / 256
#: trusted: a share at least this, after at least this many fast-path hits, and no datagram that failed or
#: needed the general decoder again for this long
TRUSTED_SHARE: Final = 0.75
TRUSTED_HITS: Final = 16
CLEAN_S: Final = 5.0
#: the share one fast-path hit and one layout learnt give back
HIT_GAIN: Final = 1 / 64
LEARN_GAIN: Final = 1 / 8
#: how long what a source spent counts for its place in the queue
HALF_LIFE_S: Final = 1.0
MAX_SOURCES: Final = 4096


def estimate_cost(data: bytes) -> int:
    """What the general decoder would spend on ``data``, in units of roughly a microsecond on the reference
    VM (from above): about 10 a message (each type-tag string starts with a comma) and half a unit a byte
    (arguments, strings, nesting), however the datagram is built. Two passes in C over the bytes."""
    return 10 + 10 * data.count(b",") + (len(data) >> 1)


class Outcome(enum.Enum):
    FAILED = "failed"  # malformed, or messages of the wrong types
    GENERAL = "general"  # decoded, and will need the general decoder again
    LEARNED = "learned"  # decoded, and its layout learnt: the next one takes the fast path


class Admission(enum.Enum):
    DECODE = "decode"
    SHARE = "share"  # the budget ran out before this source's turn
    COSTLY = "costly"  # more than any one datagram may cost


class Standing:
    """One source's share, what it spent lately, and whether it is in good standing."""

    __slots__ = ("bad_at", "dropped", "hits", "seen", "share", "spent", "stamp")

    def __init__(self, now: float) -> None:
        self.share = NEW_SHARE
        self.spent = 0.0  # seconds of general decoding lately (decays with HALF_LIFE_S)
        self.stamp = now
        self.hits = 0  # fast-path hits folded in, in all
        self.seen = 0  # the decoder's hit count when last folded
        self.dropped = 0
        self.bad_at: float | None = None  # the last datagram that failed or needed the general decoder again

    def good(self, now: float) -> bool:
        """In good standing: innocent, or trusted again."""
        bad = self.bad_at
        return bad is None or (now - bad >= CLEAN_S and self.share >= TRUSTED_SHARE and self.hits >= TRUSTED_HITS)

    def key(self, now: float) -> float:
        """Its place in the queue: what it spent lately for its share (lowest first)."""
        if now > self.stamp:
            self.spent *= 0.5 ** ((now - self.stamp) / HALF_LIFE_S)
            self.stamp = now
        return self.spent / self.share


class DecodeShares:
    """The budget and the sources' standing (see the module docstring). Seconds throughout."""

    def __init__(self, rate_max: float = RATE_MAX, burst: float = BURST) -> None:
        self.rate_max = rate_max
        self.rate = rate_max
        self.burst = burst
        self.tokens = burst
        self.stamp: float | None = None
        self.unit_s = UNIT_S  # seconds per estimated unit, as measured lately
        self.behind = False
        self._cut_at = -1.0
        self._sources: OrderedDict[Hashable, Standing] = OrderedDict()

    def __len__(self) -> int:
        return len(self._sources)

    def standing(self, source: Hashable, now: float, fast_hits: int = 0) -> Standing:
        """The source's standing, with the fast-path hits its decoder counted since last time (``fast_hits``:
        the decoder's running total) folded into its share."""
        st = self._sources.get(source)
        if st is None:
            if len(self._sources) >= MAX_SOURCES:
                self._sources.popitem(last=False)  # the longest known (it comes back innocent, but only after
                # thousands of other sources: a spray that wipes its record has cost that many decodes)
            st = self._sources[source] = Standing(now)
            st.seen = fast_hits
        new = fast_hits - st.seen if fast_hits >= st.seen else fast_hits  # (a new decoder counts from 0)
        if new:
            st.hits += new
            st.share = min(1.0, st.share + new * HIT_GAIN)
        st.seen = fast_hits
        return st

    def refill(self, now: float) -> float:
        """The budget left at ``now`` (seconds; below zero while in debt)."""
        if self.stamp is None:
            self.stamp = now
        elif now > self.stamp:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
        return self.tokens

    def pressure(self, backlog: int | None, now: float) -> None:
        """How far the reader is behind (bytes unread in the kernel's queue; ``None``: unknown), once a turn:
        behind, the rate halves (at most every 20 ms) and what is left goes; keeping up, it climbs back."""
        self.refill(now)
        if backlog is not None and backlog > BEHIND_BYTES:
            self.behind = True
            if now - self._cut_at >= 0.02:
                self._cut_at = now
                self.rate = max(RATE_MIN, self.rate * 0.5)
                self.tokens = min(self.tokens, 0.0)
        else:
            if self.behind:
                self.behind = False
                self._cut_at = now
            dt = now - self._cut_at
            if self.rate < self.rate_max and dt > 0:
                self.rate = min(self.rate_max, self.rate + self.rate_max * dt / RECOVER_S)
                self._cut_at = now

    def admit(self, st: Standing, data: bytes, now: float) -> tuple[Admission, int]:
        """May the general decoder take ``data`` from this source now? With the datagram's estimated cost
        (:func:`estimate_cost`; 0 when it was not needed). If it may, the caller decodes it and reports the
        time it took with :meth:`spent`."""
        left = self.refill(now)
        good = st.good(now)
        if left <= 0.0 and not good:  # nothing to spend: no need to look at the datagram (a flood's case)
            st.dropped += 1
            return Admission.SHARE, 0
        cost = estimate_cost(data)
        if cost > MAX_COST:
            verdict = Admission.COSTLY
        elif (left > -MAX_DEBT) if good else (left >= min(cost * self.unit_s, self.burst)):  # a full bucket
            # takes any datagram up to MAX_COST (and goes into debt): a source alone on a quiet port is served
            return Admission.DECODE, cost
        else:
            verdict = Admission.SHARE
        st.dropped += 1
        return verdict, cost

    def spent(self, st: Standing, cost: int, seconds: float, what: Outcome, now: float) -> None:
        """The general decoder took ``seconds`` on a datagram of ``cost`` from this source, with this outcome:
        the budget pays, the prediction learns, the source's standing follows."""
        self.tokens = max(-MAX_DEBT, self.tokens - seconds)
        st.key(now)
        st.spent += seconds
        if cost > 0 and seconds > 0:
            lo, hi = UNIT_BOUNDS
            self.unit_s = min(hi, max(lo, 0.9 * self.unit_s + 0.1 * seconds / cost))
        if what is Outcome.FAILED:
            st.share = max(MIN_SHARE, st.share * 0.5)
            st.bad_at = now
        elif what is Outcome.GENERAL:
            if st.share > GENERAL_FLOOR:
                st.share = max(GENERAL_FLOOR, st.share * 0.8)
            st.bad_at = now
        else:
            st.share = min(1.0, st.share + LEARN_GAIN)
