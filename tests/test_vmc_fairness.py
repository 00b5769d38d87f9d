"""Fair decoding on a shared VMC port (issue 16, item 10): the pure policy (protocols/vmc/fairness.py) on a
clock of our own, then the VMC source on real UDP sockets with good performers beside hostile sources."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import socket
import statistics
import struct
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from netutil import running_service

from protocols.osc import codec as osc
from protocols.vmc import fairness as fair
from protocols.vmc.codec import BLEND_APPLY, BONE, TIME, VmcDecoder
from protocols.vmc.fairness import Admission, DecodeShares, Outcome

FRAME = osc.encode_bundle([osc.encode_message(TIME, [1.0]),
                           osc.encode_message(BONE, ["Hips", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
                           osc.encode_message(BLEND_APPLY)])
BIG = osc.encode_bundle([osc.encode_message(f"/x/{j}", [j]) for j in range(300)])


def _fail(shares: DecodeShares, src: object, now: float, seconds: float = 1e-4) -> fair.Standing:
    s = shares.standing(src, now)
    verdict, cost = shares.admit(s, FRAME, now)
    if verdict is Admission.DECODE:
        shares.spent(s, cost, seconds, Outcome.FAILED, now)
    return s


# -- the policy ------------------------------------------------------------------------------------------
def test_the_cost_estimate_grows_with_messages_and_bytes() -> None:
    one = osc.encode_message("/x", [1])
    assert fair.estimate_cost(BIG) > 20 * fair.estimate_cost(FRAME) > 20 * fair.estimate_cost(one)
    assert fair.estimate_cost(b"\x00" * 4000) > fair.estimate_cost(b"\x00" * 40)


def test_a_new_source_is_always_decoded_and_one_that_fails_loses_half_its_share_each_time() -> None:
    shares = DecodeShares()
    s = shares.standing("bad", 0.0)
    assert s.good(0.0) and s.share == fair.NEW_SHARE
    shares.tokens = -0.5  # the budget deep in debt: an innocent source is decoded all the same
    assert shares.admit(s, FRAME, 0.0)[0] is Admission.DECODE
    shares.tokens = fair.BURST
    for k in range(1, 12):
        _fail(shares, "bad", 0.001 * k)
        assert s.share == max(fair.MIN_SHARE, fair.NEW_SHARE * 0.5**k)
    assert not s.good(0.02)


def test_a_source_that_needs_the_general_decoder_each_time_shrinks_to_a_floor_only() -> None:
    shares = DecodeShares()
    s = shares.standing("thru", 0.0)
    for k in range(50):
        shares.spent(s, 100, 1e-5, Outcome.GENERAL, 0.01 * k)
    assert s.share == fair.GENERAL_FLOOR and not s.good(0.5)
    shares.spent(s, 100, 1e-5, Outcome.LEARNED, 0.6)
    assert s.share > fair.GENERAL_FLOOR


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-5, 0.02), st.floats(1e-6, 0.01)), min_size=1, max_size=400))
def test_sources_not_in_good_standing_never_get_more_than_the_budget(steps: list[tuple[float, float]]) -> None:
    """Whatever the datagrams cost and however they come, what the general decoder spends on sources that
    failed is at most a full bucket, the rate times the time, and one datagram over (the debt it may leave)."""
    shares = DecodeShares()
    now = 0.0
    bad = _fail(shares, "bad", now)
    spent = 0.0
    longest = 0.0
    for gap, seconds in steps:
        now += gap
        verdict, cost = shares.admit(bad, FRAME, now)
        if verdict is Admission.DECODE:
            shares.spent(bad, cost, seconds, Outcome.FAILED, now)
            spent += seconds
            longest = max(longest, seconds)
    assert spent <= fair.BURST + fair.RATE_MAX * now + longest + 1e-12


def test_a_full_bucket_takes_one_datagram_larger_than_itself() -> None:
    """A source alone on a quiet port with a big datagram of pass-through messages: decoded (the bucket
    goes into debt), not refused for its size — but the next one waits for the bucket to fill again."""
    shares = DecodeShares()
    s = shares.standing("thru", 0.0)
    shares.spent(s, 100, 1e-5, Outcome.GENERAL, 0.0)
    shares.unit_s = 10 * fair.BURST / fair.estimate_cost(BIG)  # predicted at ten buckets
    shares.tokens = fair.BURST
    verdict, cost = shares.admit(s, BIG, 0.001)
    assert verdict is Admission.DECODE
    shares.spent(s, cost, 3 * fair.BURST, Outcome.GENERAL, 0.001)
    assert shares.admit(s, BIG, 0.002)[0] is Admission.SHARE
    assert s.dropped == 1


def test_a_datagram_over_the_cost_limit_is_never_decoded_whoever_sends_it() -> None:
    shares = DecodeShares()
    huge = osc.encode_bundle([osc.encode_message("/z", [])] * 5000)
    assert fair.estimate_cost(huge) > fair.MAX_COST
    s = shares.standing("new", 0.0)
    assert shares.admit(s, huge, 0.0)[0] is Admission.COSTLY and s.dropped == 1


def test_falling_behind_halves_the_rate_down_to_a_floor_and_keeping_up_restores_it() -> None:
    shares = DecodeShares()
    now = 0.0
    for _ in range(40):
        now += 0.021
        shares.pressure(fair.BEHIND_BYTES + 1, now)
        assert shares.refill(now) <= 0.0  # behind: nothing left for the others
    assert shares.rate == fair.RATE_MIN
    for _ in range(int(fair.RECOVER_S / 0.1) + 2):
        now += 0.1
        shares.pressure(0, now)
    assert shares.rate == fair.RATE_MAX
    shares.pressure(None, now + 1)  # unknown backlog: as keeping up
    assert shares.rate == fair.RATE_MAX


def test_a_source_that_mends_its_ways_is_trusted_again() -> None:
    shares = DecodeShares()
    s = _fail(shares, "x", 0.0)
    s = shares.standing("x", 1.0, fast_hits=fair.TRUSTED_HITS)  # then only fast-path datagrams
    assert not s.good(1.0)
    s = shares.standing("x", fair.CLEAN_S + 0.1, fast_hits=200)
    assert s.share >= fair.TRUSTED_SHARE and s.good(fair.CLEAN_S + 0.1)


def test_the_queue_serves_the_source_that_spent_least_for_its_share_first() -> None:
    shares = DecodeShares()
    a, b = shares.standing("a", 0.0), shares.standing("b", 0.0)
    shares.spent(a, 10, 1e-3, Outcome.FAILED, 0.0)
    shares.spent(b, 10, 1e-3, Outcome.LEARNED, 0.0)
    before = a.key(0.0)
    assert b.key(0.0) < before
    assert a.key(10.0) < 1e-3 * before  # what it spent fades (HALF_LIFE_S)


def test_the_table_of_sources_is_bounded() -> None:
    shares = DecodeShares()
    for k in range(fair.MAX_SOURCES + 100):
        shares.standing(("127.0.0.1", k), 0.0)
    assert len(shares) == fair.MAX_SOURCES


# -- the VMC source on real sockets ----------------------------------------------------------------------
GOOD = 3
HOSTILE = 8
FPS = 60.0
ID_Y = 1000.0  # Hips' y is ID_Y + performer


def _good_frame(k: int, i: int) -> bytes:
    """Frame ``i`` of good performer ``k``: Hips at (i, ID_Y + k, 0) names it (the neutral relay is bit-exact)."""
    msgs = [osc.encode_message(TIME, [i / FPS])]
    for b, name in enumerate(("Hips", "Spine", "Chest", "Head")):
        pos = (float(i), ID_Y + k, 0.0) if b == 0 else (0.0, 0.1, 0.0)
        half = 0.5 * math.sin(0.05 * i + 0.3 * b)
        msgs.append(osc.encode_message(BONE, [name, *pos, 0.0, math.sin(half), 0.0, math.cos(half)]))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)])


HIPS = osc.encode_string(BONE) + osc.encode_string(",sfffffff") + osc.encode_string("Hips")


def _hostile_pool(seed: int = 16) -> list[bytes]:
    """Issue 16's mix: arrays nested 2,000 deep, 300-message bundles, bit-flipped frames, random bytes."""
    r = random.Random(seed)
    deep = osc.encode_string("/VMC/Ext/Thru") + osc.encode_string("," + "[" * 2000 + "]" * 2000)
    out = []
    for j in range(200):
        if j % 4 == 0:
            out.append(deep)
        elif j % 4 == 1:
            out.append(BIG)
        elif j % 4 == 2:
            d = bytearray(_good_frame(r.randrange(GOOD), r.randrange(1000)))
            for _ in range(r.randrange(1, 6)):
                d[r.randrange(len(d))] ^= 1 << r.randrange(8)
            out.append(bytes(d))
        else:
            out.append(r.randbytes(r.randrange(1, 1500)))
    return out


class _Timed:
    """The relay's output with its arrival times, on a thread of its own (what a receiver sees, not when
    the event loop gets round to it)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.got: dict[tuple[int, int], float] = {}
        self.order: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                d = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            at = d.find(HIPS)
            if at >= 0:
                x, y = struct.unpack_from(">2f", d, at + len(HIPS))
                if y >= ID_Y:
                    who = (int(y - ID_Y), int(x))
                    self.order.append(who)
                    self.got.setdefault(who, time.monotonic())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def _hostile(to: tuple[str, int], rate: float, stop: threading.Event, sent: list[int]) -> None:
    """The hostile sources, at up to ``rate`` datagrams/s in all; ``sent`` gets what they did send."""
    socks = []
    for _ in range(HOSTILE):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    pool = _hostile_pool()
    n = 0
    t0 = time.monotonic()
    while not stop.is_set():
        due = int((time.monotonic() - t0) * rate)
        while n < due:
            with contextlib.suppress(OSError):  # a full send buffer: that one is not sent
                socks[n % HOSTILE].sendto(pool[n % len(pool)], to)
            n += 1
        time.sleep(0.002)
    sent.append(n)
    for s in socks:
        s.close()


async def _paced(socks: list[socket.socket], to: tuple[str, int], frames: int, first: int) -> list[float]:
    sent_at = []
    start = time.monotonic()
    for i in range(first, first + frames):
        sent_at.append(time.monotonic())
        for k, s in enumerate(socks):
            s.sendto(_good_frame(k, i), to)
        await asyncio.sleep(max(0.0, start + (i - first + 1) / FPS - time.monotonic()))
    return sent_at


def _costliest_decode_s() -> float:
    """What the general decoder takes, on this host and now, for the costliest datagram of the hostile mix
    (the unit the relay's extra delay is measured in)."""
    dec = VmcDecoder()
    dec.decode(BIG)
    t0 = time.perf_counter()
    for _ in range(10):
        dec.decode(BIG)
    return (time.perf_counter() - t0) / 10


@pytest.mark.timeout(180)
async def test_good_performers_on_a_shared_port_lose_nothing_beside_hostile_sources(
        caplog: pytest.LogCaptureFixture) -> None:
    """Three good performers and eight hostile sources on one port (performer_by = address), at 1,500
    hostile datagrams/s — an eighth of what a core could decode of them if they were frames, and more
    than it decodes of this mix: without fair decoding the good frames wait seconds behind them, and are
    lost once the socket's queue is full. Every good frame comes out, once and in order; their delay
    beyond what they had with no hostile traffic (the first phase of the same run) is a few of the
    costliest hostile decodes (measured here) at most; the hostile sources are counted and named."""
    caplog.set_level(logging.WARNING)
    rx = _Timed()
    calm_n, busy_n = 150, 180
    try:
        async with running_service("neutral", targets=[f"127.0.0.1:{rx.sock.getsockname()[1]}"],
                                   vmc={"performer_by": "address"}, http=False) as svc:
            to = svc.endpoints["vmc_in"][0]
            socks = []
            for _ in range(GOOD):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                socks.append(s)
            calm_at = await _paced(socks, to, calm_n, 0)
            stop, sent = threading.Event(), []
            hostile = threading.Thread(target=_hostile, args=(to, 1500.0, stop, sent), daemon=True)
            hostile.start()
            t_busy = time.monotonic()
            busy_at = await _paced(socks, to, busy_n, calm_n)
            busy_s = time.monotonic() - t_busy
            stop.set()
            await asyncio.to_thread(hostile.join, 10)
            # a few more frames, so that the last measured ones leave the look-ahead as a stream goes on
            tail = asyncio.create_task(_paced(socks, to, 60, calm_n + busy_n))
            want = GOOD * (calm_n + busy_n)
            deadline = time.monotonic() + 30
            while sum(j < calm_n + busy_n for _, j in rx.got) < want and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            await tail
            stats = svc.vmc_source.stats()
            good_ports = {s.getsockname()[1] for s in socks}
            for s in socks:
                s.close()
        unit = _costliest_decode_s()
    finally:
        rx.close()
    rate = sent[0] / busy_s  # what the hostile sender reached
    assert rate > 300, f"the hostile sender reached only {rate:.0f}/s: no test"
    missing = [(k, j) for k in range(GOOD) for j in range(calm_n + busy_n) if (k, j) not in rx.got]
    assert missing == [], f"{len(missing)} good frames lost beside {rate:.0f} hostile datagrams/s: {missing[:5]}"
    for k in range(GOOD):
        mine = [j for kk, j in rx.order if kk == k and j < calm_n + busy_n]
        assert mine == list(range(calm_n + busy_n)), f"performer {k}: out of order or repeated"
    # the calm phase's reference: its frames but the last second's (a frame leaves the look-ahead when later
    # ones have come, so the last calm frames wait for the first busy ones)
    calm = [rx.got[(k, j)] - calm_at[j] for k in range(GOOD) for j in range(calm_n - int(FPS))]
    busy = sorted(rx.got[(k, calm_n + j)] - busy_at[j] for k in range(GOOD) for j in range(busy_n))
    base = statistics.median(calm)
    jitter = sorted(calm)[int(0.99 * len(calm))] - base
    extra = busy[int(0.99 * len(busy))] - base
    # the hostile sources' first datagrams are decoded whatever they cost (a source is innocent until it has
    # failed: 8 of them), then a bucket of the budget at a time (about 3 of the costliest): 16 in all, with room
    bound = 2 * jitter + 16 * unit
    print(f"fairness: hostile {rate:.0f}/s; good frames' p99 extra delay {1000 * extra:.1f} ms (calm p99 "
          f"{1000 * jitter:.1f} ms; costliest hostile decode {1000 * unit:.2f} ms; bound {1000 * bound:.1f} ms); "
          f"{stats}")
    assert extra <= bound, f"good frames delayed {1000 * extra:.1f} ms at p99 (bound {1000 * bound:.1f} ms)"
    assert stats["share"] + stats["costly"] > 0 and stats["malformed"] > 0
    named = [r.getMessage() for r in caplog.records if "decode share" in r.getMessage()]
    assert named, "no line names a source that had its share"
    assert not any(f":{p}:" in line for line in named for p in good_ports), named
