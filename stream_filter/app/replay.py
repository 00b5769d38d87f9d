"""``stream-filter replay``: play a BVH take as a live performer over VMC/UDP or WebSocket ingest,
paced in real time (``speed`` scales it, ``loop`` repeats it with time running on)."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from protocols.osc.udp import UdpSender
from protocols.pose.codec import encode_frame_binary, encode_frame_json, encode_hello
from protocols.vmc.codec import EncoderOptions, VmcEncoder, vmc_skeleton
from stream_filter.errors import UsageError
from stream_filter.offline.apply import looks_like_tpose
from stream_filter.offline.bvh import read_bvh
from stream_filter.offline.retarget import load_map, to_humanoid
from stream_filter.pose import FrameBlock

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


async def _pace(start: float, i: int, period: float) -> None:
    delay = start + i * period - time.monotonic()
    if delay > 0:
        await asyncio.sleep(delay)


async def replay(path: str, to: str, *, loop: bool = False, speed: float = 1.0, performer: str = "replay",
                 fmt: str = "json", map_name: str = "cmu-humanoid", max_frames: int | None = None,
                 bundling: str = "chunked") -> int:
    """Send the take; returns the number of frames sent."""
    if speed <= 0:
        raise UsageError("--speed must be positive")
    target = parse_target(to)
    frames, sent, fps = prepare(path, map_name)
    names = list(frames.layout.skeleton.names)
    period = 1.0 / (fps * speed)
    n = 0
    start = time.monotonic()
    if target.scheme == "vmc":
        sender = await UdpSender().start()
        enc = VmcEncoder(EncoderOptions(bundling=bundling))
        try:
            while True:
                for i in range(len(frames)):
                    f = frames.frame(i)
                    for d in enc.encode(f, sent, names, n / fps):
                        sender.send(d, (target.host, target.port))
                    n += 1
                    if max_frames is not None and n >= max_frames:
                        return n
                    await _pace(start, n, period)
                if not loop:
                    return n
        finally:
            sender.close()
    from websockets.asyncio.client import connect

    url = f"ws://{target.host}:{target.port}{target.path}"
    async with connect(url, compression=None, max_size=None) as ws:
        await ws.send(encode_hello(performer, frames.layout.skeleton, fps * speed).decode())
        while True:
            for i in range(len(frames)):
                f = frames.frame(i)
                f.meta[0] = n / (fps * speed)
                if fmt == "binary":
                    await ws.send(encode_frame_binary(performer, n, f))
                else:
                    await ws.send(encode_frame_json(performer, n, f), text=True)
                n += 1
                if max_frames is not None and n >= max_frames:
                    return n
                await _pace(start, n, period)
            if not loop:
                return n
