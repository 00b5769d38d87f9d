"""Fair decoding on a shared VMC port (issue 16, item 10): the pure policy (protocols/vmc/fairness.py) on a
clock of our own, then the VMC source on real UDP sockets with good performers beside hostile sources."""

from __future__ import annotations

import asyncio
import logging
import multiprocessing as mp
import socket
import statistics
import time

import fairness_peer as peer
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
async def _paced(socks: list[socket.socket], to: tuple[str, int], frames: int, first: int) -> list[float]:
    """Frames ``first`` .. ``first + frames - 1`` of each good performer, every 1/FPS s; when each went."""
    sent_at = []
    start = time.monotonic()
    for i in range(first, first + frames):
        sent_at.append(time.monotonic())
        for k, s in enumerate(socks):
            s.sendto(peer.good_frame(k, i), to)
        await asyncio.sleep(max(0.0, start + (i - first + 1) / peer.FPS - time.monotonic()))
    return sent_at


def _costliest_decode_s() -> float:
    """What the general decoder takes, on this host and now, for the costliest datagram of the hostile mix
    (the unit the relay's extra delay is measured in)."""
    dec = VmcDecoder()
    dec.decode(peer.BIG)
    t0 = time.perf_counter()
    for _ in range(10):
        dec.decode(peer.BIG)
    return (time.perf_counter() - t0) / 10


@pytest.mark.timeout(180)
async def test_good_performers_on_a_shared_port_lose_nothing_beside_hostile_sources(
        caplog: pytest.LogCaptureFixture) -> None:
    """Three good performers and eight hostile sources on one port (performer_by = address). The hostile
    rate is set from what this host takes to decode the mix's costliest datagram: a quarter of the mix is
    that one, and the rate asks for 3 cores' worth of decoding them (2,000/s, the most, on the development VM;
    fewer on a slow or busy host), so without fair decoding the good frames wait seconds behind them on any
    host. Every good frame comes out, once and in order; beside the mix, their median delay beyond what they
    had beside the same rate of hostile datagrams that are cheap to refuse (an earlier phase of the same
    run) is at most a few of the costliest decodes (measured here) plus that phase's spread; the hostile
    sources are counted and named. The hostile sources and the receiver run in a process of their own
    (tests/fairness_peer.py)."""
    caplog.set_level(logging.WARNING)
    # the slowest of three looks at the host (a busy host's speed comes and goes), and no more than the
    # development VM's rate: a moment of quiet must not set a rate the rest of the run cannot take
    unit0 = 0.0
    for _ in range(3):
        unit0 = max(unit0, _costliest_decode_s())
        await asyncio.sleep(0.1)
    rate = min(2000.0, 4 * 3.0 / unit0)
    ctx = mp.get_context("spawn")
    port_q, to_q, result_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
    hostile_on, full_on, hostile_off, stop = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Event()
    received = ctx.Value("i", 0)
    calm_n, cheap_n, busy_n = 150, 180, 180
    want = peer.GOOD * (calm_n + cheap_n + busy_n)
    socks = []
    for _ in range(peer.GOOD):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    good_ports = {s.getsockname()[1] for s in socks}
    proc = ctx.Process(target=peer.peer, args=(to_q, rate, port_q, hostile_on, full_on, hostile_off, stop,
                                               received, result_q), daemon=True)
    proc.start()
    try:
        rx_port = await asyncio.to_thread(port_q.get, True, 60)
        async with running_service("neutral", targets=[f"127.0.0.1:{rx_port}"], vmc={"performer_by": "address"},
                                   http=False) as svc:
            to = svc.endpoints["vmc_in"][0]
            to_q.put(to)
            calm_at = await _paced(socks, to, calm_n, 0)
            hostile_on.set()
            cheap_at = await _paced(socks, to, cheap_n, calm_n)
            full_on.set()
            busy_at = await _paced(socks, to, busy_n, calm_n + cheap_n)
            hostile_off.set()
            # a few more frames, so that the last measured ones leave the look-ahead as a stream goes on
            tail = asyncio.create_task(_paced(socks, to, 60, calm_n + cheap_n + busy_n))
            deadline = time.monotonic() + 60
            while received.value < want and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            await tail
            stop.set()
            result = await asyncio.to_thread(result_q.get, True, 60)
            stats = svc.vmc_source.stats()
        unit = _costliest_decode_s()
    finally:
        stop.set()
        for s in socks:
            s.close()
        await asyncio.to_thread(proc.join, 10)
        if proc.is_alive():
            proc.kill()
    got, order, rate = result["got"], result["order"], result["rate"]
    assert result["sent"] > 100, f"the hostile sources sent only {result['sent']} datagrams: no test"
    n = calm_n + cheap_n + busy_n
    missing = [(k, j) for k in range(peer.GOOD) for j in range(n) if (k, j) not in got]
    assert missing == [], f"{len(missing)} good frames lost beside {rate:.0f} hostile datagrams/s: {missing[:5]}"
    for k in range(peer.GOOD):
        assert [j for kk, j in order if kk == k and j < n] == list(range(n)), f"performer {k}: out of order or twice"
    # each phase's frames but the last second's (a frame leaves the look-ahead when later ones have come, so
    # the last frames of a phase wait for the first of the next)
    calm = sorted(got[(k, j)] - calm_at[j] for k in range(peer.GOOD) for j in range(calm_n - int(peer.FPS)))
    cheap = sorted(got[(k, calm_n + j)] - cheap_at[j] for k in range(peer.GOOD) for j in range(cheap_n - int(peer.FPS)))
    busy = sorted(got[(k, calm_n + cheap_n + j)] - busy_at[j] for k in range(peer.GOOD) for j in range(busy_n))
    base = statistics.median(calm)
    jitter = calm[int(0.99 * len(calm))] - base
    # the reference: the same rate of hostile datagrams that are cheap to refuse (what reading them costs on
    # this host now, and how it stalls the relay beside them: the spread of that phase); the hostile sources'
    # first datagrams of the mix are decoded whatever they cost, then a bucket of the budget at a time (about
    # 3 of the costliest): 16 of them, with room. The median, not the p99 (the bench's figure): a busy host
    # stalls any process now and then, which is no property of the relay, while a queue behind costly
    # datagrams delays most frames, by seconds
    ref = statistics.median(cheap)
    spread = cheap[int(0.99 * len(cheap))] - ref
    extra = statistics.median(busy) - ref
    extra99 = busy[int(0.99 * len(busy))] - base
    bound = 2 * jitter + spread + 16 * unit
    print(f"fairness: hostile {rate:.0f}/s; good frames' median delay {1000 * (ref - base):.1f} ms beyond the calm "
          f"phase's beside cheap hostile datagrams, {1000 * extra:.1f} ms more beside the mix (bound "
          f"{1000 * bound:.1f} ms: calm p99 {1000 * jitter:.1f} ms, cheap p99 {1000 * spread:.1f} ms, costliest decode "
          f"{1000 * unit:.2f} ms); "
          f"p99 beside the mix {1000 * extra99:.1f} ms beyond the calm median; {stats}")
    assert extra <= bound, f"the mix delayed good frames {1000 * extra:.1f} ms more (median; bound {1000 * bound:.1f})"
    assert stats["share"] + stats["costly"] > 0 and stats["malformed"] > 0
    named = [r.getMessage() for r in caplog.records if "decode share" in r.getMessage()]
    assert named, "no line names a source that had its share"
    assert not any(f":{p}:" in line for line in named for p in good_ports), named
