"""Issue 9 over real loopback sockets: a running service, real UDP and WebSocket peers. Each test names the
defect it pins; every one of them ended the service, froze it, or killed a stream for good before."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest
from netutil import UdpReceiver, eventually, running_service
from websockets.asyncio.client import connect

from protocols.osc import codec as osc
from protocols.osc.udp import UdpSender
from protocols.pose.codec import decode_message, encode_frame_binary, encode_hello
from protocols.vmc.codec import BLEND_APPLY, BONE, TIME, FrameAssembler, VmcDecoder
from stream_filter.humanoid import humanoid_skeleton
from stream_filter.pose import FrameBlock, Layout
from stream_filter.synthetic import SyntheticPerformer

pytestmark = pytest.mark.timeout(120)


def _url(svc, path: str) -> str:  # type: ignore[no-untyped-def]
    host, port = svc.endpoints["http"]
    return f"ws://{host}:{port}{path}"


def _vmc_frame(i: int, t: float, bones: tuple[str, ...] = ("Hips", "Head")) -> bytes:
    msgs = [osc.encode_message(TIME, [t])]
    for k, b in enumerate(bones):
        a = (i + k) / 25
        msgs.append(osc.encode_message(BONE, [b, 0.0, 1.0, 0.0, 0.0, math.sin(a), 0.0, math.cos(a)]))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)])


def _decoded(datagrams: list[bytes]) -> list:  # type: ignore[type-arg]
    dec, asm = VmcDecoder(), FrameAssembler()
    return [a.frame for d in datagrams for a in asm.feed(dec.decode(d), 0.0)]


async def test_a_vmc_sender_that_restarts_keeps_its_stream() -> None:
    """#8: a sender whose T starts again from 0 got 0 of 120 frames relayed, and nothing was counted."""
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    try:
        async with running_service("neutral", targets=[rx.addr], sets=("chain=[]",)) as svc:
            to = svc.endpoints["vmc_in"][0]
            for i in range(120):
                sender.send(_vmc_frame(i, 30.0 + i / 60), to)
                await asyncio.sleep(1 / 120)
            await eventually(lambda: len(rx.datagrams) >= 120, what="first run relayed")
            for i in range(120):  # the capture app restarted: its clock starts from zero
                sender.send(_vmc_frame(i, i / 60), to)
                await asyncio.sleep(1 / 120)
            await eventually(lambda: len(rx.datagrams) >= 240, what="second run relayed")
            (p,) = svc.hub.performers.values()
            assert p.counters.restarts == 1 and p.counters.late == 0 and p.counters.frames_out == 240
            # one stray datagram from the far future, or with T = inf, does not end it either
            sender.send(_vmc_frame(0, 5e3, ("Head",)), to)
            sender.send(_vmc_frame(0, math.inf, ("Head",)), to)
            for i in range(120, 180):
                sender.send(_vmc_frame(i, i / 60), to)
                await asyncio.sleep(1 / 120)
            await eventually(lambda: p.counters.frames_out >= 240 + 60, what="the stream goes on")
            assert p.counters.malformed == 1  # the T = inf
    finally:
        rx.close()
        sender.close()


async def test_a_nan_bone_held_in_the_table_does_not_drop_later_frames() -> None:
    """#11: one NaN (or zero-quaternion) Jaw dropped every later frame that did not resend Jaw."""
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    try:
        async with running_service("neutral", targets=[rx.addr], sets=("chain=[]",)) as svc:
            to = svc.endpoints["vmc_in"][0]
            for i in range(20):
                sender.send(_vmc_frame(i, i / 60, ("Hips", "Jaw")), to)
                await asyncio.sleep(1 / 120)
            jaw = osc.encode_message(BONE, ["Jaw", 0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 1.0])
            bad = osc.encode_bundle([osc.encode_message(TIME, [20 / 60]), jaw, osc.encode_message(BLEND_APPLY)])
            sender.send(bad, to)
            for i in range(21, 60):
                sender.send(_vmc_frame(i, i / 60, ("Hips",)), to)
                await asyncio.sleep(1 / 120)
            (p,) = svc.hub.performers.values()
            await eventually(lambda: p.counters.frames_in == 60)
            assert p.counters.dropped == 1 and p.counters.frames_out == 59
    finally:
        rx.close()
        sender.close()


async def test_a_rehello_with_fewer_joints_does_not_end_the_service() -> None:
    """#4: the VMC sink indexed the new, shorter name list with the old mask and the ticker's stale flush
    raised IndexError into the TaskGroup."""
    rx = UdpReceiver().start()
    try:
        async with running_service("cartoony", targets=[rx.addr], sets=("service.stale_ms=300",)) as svc:
            perf = SyntheticPerformer(fps=60.0)
            big = perf.frames(0, 40)
            small_sk = humanoid_skeleton()
            small = FrameBlock.from_arrays(Layout(type(small_sk)(small_sk.names[:10], small_sk.parents[:10],
                                                                 small_sk.offsets[:10])),
                                           big.time + 40 / 60, big.root, big.rot[:, :10])
            async with connect(_url(svc, "/ws/ingest")) as ws:
                await ws.send(encode_hello("p", big.layout.skeleton, 60.0))
                for i in range(40):
                    await ws.send(encode_frame_binary("p", i, big.frame(i)))
                    await asyncio.sleep(1 / 120)
                await ws.send(encode_hello("p", small.layout.skeleton, 60.0))
                for i in range(40):
                    await ws.send(encode_frame_binary("p", 40 + i, small.frame(i)))
                    await asyncio.sleep(1 / 120)
                await eventually(lambda: svc.hub.performers["p"].counters.frames_out >= 40 + 20)
            await eventually(lambda: len(_decoded([d for d, _ in rx.datagrams])) == 80, what="all out, drained")
            assert svc.faults.total == 0
    finally:
        rx.close()


async def test_hello_only_ingest_connections_leave_no_performers_behind() -> None:
    """#12: connections that sent a hello and nothing else left performers that never went stale or gone."""
    async with running_service("neutral", sets=("service.stale_ms=200", "service.gone_ms=500")) as svc:
        sk = SyntheticPerformer(fps=60.0).skeleton
        conns = []
        for i in range(30):
            ws = await connect(_url(svc, "/ws/ingest"))
            await ws.send(encode_hello(f"idle-{i}", sk, 60.0))
            conns.append(ws)
        await eventually(lambda: len(svc.hub.performers) == 30, what="announced")
        await eventually(lambda: len(svc.hub.performers) == 0, timeout=5, what="gone while still connected")
        for ws in conns:
            await ws.close()


async def test_a_subscriber_gets_the_final_lookahead_paced_at_the_stream_rate() -> None:
    """#21: subscribers got only the last frame of a flushed batch (25 of 27 frames of every take's end
    never reached them); #22: the tail went out within milliseconds, overrunning small receive buffers."""
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    try:
        async with running_service("cartoony", targets=[rx.addr], sets=("service.stale_ms=300",)) as svc:
            to = svc.endpoints["vmc_in"][0]
            async with connect(_url(svc, "/ws/subscribe?format=binary")) as ws:
                got: list[tuple[int, float]] = []

                async def read() -> None:
                    loop = asyncio.get_running_loop()
                    while True:
                        m = await ws.recv()
                        if isinstance(m, bytes):
                            got.append((decode_message(m).seq, loop.time()))  # type: ignore[union-attr]

                reader = asyncio.create_task(read())
                n = 120
                for i in range(n):
                    sender.send(_vmc_frame(i, i / 120), to)
                    await asyncio.sleep(1 / 120)
                await eventually(lambda: len(got) >= n, timeout=10, what="every frame, the tail included")
                reader.cancel()
            seqs = [s for s, _ in got]
            assert seqs == list(range(n))
            (p,) = svc.hub.performers.values()
            tail = round(p.lookahead_ms * p.fps / 1000)  # the look-ahead drained after the stream stopped
            times = [t for _, t in got[-tail:]]
            assert times[-1] - times[0] >= 0.6 * (tail - 1) / p.fps  # paced, not a burst
    finally:
        rx.close()
        sender.close()


async def test_sources_spread_over_many_ports_are_forgotten_when_gone() -> None:
    """#19: with performer_by = "address", about 37 KiB per source port ever seen was never freed."""
    senders = [await UdpSender().start() for _ in range(40)]
    try:
        async with running_service("neutral", sets=("chain=[]", "service.stale_ms=100", "service.gone_ms=300"),
                                   vmc={"performer_by": "address"}) as svc:
            to = svc.endpoints["vmc_in"][0]
            for i in range(5):
                for s in senders:
                    s.send(_vmc_frame(i, i / 60), to)
                await asyncio.sleep(1 / 60)
            src = svc.vmc_source
            await eventually(lambda: len(src._assemblers) == 40, what="a performer per port")
            await eventually(lambda: not src._assemblers and not svc.hub.performers, timeout=5, what="forgotten")
            assert not src._decoders and not src._pids
    finally:
        for s in senders:
            s.close()


# -- fault boundaries: an exception injected into each sink and each decoder --------------------------------
async def _bit_exact_bystander(svc, rx: UdpReceiver, sender: UdpSender, n: int = 60) -> None:  # type: ignore[no-untyped-def]
    """A VMC performer streams n frames through the neutral relay: all of them must come out bit-exact."""
    to = svc.endpoints["vmc_in"][0]
    sent = [_vmc_frame(i, i / 60) for i in range(n)]
    for d in sent:
        sender.send(d, to)
        await asyncio.sleep(1 / 120)
    await eventually(lambda: len(_decoded([d for d, _ in rx.datagrams])) >= n, what="bystander relayed")
    got = _decoded([d for d, _ in rx.datagrams])
    want = _decoded(sent)
    assert np.array_equal(np.stack([f.rot for f in got[:n]]).astype(np.float32),
                          np.stack([f.rot for f in want]).astype(np.float32))


@pytest.mark.parametrize("where", ["sink:ws", "sink:vmc-other", "decoder:vmc", "decoder:ws", "decoder:osc-control"])
async def test_an_exception_in_a_sink_or_decoder_stays_there(where: str, monkeypatch: pytest.MonkeyPatch) -> None:
    rx = UdpReceiver().start()
    sender = await UdpSender().start()
    victim = await UdpSender().start()
    bystander = f"vmc-127.0.0.1-{sender.port}"  # only its frames go to rx: the others' are the trouble
    try:
        async with running_service("neutral", sets=("chain=[]",),
                                   vmc={"performer_by": "address", "routes": {bystander: [rx.addr]}}) as svc:
            import protocols.vmc.codec as vmc_codec
            import stream_filter.app.bridges.osc_control as osc_control
            import stream_filter.app.bridges.ws as ws_bridge

            def boom(*_: object, **__: object) -> None:
                raise RuntimeError(f"injected into {where}")

            if where == "sink:ws":
                monkeypatch.setattr(svc.subscribers, "frames", boom)
            elif where == "sink:vmc-other":
                real = svc.vmc_sink.frames

                def picky(p, frames, seqs):  # type: ignore[no-untyped-def]
                    if p.pid.endswith(str(victim.port)):
                        raise RuntimeError("injected")
                    return real(p, frames, seqs)

                monkeypatch.setattr(svc.vmc_sink, "frames", picky)
            elif where == "decoder:vmc":
                real_decode = vmc_codec.VmcDecoder.decode

                def bad_decode(self, data):  # type: ignore[no-untyped-def]
                    if b"Chest" in data:
                        raise RuntimeError("injected")
                    return real_decode(self, data)

                monkeypatch.setattr(vmc_codec.VmcDecoder, "decode", bad_decode)
            elif where == "decoder:ws":
                monkeypatch.setattr(ws_bridge, "decode_message", boom)
            else:
                monkeypatch.setattr(osc_control, "command_from_osc", boom)
            # the trouble: a victim VMC source, a WebSocket ingest and subscriber, an OSC console
            to = svc.endpoints["vmc_in"][0]
            for i in range(10):
                victim.send(_vmc_frame(i, i / 60, ("Hips", "Chest")), to)
            async with connect(_url(svc, "/ws/subscribe")) as sub, connect(_url(svc, "/ws/ingest")) as ing:
                sk = SyntheticPerformer(fps=60.0).frames(0, 3)
                await ing.send(encode_hello("w", sk.layout.skeleton, 60.0))
                for i in range(3):
                    await ing.send(encode_frame_binary("w", i, sk.frame(i)))
                host, port = svc.endpoints["osc_control"]
                victim.send(osc.encode_message("/stream_filter/*/bypass", [1]), (host, port))

                async def drain() -> None:  # a subscriber that reads (one that does not cannot close quickly)
                    while True:
                        await sub.recv()

                reader = asyncio.create_task(drain())
                await _bit_exact_bystander(svc, rx, sender)
                reader.cancel()
            await eventually(lambda: svc.faults.total > 0, what="the injected fault was counted")
            assert svc.http is not None and svc.ready.is_set()
            async with connect(_url(svc, "/ws/control")) as ctl:  # and the service still answers
                await ctl.send(json.dumps({"op": "list"}))
                assert json.loads(await asyncio.wait_for(ctl.recv(), 5))["ok"]
    finally:
        rx.close()
        sender.close()
        victim.close()
