"""The live relay end to end over real loopback sockets: VMC in, filters, VMC out."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from conftest import MOCAP
from netutil import StrictReceiver, UdpReceiver, eventually, running_service

from protocols.osc import codec as osc
from protocols.osc.udp import UdpSender
from protocols.vmc.codec import BLEND_APPLY, BONE, SET_PERIOD, SET_REQ, TIME, FrameAssembler, VmcDecoder
from stream_filter.app.replay import prepare, replay
from stream_filter.offline.apply import apply_frames

pytestmark = pytest.mark.timeout(90)
RUN = str(MOCAP / "cmu_09_01_run.bvh")


def _decode_frames(datagrams: list[bytes]) -> list:  # type: ignore[type-arg]
    dec, asm = VmcDecoder(), FrameAssembler()
    out = []
    for d in datagrams:
        out += [a.frame for a in asm.feed(dec.decode(d), 0.0)]
    return out


async def _replay_through(preset: str, speed: float = 2.0, **kw: object) -> tuple[list, object]:  # type: ignore[type-arg]
    rx = UdpReceiver().start()
    try:
        async with running_service(preset, targets=[rx.addr], **kw) as svc:  # type: ignore[arg-type]
            host, port = svc.endpoints["vmc_in"][0]
            sent = await replay(RUN, f"vmc://{host}:{port}", speed=speed)
            # the look-ahead drains when the performer goes quiet (stale after 1 s)
            deadline = time.monotonic() + 8
            while time.monotonic() < deadline:
                frames = _decode_frames([d for d, _ in rx.datagrams])
                if len(frames) >= sent:
                    break
                await asyncio.sleep(0.1)
            stats = {p.pid: p.describe() for p in svc.hub.performers.values()}
        return _decode_frames([d for d, _ in rx.datagrams]), stats
    finally:
        rx.close()


async def test_neutral_relay_is_bit_identical() -> None:
    frames, stats = await _replay_through("neutral")
    src, sent, _ = prepare(RUN)
    assert len(frames) == len(src)
    idx = np.flatnonzero(sent)
    got = np.array([f.rot[idx] for f in frames], dtype=np.float32)
    want = src.rot[:, idx].astype(np.float32)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    got_root = np.array([f.root for f in frames], dtype=np.float32)
    assert np.array_equal(got_root.view(np.uint32), src.root.astype(np.float32).view(np.uint32))
    (perf,) = stats.values()  # type: ignore[attr-defined]
    assert perf["dropped"] == perf["malformed"] == perf["late"] == 0


async def test_cartoony_relay_equals_offline_apply() -> None:
    frames, stats = await _replay_through("cartoony", speed=1.0)
    src, sent, _ = prepare(RUN)
    from stream_filter.config import load_config

    (perf,) = stats.values()  # type: ignore[attr-defined]
    assert perf["fps"] == 120.0  # measured from arrival times and snapped to the capture rate
    offline = apply_frames(src, load_config(preset="cartoony").chain, perf["fps"]).frames
    assert len(frames) == len(offline)
    idx = np.flatnonzero(sent)
    got = np.array([f.rot[idx] for f in frames], dtype=np.float32)
    want = offline.rot[:, idx].astype(np.float32)
    assert np.max(np.abs(got - want)) <= 2 * np.finfo(np.float32).eps  # float32 rounding only
    assert not np.array_equal(want, src.rot[:, idx].astype(np.float32))  # and the filters did act


async def test_a_strict_receiver_gets_every_frame_within_the_size_limit() -> None:
    rx = UdpReceiver().start()
    try:
        async with running_service("cartoony", targets=[rx.addr], vmc={"max_datagram": 900}) as svc:
            host, port = svc.endpoints["vmc_in"][0]
            n = await replay(RUN, f"vmc://{host}:{port}", speed=2.0, bundling="single")
            await rx.wait_for(1)
            deadline = time.monotonic() + 8
            strict = StrictReceiver()
            while time.monotonic() < deadline:
                strict = StrictReceiver()
                for d, _ in rx.datagrams:
                    strict.feed(d)
                if len(strict.frames) >= n:
                    break
                await asyncio.sleep(0.1)
        assert len(strict.frames) == n
        assert strict.dropped == 0
        assert strict.t_messages == n  # one relative /VMC/Ext/T per frame
        assert strict.largest <= 900
        _, sent, _ = prepare(RUN)
        assert all(len(f) == int(sent.sum()) + 1 for f in strict.frames)  # every mapped bone and the root
    finally:
        rx.close()


async def _send_frames(sender: UdpSender, to: tuple[str, int], count: int, extra: list[bytes] | None = None,
                       t0: float = 0.0) -> None:
    for i in range(count):
        msgs = [osc.encode_message(TIME, [t0 + i / 60]),
                osc.encode_message(BONE, ["Hips", 0.0, 1.0, 0.0, 0.0, math.sin(i / 20), 0.0, math.cos(i / 20)]),
                osc.encode_message(BONE, ["Head", 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0])]
        sender.send(osc.encode_bundle(msgs + (extra or []) + [osc.encode_message(BLEND_APPLY)]), to)
        await asyncio.sleep(1 / 120)


async def test_set_period_and_set_req_from_the_receiver_are_honoured() -> None:
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    try:
        async with running_service("neutral", targets=[rx.addr], sets=("chain=[]",)) as svc:
            to = svc.endpoints["vmc_in"][0]
            await _send_frames(sender, to, 20)
            await rx.wait_for(20)
            relay = rx.datagrams[-1][1]  # where the relay sends from: receivers talk back to it
            # bones every 3rd frame from now on
            rx.reply(osc.encode_message(SET_PERIOD, [1, 1, 3, 1, 1, 1]), relay)
            await eventually(lambda: any(t.period[2] == 3 for t in svc.vmc_sink._targets.values()),
                             what="the divisors taken")
            before = len(rx.datagrams)
            await _send_frames(sender, to, 30, t0=1.0)

            def frames_after() -> StrictReceiver:
                strict = StrictReceiver()
                for d, _ in rx.datagrams[before:]:
                    strict.feed(d)
                return strict

            await eventually(lambda: len(frames_after().frames) >= 30, what="30 frames out")
            strict = frames_after()
            with_bones = sum(1 for f in strict.frames if "Hips" in f)
            assert len(strict.frames) == 30 and with_bones == 10  # bones on every 3rd frame
            # an immediate resend on request
            before = len(rx.datagrams)
            rx.reply(osc.encode_message(SET_REQ), relay)
            await rx.wait_for(before + 1, 5)
            strict = StrictReceiver()
            for d, _ in rx.datagrams[before:]:
                strict.feed(d)
            assert strict.frames and "Hips" in strict.frames[-1]
    finally:
        rx.close()
        sender.close()


async def test_messages_the_filters_do_not_own_are_forwarded_unchanged() -> None:
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    cam = osc.encode_message("/VMC/Ext/Cam", ["Camera", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 60.0])
    thru = osc.encode_message("/VMC/Thru/vendor", [7, "x", b"\x01\x02"])
    try:
        async with running_service("cartoony", targets=[rx.addr]) as svc:
            await _send_frames(sender, svc.endpoints["vmc_in"][0], 5, extra=[cam, thru])
            # and a datagram of nothing but pass-through messages: forwarded as it came, in one datagram
            alone = osc.encode_bundle([thru] * 300)
            sender.send(alone, svc.endpoints["vmc_in"][0])
            await eventually(lambda: alone in [d for d, _ in rx.datagrams], what="the pass-through datagram")
        raw = [d for d, _ in rx.datagrams]
        # every message byte for byte (bundled together: one datagram out per datagram in)
        msgs = [d[m.start : m.end] for d in raw for m in osc.iter_messages(osc.decode(d).root)]
        assert msgs.count(cam) == 5 and msgs.count(thru) == 5 + 300
        assert raw.count(alone) == 1
    finally:
        rx.close()
        sender.close()


async def test_bad_input_is_counted_and_never_stops_the_relay() -> None:
    """Malformed datagrams, wrong argument types, NaN, oversize packets, out-of-order frames and a flood
    from one source, all at once beside a good performer — counted, and the good one keeps flowing."""
    rx = UdpReceiver().start()
    good = await UdpSender().start()
    bad = await UdpSender().start()
    try:
        async with running_service("cartoony", targets=[rx.addr],
                                   vmc={"performer_by": "address", "max_packet": 4000, "rate_limit": 400}) as svc:
            to = svc.endpoints["vmc_in"][0]
            gaps: list[float] = []

            async def watch() -> None:  # the event loop must never stall
                last = time.monotonic()
                while True:
                    await asyncio.sleep(0.005)
                    now = time.monotonic()
                    gaps.append(now - last)
                    last = now

            watcher = asyncio.create_task(watch())
            flow = asyncio.create_task(_send_frames(good, to, 120))
            junk = [b"not osc at all!!", b"/VMC\x00", osc.encode_message(BONE, ["Hips", 1, 2, 3, 4, 5, 6, 7]),
                    osc.encode_message(BONE, ["Hips", 0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 1.0]),
                    osc.encode_message(BLEND_APPLY), b"\x00" * 5000,
                    osc.encode_bundle([osc.encode_message(TIME, [5.0]), osc.encode_message(BLEND_APPLY)]),
                    osc.encode_bundle([osc.encode_message(TIME, [4.0]),  # backwards in time
                                       osc.encode_message(BONE, ["Hips", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
                                       osc.encode_message(BLEND_APPLY)]),
                    osc.encode_message("/unknown/address", [1.0])]
            for i in range(3000):  # a flood from one source, well over its 400 datagrams/s
                bad.send(junk[i % len(junk)], to)
                if i % 200 == 0:
                    await asyncio.sleep(0)
            await flow
            good_pid = f"vmc-127.0.0.1-{good.port}"
            await eventually(lambda: svc.hub.performers[good_pid].counters.frames_in == 120, what="every good frame")
            watcher.cancel()
            stats = svc.vmc_source.stats()
            perf = svc.hub.performers[good_pid]
        assert perf.counters.frames_in == 120 and perf.counters.dropped == 0
        assert stats["flood"] > 1000  # most of the flood never reached the decoder
        # the junk is counted: what was decoded as malformed or rejected, and — once the source had shown what
        # it sends — what fair decoding dropped before decoding (issue 16 #10); junk never became a frame
        assert stats["malformed"] > 0 and stats["rejected"] + stats["share"] > 0
        assert max(gaps) < 0.5
        strict = StrictReceiver()
        for d, _src in rx.datagrams:
            strict.feed(d)
        assert len(strict.frames) >= 120 - 40  # the good performer's frames (its look-ahead may still be held)
    finally:
        rx.close()
        good.close()
        bad.close()


async def test_nan_frames_are_dropped_and_counted() -> None:
    sender = await UdpSender().start()
    try:
        async with running_service("neutral", sets=("chain=[]",)) as svc:
            to = svc.endpoints["vmc_in"][0]
            await _send_frames(sender, to, 12)
            sender.send(osc.encode_bundle([osc.encode_message(TIME, [9.0]), osc.encode_message(
                BONE, ["Hips", 0.0, 0.0, math.inf, 0.0, 0.0, 0.0, 1.0]), osc.encode_message(BLEND_APPLY)]), to)
            (perf,) = svc.hub.performers.values()
            await eventually(lambda: perf.counters.frames_in == 13, what="the NaN frame arrived")
            assert perf.counters.dropped == 1
    finally:
        sender.close()
