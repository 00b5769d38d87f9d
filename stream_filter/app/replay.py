"""``stream-filter replay``: play a BVH take as a live performer over VMC/UDP or WebSocket ingest,
paced in real time (``speed`` scales it, ``loop`` repeats it with time running on)."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np

from protocols.osc.udp import UdpSender
from protocols.pose.codec import encode_frame, encode_hello
from protocols.vmc.codec import EncoderOptions, VmcEncoder, vmc_skeleton
from stream_filter.errors import UsageError
from stream_filter.offline.apply import looks_like_tpose
from stream_filter.offline.bvh import read_bvh
from stream_filter.offline.retarget import load_map, to_humanoid
from stream_filter.pose import Frame, FrameBlock

__all__ = ["ReplayTarget", "parse_target", "replay", "prepare"]


@dataclass(frozen=True)
class ReplayTarget:
    scheme: str  # "vmc" or "ws"
    host: str
    port: int
    path: str = "/ws/ingest"


def parse_target(url: str) -> ReplayTarget:
    parts = urlsplit(url)
    if parts.scheme not in ("vmc", "ws") or not parts.hostname or not parts.port:
        raise UsageError(f"--to {url!r}: use vmc://HOST:PORT or ws://HOST:PORT/ws/ingest")
    return ReplayTarget(parts.scheme, parts.hostname, parts.port, parts.path or "/ws/ingest")


def prepare(path: str, map_name: str = "cmu-humanoid") -> tuple[FrameBlock, np.ndarray, float]:
    """The take as the 55-bone VMC humanoid stream (float32-exact values, as they go on the wire), the
    bones it sends, and its frame rate. A glued-on T-pose first frame is left out."""
    clip = read_bvh(path)
    frames, sent = to_humanoid(clip, vmc_skeleton(), load_map(map_name))
    if looks_like_tpose(clip.frames):
        frames = frames[1:]
    frames = FrameBlock(frames.layout, frames.meta.copy(), frames.data.astype(np.float32).astype(np.float64))
    return frames, sent, clip.fps


class _Sink(Protocol):
    """Where replayed frames go: ``send(n, frame)`` for frame ``n`` of the replay (its sender time n/fps)."""

    async def send(self, n: int, frame: Frame) -> None: ...


class _VmcSink:
    def __init__(self, sender: UdpSender, to: tuple[str, int], sent: np.ndarray, names: list[str], fps: float,
                 bundling: str) -> None:
        self.sender, self.to, self.sent, self.names, self.fps = sender, to, sent, names, fps
        self.encoder = VmcEncoder(EncoderOptions(bundling=bundling))

    async def send(self, n: int, frame: Frame) -> None:
        for d in self.encoder.encode(frame, self.sent, self.names, n / self.fps):
            self.sender.send(d, self.to)


class _WsSink:
    def __init__(self, ws: Any, performer: str, fmt: str, rate: float) -> None:
        self.ws, self.performer, self.fmt, self.rate = ws, performer, fmt, rate

    async def send(self, n: int, frame: Frame) -> None:
        frame.meta[0] = n / self.rate
        await self.ws.send(encode_frame(self.fmt, self.performer, n, frame), text=self.fmt == "json")


async def _play(sink: _Sink, frames: FrameBlock, period: float, loop: bool, max_frames: int | None) -> int:
    """The one pacing loop: frame ``n`` goes out at ``start + n·period`` (an absolute schedule, no drift);
    returns the number of frames sent."""
    n = 0
    start = time.monotonic()
    while True:
        for i in range(len(frames)):
            await sink.send(n, frames.frame(i))
            n += 1
            if max_frames is not None and n >= max_frames:
                return n
            delay = start + n * period - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        if not loop:
            return n


async def replay(path: str, to: str, *, loop: bool = False, speed: float = 1.0, performer: str = "replay",
                 fmt: str = "json", map_name: str = "cmu-humanoid", max_frames: int | None = None,
                 bundling: str = "chunked") -> int:
    """Send the take; returns the number of frames sent."""
    if speed <= 0:
        raise UsageError("--speed must be positive")
    target = parse_target(to)
    frames, sent, fps = prepare(path, map_name)
    period = 1.0 / (fps * speed)
    if target.scheme == "vmc":
        addr = (target.host, target.port)
        sender = await UdpSender(destinations={addr: "--to"}).start()  # bound where the target is reached from
        try:
            return await _play(_VmcSink(sender, addr, sent, list(frames.layout.skeleton.names), fps, bundling),
                               frames, period, loop, max_frames)
        finally:
            sender.close()
    from websockets.asyncio.client import connect

    url = f"ws://{target.host}:{target.port}{target.path}"
    async with connect(url, compression=None, max_size=None) as ws:
        await ws.send(encode_hello(performer, frames.layout.skeleton, fps * speed).decode())
        return await _play(_WsSink(ws, performer, fmt, fps * speed), frames, period, loop, max_frames)
