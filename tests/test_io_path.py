"""The lean datagram path (issue 12): what it keeps from frame to frame, how it sends, and the garbage
collection policy that keeps the sockets read while the service runs. Real sockets on 127.0.0.1 only."""

from __future__ import annotations

import asyncio
import gc
import socket

import numpy as np
import pytest
from netutil import UdpReceiver, eventually, running_service

from protocols.osc.udp import UdpSender
from protocols.vmc.codec import EncoderOptions, FrameAssembler, VmcDecoder, VmcEncoder, vmc_skeleton
from stream_filter.app import gcpolicy
from stream_filter.humanoid import HUMAN_BONES
from stream_filter.pose import FrameBlock, Layout

pytestmark = pytest.mark.timeout(60)
NAMES = list(HUMAN_BONES)


def _datagrams(sent: np.ndarray, t: float, rot_w: float = 1.0) -> list[bytes]:
    lay = Layout(vmc_skeleton(), 14)
    b = FrameBlock.empty(lay, 1)
    b.meta[0, 7] = 1.0
    f = b.frame(0)
    f.rot[:, 3] = rot_w
    f.rot[:, 0] = np.sqrt(max(0.0, 1.0 - rot_w**2))
    enc = VmcEncoder(EncoderOptions(bundling="chunked", ok_every=0))
    return [bytes(d) for d in enc.encode(f, sent, NAMES, t)]


def _feed(asm: FrameAssembler, dec: VmcDecoder, dgs: list[bytes], now: float) -> list:  # type: ignore[type-arg]
    out = []
    for d in dgs:
        out += asm.feed(dec.decode(d), now)
    return out


def test_sent_mask_is_shared_while_unchanged_and_new_when_a_bone_is_added() -> None:
    dec, asm = VmcDecoder(), FrameAssembler()
    some = np.zeros(55, dtype=bool)
    some[:20] = True
    a = _feed(asm, dec, _datagrams(some, 0.0), 0.0)
    b = _feed(asm, dec, _datagrams(some, 1 / 120), 1 / 120)
    assert len(a) == len(b) == 1
    assert a[0].sent is b[0].sent  # no copy per frame
    assert np.array_equal(a[0].sent, some)
    every = np.ones(55, dtype=bool)
    c = _feed(asm, dec, _datagrams(every, 2 / 120), 2 / 120)
    assert c[0].sent is not b[0].sent
    assert np.array_equal(c[0].sent, every)
    assert np.array_equal(b[0].sent, some)  # what was handed out earlier is never written to


def test_fast_scatter_matches_the_values_sent() -> None:
    dec, asm = VmcDecoder(), FrameAssembler()
    every = np.ones(55, dtype=bool)
    for k, w in enumerate((1.0, 0.8, 0.6)):
        got = _feed(asm, dec, _datagrams(every, k / 120, w), k / 120)
        assert len(got) == 1
        f = got[0].frame
        assert np.allclose(f.rot[:, 3], np.float32(w))
        assert np.allclose(f.rot[:, 0], np.float32(np.sqrt(1 - w**2)))
    assert dec.fast_hits > 0


def test_invalid_frame_still_counts_through_the_events_counter() -> None:
    dec, asm = VmcDecoder(), FrameAssembler()
    every = np.ones(55, dtype=bool)
    _feed(asm, dec, _datagrams(every, 0.0), 0.0)
    before = asm.events
    _feed(asm, dec, _datagrams(every, 1 / 120, rot_w=float("nan")), 1 / 120)
    assert asm.invalid == 1 and asm.events == before + 1
    _feed(asm, dec, _datagrams(every, 1 / 120), 2 / 120)  # T did not advance: late
    assert asm.late == 1 and asm.events == before + 2


async def test_send_many_keeps_datagram_boundaries_and_order() -> None:
    rx = UdpReceiver().start()
    sender = UdpSender(destinations={("127.0.0.1", rx.port): "test"})
    await sender.start()
    try:
        payloads = [bytes([i]) * (10 + i) for i in range(6)]
        sender.send_many(payloads, ("127.0.0.1", rx.port))
        await eventually(lambda: len(rx.datagrams) == 6, 5, "six datagrams")
        assert [d for d, _ in rx.datagrams] == payloads
        assert sender.sent == 6
        sender.send_many([b"x"], ("127.0.0.1", 9))  # not declared: counted, not sent
        assert sender.errors == 1
    finally:
        sender.close()
        rx.close()


async def test_a_running_service_freezes_startup_objects_and_releases_them_on_stop() -> None:
    assert gc.get_freeze_count() == 0
    before = gc.get_threshold()
    async with running_service(http=False):
        assert gc.get_freeze_count() > 0
        assert gc.get_threshold() == gcpolicy.THRESHOLDS
    assert gc.get_freeze_count() == 0
    assert gc.get_threshold() == before


async def test_two_services_in_one_process_release_once_the_last_stops() -> None:
    before = gc.get_threshold()
    async with running_service(http=False):
        async with running_service(http=False):
            assert gc.get_threshold() == gcpolicy.THRESHOLDS
        assert gc.get_threshold() == gcpolicy.THRESHOLDS and gc.get_freeze_count() > 0
    assert gc.get_threshold() == before and gc.get_freeze_count() == 0


async def test_a_performer_that_comes_back_gets_its_wire_names_again() -> None:
    """The facts the VMC sink needs (bone names as the sender spelt them) reach the performer only when
    they change: a performer that went and came back is a new one, and must get them again."""
    rx = UdpReceiver().start()
    try:
        async with running_service(targets=[rx.addr], http=False,
                                   extra={"service": {"stale_ms": 100, "gone_ms": 200}}) as svc:
            host, port = svc.endpoints["vmc_in"][0]
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            every = np.ones(55, dtype=bool)
            names = [n[:1].lower() + n[1:] for n in NAMES]  # VRM 1.0 spelling: lowerCamelCase

            def burst(t0: float) -> None:
                lay = Layout(vmc_skeleton(), 14)
                enc = VmcEncoder(EncoderOptions(bundling="chunked", ok_every=0))
                for k in range(40):
                    b = FrameBlock.empty(lay, 1)
                    b.meta[0, 7] = 1.0
                    f = b.frame(0)
                    f.rot[:, 3] = 1.0
                    for d in enc.encode(f, every, names, t0 + k / 120):
                        s.sendto(bytes(d), (host, port))

            burst(0.0)
            await eventually(lambda: any(b"leftUpperArm" in d for d, _ in rx.datagrams), 5, "output")
            await eventually(lambda: not svc.hub.performers, 5, "the performer gone")
            rx.datagrams.clear()
            burst(100.0)
            await eventually(lambda: len(rx.datagrams) > 20, 5, "output again")
            assert any(b"leftUpperArm" in d for d, _ in rx.datagrams)
            assert not any(b"LeftUpperArm" in d for d, _ in rx.datagrams)
            s.close()
    finally:
        rx.close()


@pytest.mark.parametrize("size", [0, 125, 126, 65535, 65536])
def test_ws_frame_is_what_websockets_would_send(size: int) -> None:
    from websockets.frames import Frame, Opcode

    from stream_filter.app.bridges.ws import ws_frame

    data = bytes(range(256)) * (size // 256) + bytes(size % 256)
    assert ws_frame(data, False) == Frame(Opcode.BINARY, data).serialize(mask=False)
    assert ws_frame(data, True) == Frame(Opcode.TEXT, data).serialize(mask=False)


async def test_subscribers_that_keep_up_get_every_frame_written_once_for_all() -> None:
    """The fan-out path: frames written straight to each transport arrive whole, in order, to a real
    websockets client; a client with a rate limit still goes through its task (and gets the latest)."""
    import time

    from websockets.asyncio.client import connect

    from protocols.pose.codec import FrameMessage, decode_message
    from stream_filter.app.service import SyntheticSource

    async with running_service() as svc:
        host, port = svc.endpoints["http"]
        url = f"ws://{host}:{port}/ws/subscribe"
        clients = [await connect(url + "?format=binary") for _ in range(3)]
        clients.append(await connect(url + "?format=json"))
        limited = await connect(url + "?format=binary&rate=30")
        task = asyncio.create_task(SyntheticSource(fps=120.0).run(svc.hub, time.monotonic))
        try:
            seqs: list[list[int]] = [[] for _ in clients]
            for i, c in enumerate(clients):
                while len(seqs[i]) < 60:
                    msg = decode_message(await asyncio.wait_for(c.recv(), 5))
                    if isinstance(msg, FrameMessage):
                        seqs[i].append(msg.seq)
            for s in seqs:
                assert s == list(range(s[0], s[0] + 60))  # every frame, in order
            got = [decode_message(await asyncio.wait_for(limited.recv(), 5)) for _ in range(4)]
            assert any(isinstance(m, FrameMessage) for m in got)
            direct = {c.binary: c.direct for c in svc.subscribers.clients if not c.min_interval}
            assert direct[True] > 0 and direct[False] > 0
            assert all(c.direct == 0 for c in svc.subscribers.clients if c.min_interval)
        finally:
            task.cancel()
            for c in (*clients, limited):
                await c.close()
