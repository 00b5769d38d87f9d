"""The far side of tests/test_vmc_fairness.py's live test, in a process of its own (spawned: everything here
is importable and nothing runs on import): the hostile sources, and the receiver that times the relay's
output. Out of the test's process, so that neither competes with the relay for its interpreter lock and
the times are what a receiver sees."""

from __future__ import annotations

import contextlib
import math
import random
import socket
import struct
import time
from typing import Any

from protocols.osc import codec as osc
from protocols.vmc.codec import BLEND_APPLY, BONE, TIME

GOOD = 3
HOSTILE = 8
FPS = 60.0
ID_Y = 1000.0  # Hips' y is ID_Y + performer: no hostile datagram has it
HIPS = osc.encode_string(BONE) + osc.encode_string(",sfffffff") + osc.encode_string("Hips")
BIG = osc.encode_bundle([osc.encode_message(f"/x/{j}", [j]) for j in range(300)])


def good_frame(k: int, i: int) -> bytes:
    """Frame ``i`` of good performer ``k``: Hips at (i, ID_Y + k, 0) names it (the neutral relay is bit-exact)."""
    msgs = [osc.encode_message(TIME, [i / FPS])]
    for b, name in enumerate(("Hips", "Spine", "Chest", "Head")):
        pos = (float(i), ID_Y + k, 0.0) if b == 0 else (0.0, 0.1, 0.0)
        half = 0.5 * math.sin(0.05 * i + 0.3 * b)
        msgs.append(osc.encode_message(BONE, [name, *pos, 0.0, math.sin(half), 0.0, math.cos(half)]))
    return osc.encode_bundle([*msgs, osc.encode_message(BLEND_APPLY)])


def hostile_pool(seed: int = 16) -> list[bytes]:
    """Issue 16's mix: arrays nested 2,000 deep, 300-message bundles, bit-flipped frames, random bytes."""
    r = random.Random(seed)
    deep = osc.encode_string("/VMC/Ext/Thru") + osc.encode_string("," + "[" * 2000 + "]" * 2000)
    out = []
    for j in range(200):
        if j % 4 == 0:
            out.append(deep)
        elif j % 4 == 1:
            out.append(BIG)
        elif j % 4 == 2:
            d = bytearray(good_frame(r.randrange(GOOD), r.randrange(1000)))
            for _ in range(r.randrange(1, 6)):
                d[r.randrange(len(d))] ^= 1 << r.randrange(8)
            out.append(bytes(d))
        else:
            out.append(r.randbytes(r.randrange(1, 1500)))
    return out


def peer(to_q: Any, rate: float, port_q: Any, hostile_on: Any, full_on: Any, hostile_off: Any, stop: Any,
         received: Any, result_q: Any) -> None:
    """Receive and time the relay's output (on the port put to ``port_q``) until ``stop``; between
    ``hostile_on`` and ``hostile_off``, send hostile datagrams to the relay (the address got from ``to_q``) at
    up to ``rate`` datagrams/s in all: random bytes only (cheap to refuse) until ``full_on``, then the mix.
    ``received``: a shared count of the good frames seen."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    port_q.put(rx.getsockname()[1])
    to = tuple(to_q.get(timeout=60))
    socks = []
    for _ in range(HOSTILE):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    pool = hostile_pool()
    cheap = [d for j, d in enumerate(pool) if j % 4 == 3]
    got: dict[tuple[int, int], float] = {}
    order: list[tuple[int, int]] = []
    sent = 0
    t_on = t_off = 0.0
    while not stop.is_set():
        while True:
            try:
                d = rx.recv(65536)
            except BlockingIOError:
                break
            at = d.find(HIPS)
            if at >= 0:
                x, y = struct.unpack_from(">2f", d, at + len(HIPS))
                if y >= ID_Y:
                    who = (int(y - ID_Y), int(x))
                    order.append(who)
                    if who not in got:
                        got[who] = time.monotonic()
                        received.value += 1
        if hostile_on.is_set() and not t_off:
            now = time.monotonic()
            t_on = t_on or now
            if hostile_off.is_set():
                t_off = now
            for _ in range(int((now - t_on) * rate) - sent):
                with contextlib.suppress(OSError):  # a full send buffer: that one is not sent
                    d = pool[sent % len(pool)] if full_on.is_set() else cheap[sent % len(cheap)]
                    socks[sent % HOSTILE].sendto(d, to)
                sent += 1
        time.sleep(0.001)
    result_q.put({"got": got, "order": order, "sent": sent, "rate": sent / max(1e-9, t_off - t_on)})
