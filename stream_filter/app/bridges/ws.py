"""WebSocket ingest (performers pushing frames), subscribers (engines receiving stylised frames, or the raw
input for A/B views) and the control endpoint.

Backpressure policy for subscribers: every client has a short queue per performer (:data:`SLOT_FRAMES`
encoded frames). The hub drops each new frame into it and returns; the client's own task sends what the
queues hold when its socket can take it. A client that keeps up gets every frame — several frames that
come out of the pipeline at once included — and a slow one skips the oldest (counted), never delaying the
pipeline or another client; its memory is a few frames per performer.

Fan-out: a frame is encoded once per format, and framed as a WebSocket message once (a server's frames are
not masked and no compression is negotiated, so the bytes are the same for every subscriber). A client
that keeps up — nothing queued for it, its task not sending, nothing waiting in its transport's buffer, no
``rate`` limit — gets those bytes written straight to its transport, without waking its task; any other
goes through its queue as above, so order and the skipping of a slow client are what they were.

Ingest orders frames by ``seq`` with a stream epoch (:mod:`stream_filter.epoch`): a sender that starts
counting again from 0 is a restart, not a flood of late frames. Every message is handled inside a fault
boundary: an unexpected exception is counted and closes that connection (1011), nothing else.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import orjson
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from protocols.pose.codec import (
    FrameMessage,
    Hello,
    decode_message,
    encode_frame,
    encode_hello,
    frame_from_message,
)
from stream_filter.control import Controller
from stream_filter.epoch import RESTART_BACK_FRAMES, Order, Verdict
from stream_filter.errors import DecodeError
from stream_filter.hub import Hub
from stream_filter.logs import RateLimitedLog
from stream_filter.performer import Performer
from stream_filter.pose import Frame, Layout

__all__ = ["WsIngest", "Subscribers", "Client", "ControlEndpoint", "SLOT_FRAMES", "MAX_COMMAND_BYTES"]

#: frames a subscriber's queue holds per performer before the oldest is skipped
SLOT_FRAMES = 8
#: a control command is a small JSON object; anything bigger is refused before it is parsed
MAX_COMMAND_BYTES = 64 * 1024


class WsIngest:
    """``/ws/ingest``: a ``hello`` with the skeleton, then frames (JSON or binary)."""

    def __init__(self, hub: Hub, log: RateLimitedLog, clock: Callable[[], float] = time.monotonic,
                 hello_timeout: float = 10.0) -> None:
        self.hub = hub
        self.log = log
        self.clock = clock
        self.hello_timeout = hello_timeout
        self.malformed = 0
        self.connections = 0

    def stats(self) -> dict[str, int]:
        return {"malformed": self.malformed, "connections": self.connections}

    async def _error(self, conn: ServerConnection, reason: str) -> None:
        with contextlib.suppress(ConnectionClosed):
            await conn.send(orjson.dumps({"v": 1, "type": "error", "reason": reason}).decode())

    async def handle(self, conn: ServerConnection, query: dict[str, list[str]]) -> None:
        src = f"ws {conn.remote_address[0]}:{conn.remote_address[1]}" if conn.remote_address else "ws"
        self.connections += 1
        try:
            await self._connection(conn, src)
        except Exception as e:  # the fault boundary: this connection ends, nothing else
            self.hub.faults.record("ws-ingest", e, src)
            with contextlib.suppress(Exception):
                await conn.close(1011, "internal error")

    async def _connection(self, conn: ServerConnection, src: str) -> None:
        try:
            try:
                first = await asyncio.wait_for(conn.recv(), self.hello_timeout)
            except TimeoutError:
                await conn.close(1008, "no hello")
                return
            try:
                hello = decode_message(first)
            except DecodeError as e:
                self.malformed += 1
                self.log.warn(src, "bad hello", str(e))
                await conn.close(1007, f"bad hello: {e.reason}"[:120])
                return
            if not isinstance(hello, Hello):
                await conn.close(1008, "the first message must be a hello")
                return
            await self._stream(conn, src, hello)
        except ConnectionClosed:
            pass

    async def _stream(self, conn: ServerConnection, src: str, hello: Hello) -> None:
        pid = hello.performer
        layout = Layout(hello.skeleton)
        new_layout = True
        order = Order(RESTART_BACK_FRAMES, self.hub.stale_s)
        self.hub.performer(pid, "ws", hello.fps, self.clock())  # known (and ageing) from its hello on
        async for raw in conn:
            now = self.clock()
            try:
                msg = decode_message(raw, layout.n_joints, layout.n_curves)
                if isinstance(msg, Hello):
                    if msg.performer != pid:
                        raise DecodeError("a connection carries one performer", 0)
                    layout, new_layout, hello = Layout(msg.skeleton), True, msg
                    continue
                assert isinstance(msg, FrameMessage)
                if msg.performer != pid:
                    raise DecodeError(f"frame for {msg.performer!r} on {pid!r}'s connection", 0)
                frame = frame_from_message(msg, layout)
                if not math.isfinite(frame.time):
                    raise DecodeError("t must be a finite number of seconds", 0)
            except DecodeError as e:
                self.malformed += 1
                self.hub.count(pid, "malformed")
                if self.log.warn(src, "malformed message", str(e)):
                    await self._error(conn, str(e))
                continue
            verdict = order.check(msg.seq, now)
            if verdict is Verdict.LATE:
                self.hub.count(pid, "late")
                self.log.warn(src, "late frame", f"seq {msg.seq} after {order.last:.0f}; dropped")
                continue
            self.hub.ingest(pid, "ws", frame, now, new_layout=new_layout, fps=hello.fps, seq=msg.seq,
                            restart=verdict is Verdict.RESTART)
            new_layout = False


@dataclass(eq=False)
class Client:
    conn: ServerConnection
    performers: set[str] | None
    binary: bool
    min_interval: float
    raw: bool = False  # the input as received, not the stylised output
    greeted: dict[str, Layout | None] = field(default_factory=dict)  # raw clients: layout of the last hello
    hellos: dict[str, bytes] = field(default_factory=dict)
    slots: dict[str, deque[bytes]] = field(default_factory=dict)
    event: asyncio.Event = field(default_factory=asyncio.Event)
    sent: int = 0
    skipped: int = 0
    last_send: float = 0.0
    direct: int = 0  # messages written straight to the transport (the fan-out path)
    busy: bool = False  # the client's task is sending: what comes meanwhile queues behind it
    transport: Any = None  # set when the connection allows direct writes (no extension negotiated)

    def wants(self, pid: str) -> bool:
        return self.performers is None or pid in self.performers

    def offer(self, pid: str, msg: bytes, framed: bytes | None = None) -> None:
        """Queue ``msg`` for the client's task — or, given the message ``framed`` for the wire and a client
        that keeps up with nothing ahead of it, write it to the transport now."""
        t = self.transport
        if (framed is not None and t is not None and not self.busy and not self.slots and not self.hellos
                and not self.min_interval and self.conn.protocol.state is State.OPEN and not t.is_closing()
                and not t.get_write_buffer_size()):
            t.write(framed)
            self.sent += 1
            self.direct += 1
            return
        q = self.slots.get(pid)
        if q is None:
            q = self.slots[pid] = deque(maxlen=SLOT_FRAMES)
        elif len(q) == SLOT_FRAMES:
            self.skipped += 1  # the oldest goes: latest wins for a client that cannot keep up
        q.append(msg)
        self.event.set()

    def offer_hello(self, pid: str, msg: bytes) -> None:
        self.hellos[pid] = msg
        self.slots.pop(pid, None)  # a frame of the old layout must not follow the new hello
        self.event.set()


def ws_frame(msg: bytes, text: bool) -> bytes:
    """``msg`` as one unmasked, unfragmented WebSocket message (RFC 6455 §5.2), as a server sends it."""
    n = len(msg)
    b0 = 0x81 if text else 0x82
    if n < 126:
        head = bytes((b0, n))
    elif n < 65536:
        head = bytes((b0, 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((b0, 127)) + n.to_bytes(8, "big")
    return head + msg


def _offer(clients: set[Client], pid: str, seq: int, frame: Frame) -> None:
    """One frame to every client that wants it, encoded (and framed for the wire) once per format."""
    encoded: dict[bool, tuple[bytes, bytes]] = {}
    for c in clients:
        if c.wants(pid):
            got = encoded.get(c.binary)
            if got is None:
                msg = encode_frame("binary" if c.binary else "json", pid, seq, frame)
                got = encoded[c.binary] = (msg, ws_frame(msg, not c.binary))
            c.offer(pid, got[0], got[1])


class Subscribers:
    """``/ws/subscribe?performers=a,b&format=json|binary&rate=HZ&stream=styled|raw`` and the sink that
    feeds it. ``stream=raw`` is the input as received (frames numbered like the styled ones, so a raw and a
    styled frame with the same ``seq`` are the same moment of the performance: the page's A/B plot)."""

    name = "ws"

    def __init__(self, hub: Hub, settings: dict[str, Any], log: RateLimitedLog,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.hub = hub
        self.settings = settings
        self.log = log
        self.clock = clock
        self.clients: set[Client] = set()
        self.raw_clients: set[Client] = set()
        self.refused = 0
        self._closed_sent = 0  # totals of clients gone, so the metrics counters never go back
        self._closed_skipped = 0
        hub.on_input.append(self.raw_frame)

    # -- the sink ----------------------------------------------------------------------------------------
    def _hello(self, p: Performer) -> bytes | None:
        if p.layout is None:
            return None
        return encode_hello(p.pid, p.layout.skeleton, p.fps, p.lookahead_ms)

    def hello(self, performer: Performer) -> None:
        msg = self._hello(performer)
        if msg is None:
            return
        for c in self.clients:
            if c.wants(performer.pid):
                c.offer_hello(performer.pid, msg)
        for c in self.raw_clients:
            if c.wants(performer.pid):
                c.offer_hello(performer.pid, msg)
                c.greeted[performer.pid] = performer.layout

    def raw_frame(self, performer: Performer, frame: Frame) -> None:
        """An input frame for the raw subscribers (a hub ``on_input`` callback; free when there are none)."""
        if not self.raw_clients:
            return
        pid = performer.pid
        for c in self.raw_clients:
            if not c.wants(pid):
                continue
            if c.greeted.get(pid) is not frame.layout:
                c.offer_hello(pid, encode_hello(pid, frame.layout.skeleton, performer.fps, performer.lookahead_ms))
                c.greeted[pid] = frame.layout
        _offer(self.raw_clients, pid, performer.last_seq, frame)

    def frames(self, performer: Performer, frames: list[Frame], seqs: list[int]) -> None:
        if not self.clients or not frames:
            return
        pid = performer.pid
        for f, seq in zip(frames[-SLOT_FRAMES:], seqs[-SLOT_FRAMES:], strict=True):
            _offer(self.clients, pid, seq, f)

    def reset(self, performer: Performer) -> None:
        for c in (*self.clients, *self.raw_clients):
            c.slots.pop(performer.pid, None)

    def gone(self, performer: Performer) -> None:
        msg = orjson.dumps({"v": 1, "type": "gone", "performer": performer.pid})
        for c in (*self.clients, *self.raw_clients):
            if c.wants(performer.pid):
                c.offer_hello(performer.pid, msg)
                c.greeted.pop(performer.pid, None)

    # -- the endpoint ------------------------------------------------------------------------------------
    async def handle(self, conn: ServerConnection, query: dict[str, list[str]]) -> None:
        if len(self.clients) + len(self.raw_clients) >= self.settings["max_subscribers"]:
            self.refused += 1
            await conn.close(1013, "too many subscribers")
            return
        fmt = (query.get("format") or ["json"])[0]
        names = (query.get("performers") or [""])[0]
        try:
            rate = float((query.get("rate") or [self.settings["subscribe_rate"]])[0])
        except ValueError:
            rate = -1.0
        stream = (query.get("stream") or ["styled"])[0]
        if (fmt not in ("json", "binary") or not (rate == 0 or 0 < rate <= 1000) or not math.isfinite(rate)
                or stream not in ("styled", "raw")):
            await conn.close(1008, "format is json or binary; rate is 0 (every frame) or 0 < Hz <= 1000; "
                             "stream is styled or raw")
            return
        client = Client(conn, set(n for n in names.split(",") if n) or None, fmt == "binary",
                        1.0 / rate if rate else 0.0, raw=stream == "raw")
        if not conn.protocol.extensions:  # the bytes of a message are then the same for every client
            client.transport = conn.transport
        sock = conn.transport.get_extra_info("socket")
        if sock is not None and self.settings["send_buffer"]:
            # a small kernel buffer keeps a slow client's backlog short: past it, latest-wins takes over
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.settings["send_buffer"])
        for p in self.hub.performers.values():
            if client.wants(p.pid):
                msg = self._hello(p)
                if msg is not None:
                    client.hellos[p.pid] = msg
                    if client.raw:
                        client.greeted[p.pid] = p.layout
        group = self.raw_clients if client.raw else self.clients
        group.add(client)
        client.event.set()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._send_loop(client))
                tg.create_task(self._read_loop(client))
        except* ConnectionClosed:
            pass
        finally:
            group.discard(client)
            self._closed_sent += client.sent
            self._closed_skipped += client.skipped

    async def _read_loop(self, c: Client) -> None:
        """Subscribers may narrow or widen their selection: ``{"type":"subscribe","performers":[...],
        "format":"json|binary","rate":HZ}``."""
        async for raw in c.conn:
            try:
                msg = orjson.loads(raw)
                if not isinstance(msg, dict) or msg.get("type") != "subscribe":
                    raise ValueError("expected a subscribe message")
                if "performers" in msg:
                    ps = msg["performers"]
                    c.performers = None if ps in (None, "*") else set(map(str, ps))
                if "format" in msg:
                    if msg["format"] not in ("json", "binary"):
                        raise ValueError("format is json or binary")
                    c.binary = msg["format"] == "binary"
                if "rate" in msg:
                    r = float(msg["rate"])
                    if not (r == 0 or 0 < r <= 1000):
                        raise ValueError("rate is 0 or in (0, 1000]")
                    c.min_interval = 1.0 / r if r else 0.0
            except (ValueError, TypeError, orjson.JSONDecodeError) as e:
                await c.conn.send(orjson.dumps({"v": 1, "type": "error", "reason": str(e)}).decode())
        raise ConnectionClosed(None, None)

    async def _send_loop(self, c: Client) -> None:
        while True:
            await c.event.wait()
            c.event.clear()
            c.busy = True  # from here, new frames queue behind what this turn sends
            try:
                if c.min_interval:
                    wait = c.last_send + c.min_interval - self.clock()
                    if wait > 0:
                        await asyncio.sleep(wait)
                hellos, c.hellos = c.hellos, {}
                slots, c.slots = c.slots, {}
                for m in hellos.values():
                    await c.conn.send(m, text=m[:1] == b"{")  # JSON as text frames, without a decode copy
                for q in slots.values():
                    if c.min_interval and len(q) > 1:  # a client that asked for a lower rate wants the latest
                        c.skipped += len(q) - 1
                        q = deque((q[-1],))
                    for m in q:
                        await c.conn.send(m, text=m[:1] == b"{")
                    c.sent += len(q)
            finally:
                c.busy = bool(c.hellos or c.slots)  # more came while sending: the next turn sends it first
            c.last_send = self.clock()

    def stats(self) -> dict[str, int]:
        everyone = (*self.clients, *self.raw_clients)
        return {"subscribers": len(self.clients), "raw_subscribers": len(self.raw_clients),
                "sent": self._closed_sent + sum(c.sent for c in everyone),
                "skipped": self._closed_skipped + sum(c.skipped for c in everyone), "refused": self.refused}


class ControlEndpoint:
    """``/ws/control``: JSON commands in, one reply each (``id`` echoed), in order.

    ``{"id": 7, "op": "set", "performer": "alice", "params": {"exaggerate": {"amount": 1.4}}}`` →
    ``{"v": 1, "type": "result", "id": 7, "ok": true, "result": {...}}`` or ``"ok": false`` with ``"error"``
    naming the key, the value and what is allowed. The command model is :mod:`stream_filter.control`."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self.connections = 0

    async def handle(self, conn: ServerConnection, query: dict[str, list[str]]) -> None:
        src = f"{conn.remote_address[0]}:{conn.remote_address[1]}" if conn.remote_address else "?"
        self.connections += 1
        try:
            async for raw in conn:
                msg_id: Any = None
                reply: dict[str, Any]
                if len(raw) > MAX_COMMAND_BYTES:
                    why = f"a command of {len(raw)} bytes: at most {MAX_COMMAND_BYTES}"
                    self.controller.reject("ws", src, why)
                    reply = {"ok": False, "error": why}
                else:
                    try:
                        msg = orjson.loads(raw)
                    except orjson.JSONDecodeError as e:
                        self.controller.reject("ws", src, f"not JSON: {e}")
                        reply = {"ok": False, "error": f"not JSON: {e}"}
                    else:
                        if isinstance(msg, dict):
                            msg_id = msg.pop("id", None)
                        try:
                            reply = self.controller.handle("ws", src, msg)
                        except Exception as e:  # the fault boundary: this command fails, nothing else
                            self.controller.hub.faults.record("control", e, f"ws {src}")
                            reply = {"ok": False, "error": "internal error (logged)"}
                await conn.send(orjson.dumps({"v": 1, "type": "result", "id": msg_id, **reply}).decode())
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1
