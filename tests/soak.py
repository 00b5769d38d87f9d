"""The soak run (``make soak``; not part of ``make test``): the service as its own process for 10 minutes
with 8 VMC performers streaming the synthetic humanoid at 60 fps through ``cartoony`` and 4 WebSocket
subscribers reading everything. It samples the service's resident memory every 10 s and, after a
warm-up, fits a line through it; then checks that every frame in came out.

Pass: a memory slope of at most 1 MiB per 10 minutes after warm-up, and frames in = frames out for every
performer (from ``/metrics``, once the performers have gone quiet and drained). Prints the figures.

    python tests/soak.py [--minutes 10] [--warmup 2] [--preset cartoony]
"""

from __future__ import annotations

import argparse
import asyncio
import re
import socket
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from netutil import start_cli

from protocols.vmc.codec import VmcEncoder
from stream_filter.synthetic import SyntheticPerformer

PERFORMERS = 8
SUBSCRIBERS = 4
FPS = 60.0


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def metric(text: str, name: str) -> dict[str, float]:
    return {m.group(1): float(m.group(2))
            for m in re.finditer(rf'^{name}\{{performer="([^"]+)"\}} (\S+)$', text, re.M)}


async def soak(minutes: float, warmup: float, preset: str) -> int:
    proc, http_port, seen = start_cli("run", "--preset", preset, "--set", "vmc.performer_by=address",
                                      "--set", "vmc.targets=[]", "--set", "service.stats_s=60")
    out: list[str] = [seen]
    assert proc.stdout is not None
    threading.Thread(target=lambda: out.extend(iter(proc.stdout.readline, "")), daemon=True).start()  # type: ignore[union-attr]
    vmc_port = int(re.search(r"vmc in udp://127\.0\.0\.1:(\d+)", seen).group(1))  # type: ignore[union-attr]
    to = ("127.0.0.1", vmc_port)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(PERFORMERS)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    clip = SyntheticPerformer(fps=FPS, has_positions=True).frames(0, int(FPS * 20))  # looped: 20 s of motion
    enc = [VmcEncoder() for _ in range(PERFORMERS)]
    sent_mask = np.ones(clip.layout.n_joints, dtype=bool)
    names = list(clip.layout.skeleton.names)
    stop = asyncio.Event()
    received = [0] * SUBSCRIBERS
    samples: list[tuple[float, int]] = []
    t_start = time.monotonic()
    sent = 0

    async def perform() -> None:
        nonlocal sent
        i = 0
        while not stop.is_set():
            f = clip.frame(i % len(clip))
            for k, s in enumerate(socks):
                for d in enc[k].encode(f, sent_mask, names, i / FPS):
                    s.sendto(d, to)
            sent += 1
            i += 1
            await asyncio.sleep(max(0.0, t_start + i / FPS - time.monotonic()))

    async def subscribe(k: int) -> None:
        async with connect(f"ws://127.0.0.1:{http_port}/ws/subscribe?format=binary") as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 1.0)
                    received[k] += 1
                except TimeoutError:
                    pass

    async def sample() -> None:
        while not stop.is_set():
            samples.append((time.monotonic() - t_start, rss_kib(proc.pid)))
            await asyncio.sleep(10.0)

    tasks = [asyncio.create_task(perform()), asyncio.create_task(sample())]
    tasks += [asyncio.create_task(subscribe(k)) for k in range(SUBSCRIBERS)]
    await asyncio.sleep(minutes * 60)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    await asyncio.sleep(3.0)  # stale after 1 s, then the look-ahead drains at the stream's rate
    text = urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=5).read().decode()
    proc.terminate()
    proc.wait(10)
    frames_in = metric(text, "stream_filter_frames_in_total")
    frames_out = metric(text, "stream_filter_frames_out_total")
    t = np.array([s[0] for s in samples if s[0] >= warmup * 60])
    rss = np.array([s[1] for s in samples if s[0] >= warmup * 60]) / 1024.0
    slope = float(np.polyfit(t, rss, 1)[0]) * 600.0 if len(t) >= 3 else float("nan")  # MiB per 10 min
    print(f"soak: {minutes:g} min, {PERFORMERS} performers x {FPS:g} fps ({preset}), {SUBSCRIBERS} subscribers")
    print(f"  frames sent per performer {sent}; in/out per performer: "
          + ", ".join(f"{frames_in[p]:.0f}/{frames_out.get(p, 0):.0f}" for p in sorted(frames_in)))
    print(f"  subscriber frames received: {received}")
    print(f"  RSS: start {samples[0][1] / 1024:.1f} MiB, after warm-up {rss[0]:.1f} MiB, end {rss[-1]:.1f} MiB; "
          f"slope {slope:+.3f} MiB per 10 min over {len(t)} samples (goal <= 1)")
    ok = (len(frames_in) == PERFORMERS and all(frames_in[p] == frames_out.get(p) for p in frames_in)
          and slope <= 1.0 and all(r > 0 for r in received))
    print("soak:", "PASS" if ok else "FAIL")
    if "Traceback" in "".join(out):
        print("soak: the service logged a traceback:\n" + "".join(out)[-3000:])
        ok = False
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=2.0, help="minutes left out of the memory fit")
    ap.add_argument("--preset", default="cartoony")
    args = ap.parse_args()
    return asyncio.run(soak(args.minutes, args.warmup, args.preset))


if __name__ == "__main__":
    sys.exit(main())
