"""Chaos (issue 9): four performers stream through the neutral relay while a fifth source throws a random
mix of every bad input issue 9 found at every port for 30 s. The four must come out bit-exact, the
service must answer /healthz and /ws/control throughout, count no internal error, and stop on SIGTERM.
The service runs as its own process (the CLI), as in production.

Every bound is what the host delivered in the same run (issue 16, item 12), so the test holds on a host
several times slower or busy: the frames compared are those the good senders did send, the hostile
traffic is whatever rate its sender reached (reported; it goes on until every kind has been tried),
an answer is late against the service's own round trip before the chaos began, a silence against the
longest one seen during it, and SIGTERM is answered within the time the same host took to start the
service."""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import re
import signal
import socket
import struct
import threading
import time
import urllib.request

import pytest
from netutil import StrictReceiver, UdpReceiver, start_cli
from websockets.asyncio.client import connect

from protocols.osc import codec as osc
from protocols.pose.codec import encode_frame_binary, encode_hello
from protocols.vmc.codec import BLEND_APPLY, BLEND_VAL, BONE, TIME
from stream_filter.synthetic import SyntheticPerformer

pytestmark = pytest.mark.timeout(240)

SECONDS = float(os.environ.get("STREAM_FILTER_CHAOS_S", "30"))
GOOD = 4
FPS = 60.0
BONES = ("Hips", "Spine", "Chest", "Head", "LeftUpperArm", "LeftLowerArm", "RightUpperArm", "RightHand")


def _good_frame(k: int, i: int) -> tuple[bytes, dict[str, tuple[float, ...]]]:
    """Frame ``i`` of good performer ``k``, and the float32 values a receiver must see for each bone."""
    msgs = [osc.encode_message(TIME, [i / FPS])]
    want: dict[str, tuple[float, ...]] = {}
    for b, name in enumerate(BONES):
        a = 0.37 * k + 0.05 * i + 0.3 * b
        half = 0.5 * math.sin(a)
        q = (math.sin(half) * 0.6, math.sin(half) * 0.8, 0.0, math.cos(half))
        args = (0.01 * b, 0.1 + 0.01 * k, -0.02 * b, *q)
        msgs.append(osc.encode_message(BONE, [name, *args]))
        want[name] = tuple(struct.unpack(">7f", struct.pack(">7f", *args)))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)]), want


UDP_KINDS = ("random", "nested", "t-nan", "t-inf", "t-future", "t-restart", "t-repeat", "bone-nan", "bone-zero",
             "blends", "unknown-5000", "oversize", "deep-bundles", "flip", "osc-nested", "osc-nan", "osc-timetag",
             "osc-char", "osc-5000", "osc-random")
WS_KINDS = ("bad-hello", "nan-t", "rehello-fewer", "hello-only", "long-id", "seq-wrap", "big-command", "patterns",
            "region", "retime", "not-json", "dup-origin", "rebind", "methods", "garbage")


def _nested_arrays(depth: int) -> bytes:
    return osc.encode_string("/VMC/Ext/Thru") + osc.encode_string("," + "[" * depth + "]" * depth)


class Chaos:
    """Everything issue 9 listed, at random (seeded), at the VMC, OSC-control and HTTP ports."""

    def __init__(self, vmc: tuple[str, int], osc_port: int, http_port: int, seed: int = 9) -> None:
        self.vmc, self.osc, self.http = vmc, ("127.0.0.1", osc_port), http_port
        self.rng = random.Random(seed)
        self.socks = [self._udp() for _ in range(16)]
        self.sent = 0
        self.kinds: dict[str, int] = {}
        self.tried: dict[str, int] = {}  # by kind, sent or not (a datagram over 64 KiB never leaves)
        self.t = 0.0

    @staticmethod
    def _udp() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def _send(self, data: bytes, to: tuple[str, int], kind: str) -> None:
        self.tried[kind] = self.tried.get(kind, 0) + 1
        k = self.rng.randrange(len(self.socks))
        if self.rng.random() < 0.05:  # now and then a source never seen before
            self.socks[k].close()
            self.socks[k] = self._udp()
        s = self.socks[k]
        try:
            s.sendto(data, to)
        except OSError:
            return
        self.sent += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def covered(self) -> bool:
        """Every kind of bad datagram tried a few times, every kind of bad exchange at least once."""
        return (len(self.tried) == len(UDP_KINDS) and min(self.tried.values()) >= 5
                and all(("ws:" + k) in self.kinds for k in WS_KINDS))

    def frame(self, t: float, bones: list[bytes], extra: list[bytes] | None = None) -> bytes:
        return osc.encode_bundle([osc.encode_message(TIME, [t]), *bones, *(extra or []),
                                  osc.encode_message(BLEND_APPLY)])

    def udp_once(self) -> None:
        r = self.rng
        self.t += 1 / FPS
        good_bone = osc.encode_message(BONE, ["Hips", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        kind = r.choice(UDP_KINDS)
        if kind == "random":
            self._send(r.randbytes(r.randrange(1, 1500)), self.vmc, kind)
        elif kind == "nested":
            self._send(_nested_arrays(2000), self.vmc, kind)
        elif kind in ("t-nan", "t-inf", "t-future", "t-restart", "t-repeat"):
            t = {"t-nan": math.nan, "t-inf": math.inf, "t-future": 1e9, "t-restart": 0.0, "t-repeat": 1.0}[kind]
            self._send(self.frame(t, [good_bone]), self.vmc, kind)
        elif kind == "bone-nan":
            bad = osc.encode_message(BONE, ["Jaw", math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            self._send(self.frame(self.t, [good_bone, bad]), self.vmc, kind)
        elif kind == "bone-zero":
            bad = osc.encode_message(BONE, ["Neck", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            self._send(self.frame(self.t, [good_bone, bad]), self.vmc, kind)
        elif kind == "blends":
            names = [osc.encode_message(BLEND_VAL, [f"x{r.randrange(10**9)}", 0.5]) for _ in range(40)]
            self._send(self.frame(self.t, [good_bone], names), self.vmc, kind)
        elif kind == "unknown-5000":
            self._send(osc.encode_bundle([osc.encode_message("/z", [])] * 5000), self.vmc, kind)
        elif kind == "oversize":
            self._send(b"\x00" * 65000, self.vmc, kind)
        elif kind == "deep-bundles":
            b = osc.encode_message("/z", [])
            for _ in range(40):
                b = osc.encode_bundle([b])
            self._send(b, self.vmc, kind)
        elif kind == "flip":
            d = bytearray(self.frame(self.t, [good_bone]))
            for _ in range(r.randrange(1, 6)):
                d[r.randrange(len(d))] ^= 1 << r.randrange(8)
            self._send(bytes(d), self.vmc, kind)
        elif kind == "osc-nested":
            self._send(_nested_arrays(2000).replace(b"/VMC/Ext/Thru", b"/stream_filter"), self.osc, kind)
        elif kind == "osc-nan":
            self._send(osc.encode_message("/stream_filter/chaos/bypass", [math.nan]), self.osc, kind)
        elif kind == "osc-timetag":
            self._send(osc.encode_message("/stream_filter/chaos/timing/steps", [osc.TimeTag(1)]), self.osc, kind)
        elif kind == "osc-char":
            self._send(osc.encode_message("/stream_filter/chaos/bypass", [osc.Char("1")]), self.osc, kind)
        elif kind == "osc-5000":
            self._send(osc.encode_bundle([osc.encode_message("/nope", [1])] * 5000), self.osc, kind)
        else:
            self._send(r.randbytes(r.randrange(4, 400)), self.osc, kind)

    async def ws_once(self) -> None:
        """One hostile WebSocket or HTTP exchange, with a timeout: refusals and closes are fine."""
        r = self.rng
        base = f"ws://127.0.0.1:{self.http}"
        kind = r.choice(WS_KINDS)
        self.kinds["ws:" + kind] = self.kinds.get("ws:" + kind, 0) + 1
        syn = SyntheticPerformer(fps=FPS).frames(0, 12)
        sk = syn.layout.skeleton
        try:
            async with asyncio.timeout(3):
                if kind in ("bad-hello", "nan-t", "rehello-fewer", "hello-only", "long-id", "seq-wrap"):
                    async with connect(base + "/ws/ingest") as ws:
                        pid = "é" * 128 if kind == "long-id" else f"chaos-ws-{r.randrange(4)}"
                        if kind == "bad-hello":
                            await ws.send(json.dumps({"v": 1, "type": "hello", "performer": pid, "skeleton": 7}))
                            return
                        await ws.send(encode_hello(pid if len(pid.encode()) <= 128 else "x", sk, None))
                        if kind == "hello-only":
                            return
                        for i in range(12):
                            f = syn.frame(i)
                            seq = (2**32 - 1) if kind == "seq-wrap" and i == 3 else i
                            data = bytearray(encode_frame_binary("x" if kind == "long-id" else pid, seq, f))
                            if kind == "nan-t":
                                struct.pack_into("<d", data, 12, math.nan if i % 2 else math.inf)
                            await ws.send(bytes(data))
                        if kind == "rehello-fewer":
                            small = type(sk)(sk.names[:6], sk.parents[:6], sk.offsets[:6])
                            await ws.send(encode_hello(pid, small, None))
                            await ws.send(json.dumps({"v": 1, "type": "frame", "performer": pid, "seq": 99,
                                                      "t": 1.0, "rot": [[0, 0, 0, 1]] * 6}))
                elif kind in ("big-command", "patterns", "region", "retime", "not-json"):
                    async with connect(base + "/ws/control", max_size=None) as ws:
                        who = f"chaos-ws-{r.randrange(4)}"
                        msg: object = {
                            "big-command": {"op": "set", "performer": who, "params": {"x": "y" * 1_000_000}},
                            "patterns": {"op": "set", "performer": who,
                                         "params": {"exaggerate": {"joints": {f"B{i}*": 0.5 for i in range(50_000)}}}},
                            "region": {"op": "set", "performer": who, "params": {"cartoon": {"joints": {"@tail": 1}}}},
                            "retime": {"op": "set", "performer": who, "params": {"timing": {"mode": "retime"}}},
                            "not-json": None,
                        }[kind]
                        await ws.send("{nope" if msg is None else json.dumps(msg))
                        await ws.recv()
                else:
                    await asyncio.get_running_loop().run_in_executor(None, self._raw_http, kind)
        except Exception:  # the service refusing or closing is the expected outcome
            pass

    def _raw_http(self, kind: str) -> None:
        upgrade = (b"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                   b"Sec-WebSocket-Version: 13\r\n\r\n")
        req = {
            "dup-origin": b"GET /ws/control HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: http://a\r\nOrigin: http://b\r\n"
                          + upgrade,
            "rebind": b"GET /ws/control HTTP/1.1\r\nHost: attacker.example\r\nOrigin: http://attacker.example\r\n"
                      + upgrade,
            "methods": self.rng.choice([b"DELETE", b"TRACE", b"PATCH"]) + b" / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
            "garbage": self.rng.randbytes(200),
        }[kind]
        with socket.create_connection(("127.0.0.1", self.http), timeout=2) as s:
            s.sendall(req)
            with __import__("contextlib").suppress(OSError):
                s.recv(4096)


async def test_chaos_leaves_four_performers_bit_exact_and_the_service_answering() -> None:
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(GOOD)]
    receivers = [UdpReceiver().start() for _ in range(GOOD)]
    for s in senders:
        s.bind(("127.0.0.1", 0))
    routes = ",".join(f'"vmc-127.0.0.1-{s.getsockname()[1]}" = ["{rx.addr}"]' for s, rx in zip(senders, receivers,
                                                                                             strict=True))
    t_start = time.monotonic()
    proc, http_port, seen = start_cli(
        "run", "--preset", "neutral", "--set", "vmc.performer_by=address", "--set", "vmc.targets=[]",
        "--set", f"vmc.routes={{{routes}}}", "--set", "service.stats_s=0")
    started = time.monotonic() - t_start  # imports, JIT, binding: more work than stopping, on this host now
    output: list[str] = [seen]
    assert proc.stdout is not None
    drain = threading.Thread(target=lambda: output.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    drain.start()  # a full pipe would block the service's logging, and so the service
    try:
        vmc_port = int(re.search(r"vmc in udp://127\.0\.0\.1:(\d+)", seen).group(1))  # type: ignore[union-attr]
        osc_port = int(re.search(r"osc control udp://127\.0\.0\.1:(\d+)", seen).group(1))  # type: ignore[union-attr]
        to = ("127.0.0.1", vmc_port)
        chaos = Chaos(to, osc_port, http_port)
        wanted: list[list[dict[str, tuple[float, ...]]]] = [[] for _ in range(GOOD)]
        misses: list[str] = []
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        async def round_trip() -> float:
            """/healthz (liveness) and a /ws/control ``list``; the seconds they took."""
            t0 = time.monotonic()
            status = await loop.run_in_executor(None, lambda: urllib.request.urlopen(
                f"http://127.0.0.1:{http_port}/healthz?probe=live", timeout=60).status)
            if status != 200:
                misses.append(f"healthz {status}")
            async with asyncio.timeout(60), connect(f"ws://127.0.0.1:{http_port}/ws/control") as ws:
                await ws.send(json.dumps({"op": "list"}))
                if not json.loads(await ws.recv())["ok"]:
                    misses.append("control not ok")
            return time.monotonic() - t0

        # what an answer takes on this host now, before the chaos: late is 50 times that (at least 2.5 s)
        calm_rtt = max([await round_trip() for _ in range(5)])
        late = max(2.5, 50 * calm_rtt)
        rtts: list[float] = []

        async def good() -> None:
            start = time.monotonic()
            i = 0
            while not stop.is_set():
                for k, s in enumerate(senders):
                    data, want = _good_frame(k, i)
                    s.sendto(data, to)
                    wanted[k].append(want)
                i += 1
                await asyncio.sleep(max(0.0, start + i / FPS - time.monotonic()))

        async def udp_chaos() -> None:
            while not stop.is_set():
                for _ in range(3):
                    chaos.udp_once()
                await asyncio.sleep(0.005)

        async def ws_chaos() -> None:
            while not stop.is_set():
                await chaos.ws_once()
                await asyncio.sleep(0.02)

        async def monitor() -> None:
            """/healthz and /ws/control every 0.5 s, each answered before it is late."""
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    rtts.append(await asyncio.wait_for(round_trip(), late))
                except Exception as e:
                    misses.append(f"{type(e).__name__} after {time.monotonic() - t0:.2f} s (late: {late:.2f} s)")
                await asyncio.sleep(0.5)

        tasks = [asyncio.create_task(c()) for c in (good, udp_chaos, ws_chaos, monitor)]
        t_chaos = time.monotonic()
        # SECONDS of chaos, and longer on a host too slow to have tried every kind by then
        while time.monotonic() - t_chaos < SECONDS or not chaos.covered():
            await asyncio.sleep(0.1)
        stop.set()
        await asyncio.gather(*tasks)
        chaos_s = time.monotonic() - t_chaos
        hostile_rate = chaos.sent / chaos_s  # what the hostile sender reached
        # the last frames drain after the performers go quiet. On a slow host the hostile mix can keep the
        # service's core busy, so the good frames wait in the socket queue and come out late (never lost,
        # never reordered): wait while they still come, and fail only when they stop coming short — nothing for
        # 5 s, or for 10 times the slowest answer the service gave during the chaos if that is longer
        silence = max(5.0, 10 * max(rtts, default=late))
        t_stop = time.monotonic()
        progress = (t_stop, -1)
        while time.monotonic() < t_stop + 120:
            have = sum(len(rx.datagrams) for rx in receivers)
            if all(len(rx.datagrams) >= len(w) for rx, w in zip(receivers, wanted, strict=True)):
                break
            if have != progress[1]:
                progress = (time.monotonic(), have)
            elif time.monotonic() - progress[0] > silence:
                break  # nothing for that long: what is missing is lost
            await asyncio.sleep(0.1)
        drained = time.monotonic() - t_stop
        assert misses == [], f"the service did not answer: {misses[:5]}"
        for k, (rx, want) in enumerate(zip(receivers, wanted, strict=True)):
            strict = StrictReceiver()
            for d, _ in rx.datagrams:
                strict.feed(d)
            got = [{b: f[b] for b in BONES} for f in strict.frames]
            assert len(got) == len(want), f"performer {k}: {len(got)} of {len(want)} frames"
            assert got == want, f"performer {k} is not bit-exact"
        text = urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=5).read().decode()
        errors = re.findall(r"^stream_filter_internal_errors_total\{.*\} (\S+)$", text, re.M)
        assert sum(float(x) for x in errors) == 0, [ln for ln in text.splitlines() if "internal_errors" in ln]
        assert chaos.covered(), (chaos.tried, chaos.kinds)  # (the chaos went on until it was)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(max(10.0, 5 * started))
        stopped = time.monotonic() - t0
        exchanges = sum(v for k, v in chaos.kinds.items() if k.startswith("ws:"))
        print(f"chaos: {chaos_s:.0f} s, {chaos.sent} hostile datagrams ({hostile_rate:.0f}/s) and {exchanges} hostile "
              f"WebSocket/HTTP exchanges of {len(chaos.kinds)} kinds; {GOOD} performers x {len(wanted[0])} frames "
              f"bit-exact, the last {drained:.1f} s after the senders stopped; answers in {1000 * calm_rtt:.0f} ms "
              f"before, at most {1000 * max(rtts, default=0):.0f} ms during; SIGTERM to exit {stopped:.2f} s "
              f"(started in {started:.2f} s); never sent (over 64 KiB): {sorted(set(chaos.tried) - set(chaos.kinds))}")
        assert proc.returncode == 0, f"exit status {proc.returncode} after SIGTERM"
        assert stopped < max(2.0, started), f"SIGTERM to exit {stopped:.2f} s; the service started in {started:.2f} s"
        drain.join(5)
        out = "".join(output)
        assert "Traceback" not in out, out[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
        for rx in receivers:
            rx.close()
        for s in senders:
            s.close()
