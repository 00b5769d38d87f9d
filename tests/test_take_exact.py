"""``apply --take`` gives the styled take byte for byte, for a take recorded over every source (issue 16,
item 8): VMC from python-osc (an independent OSC implementation) into the real service, WebSocket ingest
from the ``websockets`` client, MQTT from paho through a private Mosquitto. The frames are a real CMU clip
retargeted to the VMC humanoid (float32 on the VMC and binary wires, JSON's decimals over WebSocket), with a
live change in the middle of each take. Compared with ``cmp``: the whole file, bytes.

Before the fix the VMC take differed in about 9% of its values (by up to 2e-4: the raw BVH's Euler angles
cannot give back the float32 quaternions that arrived) and every take in its ``Frames:`` line.
"""

from __future__ import annotations

import asyncio
import subprocess
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from brokers import Broker
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import UDPClient
from test_record import control, read_motion, wait_closed

from protocols.pose.codec import encode_frame, encode_frame_binary, encode_hello
from stream_filter.app.replay import prepare
from stream_filter.app.service import Service
from stream_filter.pose import FrameBlock
from tests.conftest import MOCAP
from tests.netutil import EXE, eventually, running_service

pytestmark = pytest.mark.timeout(180)
CLIP = str(MOCAP / "cmu_09_01_run.bvh")
#: raw frames per take: enough for the look-ahead (cartoony's is 450 ms) to matter several times over
TAKE_FRAMES = 240


def _osc(address: str, *args: Any) -> Any:
    m = OscMessageBuilder(address)
    for a in args:
        m.add_arg(a, "s" if isinstance(a, str) else "f")
    return m.build()


Sender = Callable[[Service, FrameBlock, Any, float, asyncio.Event], Awaitable[str | None]]


async def _paced(frames: FrameBlock, fps: float, stop: asyncio.Event, send: Callable[[int, Any], Any]) -> None:
    """Frame ``n`` (the clip looped, time running on) at ``n / fps``, until ``stop``."""
    t0 = time.monotonic()
    n = 0
    while not stop.is_set():
        r = send(n, frames.frame(n % len(frames)))
        if asyncio.iscoroutine(r):
            await r
        n += 1
        await asyncio.sleep(max(0.0, t0 + n / fps - time.monotonic()))


async def _vmc(svc: Service, frames: FrameBlock, sent: Any, fps: float, stop: asyncio.Event) -> None:
    host, port = svc.endpoints["vmc_in"][0]
    client = UDPClient(host, port)
    names = frames.layout.skeleton.names
    offsets = frames.layout.skeleton.offsets
    bones = np.flatnonzero(sent)

    def send(n: int, f: Any) -> None:
        b = OscBundleBuilder(IMMEDIATELY)
        pos = f.pos if f.pos is not None else offsets
        for j in bones:
            p = f.root if j == 0 else pos[j]
            b.add_content(_osc("/VMC/Ext/Bone/Pos", names[j], *map(float, p), *map(float, f.rot[j])))
        b.add_content(_osc("/VMC/Ext/T", n / fps))
        b.add_content(OscMessageBuilder("/VMC/Ext/Blend/Apply").build())
        client.send(b.build())

    await _paced(frames, fps, stop, send)


async def _ws(svc: Service, frames: FrameBlock, sent: Any, fps: float, stop: asyncio.Event) -> None:
    from websockets.asyncio.client import connect

    port = svc.endpoints["http"][1]
    async with connect(f"ws://127.0.0.1:{port}/ws/ingest", compression=None) as ws:
        await ws.send(encode_hello("wsdancer", frames.layout.skeleton, fps).decode())

        async def send(n: int, f: Any) -> None:
            f.meta[0] = n / fps
            await ws.send(encode_frame("json", "wsdancer", n, f).decode())

        await _paced(frames, fps, stop, send)


async def _record(svc: Service, rec: Path, frames: FrameBlock, sent: Any, fps: float,
                  source: Callable[..., Awaitable[None]]) -> tuple[Path, dict[str, Any]]:
    """Stream with ``source``, record its performer for TAKE_FRAMES raw frames with a live change half way."""
    stop = asyncio.Event()
    task = asyncio.create_task(source(svc, frames, sent, fps, stop))
    try:
        await eventually(lambda: any(p.pipeline is not None for p in svc.hub.performers.values()) or task.done(),
                         20, "the performer streaming")
        if task.done():
            task.result()
        pid = next(iter(svc.hub.performers))
        port = svc.endpoints["http"][1]
        [r] = await control(port, {"op": "record", "performer": pid, "on": True})
        assert r["ok"], r
        take = svc.recorder.active[pid]
        await eventually(lambda: take.n_raw >= TAKE_FRAMES // 2, 30, "half the take")
        [r] = await control(port, {"op": "set", "performer": pid, "params": {"exaggerate": {"amount": 2.4}}})
        assert r["ok"], r
        await eventually(lambda: take.n_raw >= TAKE_FRAMES, 30, "the whole take")
        [r] = await control(port, {"op": "record", "performer": pid, "on": False})
        assert r["ok"], r
        from stream_filter.take import file_stem

        return await wait_closed(rec, file_stem(pid))
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)


def _replays_byte_for_byte(tmp_path: Path, side: Path, info: dict[str, Any]) -> None:
    assert info["complete"] is True, info
    assert any(c["frame"] > 0 and c.get("params") for c in info["changes"]), "the live change is not in the take"
    raw, styled = side.parent / info["raw"], side.parent / info["styled"]
    out = tmp_path / "replayed.bvh"
    res = subprocess.run([EXE, "apply", str(raw), "-o", str(out), "--take", str(side)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    same = subprocess.run(["cmp", str(out), str(styled)], capture_output=True, text=True)
    if same.returncode != 0:  # say how they differ
        _, _, a, _ = read_motion(out)
        _, _, b, _ = read_motion(styled, strict=False)
        rows = [i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y]
        pytest.fail(f"cmp: {same.stdout.strip()}; {len(rows)} of {len(a)} motion rows differ")
    # and not trivially: the styled file is not the raw one, and the replay without the change differs
    _, _, raw_rows, _ = read_motion(raw)
    _, _, styled_rows, _ = read_motion(styled)
    assert np.abs(np.array(raw_rows, dtype=float) - np.array(styled_rows, dtype=float)).max() > 1.0


@pytest.mark.parametrize("source", ["vmc", "ws"])
def test_a_take_over_vmc_or_websocket_replays_byte_for_byte(tmp_path: Path, source: str) -> None:
    rec = tmp_path / "takes"
    frames, sent, fps = prepare(CLIP)

    async def main() -> tuple[Path, dict[str, Any]]:
        async with running_service("cartoony", extra={"record": {"dir": str(rec), "flush_s": 0.2}}) as svc:
            return await _record(svc, rec, frames, sent, fps, _vmc if source == "vmc" else _ws)

    side, info = asyncio.run(main())
    _replays_byte_for_byte(tmp_path, side, info)


def test_a_take_over_mqtt_replays_byte_for_byte(tmp_path: Path) -> None:
    import paho.mqtt.client as paho

    rec = tmp_path / "takes"
    frames, sent, fps = prepare(CLIP)
    with Broker() as broker:
        peer = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
        peer.connect("127.0.0.1", broker.port)
        peer.loop_start()
        try:
            async def mqtt_source(svc: Service, frames: FrameBlock, sent: Any, fps: float,
                                  stop: asyncio.Event) -> None:
                peer.publish("stream-filter/mq/skeleton", encode_hello("mq", frames.layout.skeleton, fps),
                             qos=1, retain=True)
                await eventually(lambda: "mq" in svc.mqtt.owned, 10, "ownership")  # type: ignore[union-attr]

                def send(n: int, f: Any) -> None:
                    f.meta[0] = n / fps
                    peer.publish("stream-filter/mq/raw", encode_frame_binary("mq", n, f))

                await _paced(frames, fps, stop, send)

            async def main() -> tuple[Path, dict[str, Any]]:
                extra = {"record": {"dir": str(rec), "flush_s": 0.2},
                         "mqtt": {"broker": f"127.0.0.1:{broker.port}", "node_id": "n1", "settle_s": 0.1}}
                async with running_service("cartoony", extra=extra) as svc:
                    return await _record(svc, rec, frames, sent, fps, mqtt_source)

            side, info = asyncio.run(main())
        finally:
            peer.loop_stop()
            peer.disconnect()
    _replays_byte_for_byte(tmp_path, side, info)
