"""VMC frames written back out with the facts of their own time (issue 16, item 3), over real loopback
sockets through the neutral relay.

A frame leaves the relay a look-ahead after it came in, and the last frames of an epoch that ended drain
after it: the bones its sender had sent and their names must be those of the frame's own time, not those
of whatever the sender sends by the time it goes out."""

from __future__ import annotations

import asyncio
import math
import random
import struct

import pytest
from netutil import StrictReceiver, UdpReceiver, eventually, running_service

from protocols.osc import codec as osc
from protocols.osc.udp import UdpSender
from protocols.vmc.codec import BLEND_APPLY, BONE, TIME, canonical_bone
from stream_filter.performer import State

pytestmark = pytest.mark.timeout(120)

Values = dict[str, tuple[float, ...]]


def _frame(i: int, t: float, bones: tuple[str, ...], y: float = 0.2) -> tuple[bytes, Values]:
    """Frame ``i`` (sender time ``t``) of ``bones``, and the float32 values a receiver must see for each."""
    msgs = [osc.encode_message(TIME, [t])]
    want: Values = {}
    for b, name in enumerate(bones):
        half = 0.5 * math.sin(0.05 * i + 0.3 * b)
        args = (0.01 * (b + 1), y, -0.02 * b, math.sin(half) * 0.6, math.sin(half) * 0.8, 0.0, math.cos(half))
        msgs.append(osc.encode_message(BONE, [name, *args]))
        want[name] = tuple(struct.unpack(">7f", struct.pack(">7f", *args)))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)]), want


def _received(rx: UdpReceiver) -> list[Values]:
    """The frames a strict receiver saw, without the root transform (the relay always sends one)."""
    strict = StrictReceiver()
    for d, _ in rx.datagrams:
        strict.feed(d)
    return [{k: v for k, v in f.items() if k != "root"} for f in strict.frames]


async def test_a_stream_resumed_after_a_hostile_burst_comes_out_once_per_frame_with_nothing_it_did_not_send() -> None:
    """#3: after a burst of bad datagrams, a clean stream from the same source with a fresh T came back with
    frames it never sent: the burst's last frames, draining while it resumed, went out with the resumed
    stream's bones (at the rest pose: Spine at (0, 0.1, 0), the identity rotation). Datagrams without a
    frame keep coming until the burst's performer is stale, and the resumed stream must not carry the
    burst's hand along either."""
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    rng = random.Random(16)
    try:
        async with running_service("neutral", targets=[rx.addr]) as svc:
            to = svc.endpoints["vmc_in"][0]
            for i in range(300):  # the hostile epoch: frames of Hips and a hand, among bad datagrams, as one burst
                data, _ = _frame(i, i / 60, ("Hips", "LeftHand"), y=1.0)
                kind = rng.randrange(5)
                if kind == 1:
                    flipped = bytearray(data)
                    flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
                    data = bytes(flipped)
                elif kind == 2:
                    data = rng.randbytes(rng.randrange(1, 600))
                elif kind == 3:  # a T that is no clock, a NaN bone
                    data = osc.encode_bundle([osc.encode_message(TIME, [math.nan]), osc.encode_message(
                        BONE, ["Jaw", math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), osc.encode_message(BLEND_APPLY)])
                sender.send(data, to)
                if i % 30 == 0:
                    await asyncio.sleep(0)
            (p,) = svc.hub.performers.values()
            # datagrams without a frame go on (a pose with int arguments: each message rejected) until the
            # burst's performer goes stale: its look-ahead drains, paced at its rate, and meanwhile the sender
            # comes back (on any host: it starts as soon as the drain has begun)
            wrong = osc.encode_bundle([osc.encode_message(BONE, ["LeftHand", 0, 0, 0, 0, 0, 0, 1])])
            while p.state is not State.STALE:
                sender.send(wrong, to)
                await asyncio.sleep(0.05)
            bones = ("Hips", "Spine", "Chest", "Head")
            wanted = []
            for k in range(120):
                data, want = _frame(k, 100 + k / 60, bones)
                wanted.append(want)
                sender.send(data, to)
                await asyncio.sleep(1 / 60)
            await eventually(lambda: sum(f in wanted for f in _received(rx)) >= len(wanted), timeout=15,
                             what="every frame of the resumed stream")
            got = _received(rx)
            first = next(i for i, f in enumerate(got) if f in wanted)
            assert got[first:] == wanted, "the resumed stream is not its frames, once each, in order"
            before = got[:first]
            assert before, "nothing of the hostile epoch drained (the test did not test the overlap)"
            # Hips and the hand (a flipped bit may respell a name: "hips" is VRM 1.0's name for Hips)
            invented = [f for f in before if not {canonical_bone(b) for b in f} <= {"Hips", "LeftHand"}]
            assert not invented, f"{len(invented)} frames of the hostile epoch carry bones it never sent: {invented[0]}"
    finally:
        rx.close()
        sender.close()


async def test_frames_in_the_lookahead_keep_the_bones_and_names_they_were_sent_with() -> None:
    """#3, within one stream: a sender that starts sending a new bone (and spells a bone anew) while frames
    are in the look-ahead. Those frames went out with the new bone at the rest pose and the new spelling."""
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    try:
        async with running_service("neutral", targets=[rx.addr]) as svc:
            to = svc.endpoints["vmc_in"][0]
            wanted = []
            for i in range(120):
                bones = ("Hips", "Head") if i < 60 else ("hips", "Head", "Spine")  # VRM 1.0 spells it hips
                data, want = _frame(i, i / 60, bones)
                wanted.append(want)
                sender.send(data, to)
                await asyncio.sleep(1 / 120)
            (p,) = svc.hub.performers.values()
            assert p.lookahead_ms * p.fps / 1000 >= 10  # frames are in the look-ahead when the sender changes
            await eventually(lambda: len(_received(rx)) >= len(wanted), timeout=15, what="every frame out")
            got = _received(rx)
            assert [sorted(f) for f in got] == [sorted(w) for w in wanted]
            assert got == wanted
    finally:
        rx.close()
        sender.close()
