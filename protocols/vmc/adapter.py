"""Thin asyncio adapter for VMC over UDP: a listener that yields batches of datagrams, and a sender.

Backpressure policy (UDP cannot be paused): the listener's pending batch is bounded — beyond
``max_pending`` datagrams, new ones are dropped and counted; a per-source token bucket drops a flood
from one sender (counted, logged at a limited rate) before it costs any decoding. The receive buffer is
raised (``SO_RCVBUF``) because on this kind of VM loss under host stalls is set by buffer depth, not CPU
(PROTOCOLS.md §6).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["UdpListener", "UdpSender", "TokenBucket", "ListenerStats", "set_rcvbuf"]

Address = tuple[str, int]
Received = tuple[Address, bytes, float]


SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def set_rcvbuf(sock: socket.socket, size: int) -> None:
    """Ask for a receive buffer of ``size`` bytes: past ``net.core.rmem_max`` when the process may
    (``SO_RCVBUFFORCE``, Linux, CAP_NET_ADMIN), else as much as the system allows."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


class TokenBucket:
    """``rate`` events a second with bursts of ``burst``; :meth:`take` says whether one may pass."""

    __slots__ = ("burst", "rate", "stamp", "tokens")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate = rate
        self.burst = burst
        self.tokens = burst
        self.stamp = now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class ListenerStats:
    received: int = 0
    overflow: int = 0  # dropped because the consumer fell behind
    oversize: int = 0
    flood: int = 0  # dropped by a source's rate limit
    flood_sources: dict[Address, int] = field(default_factory=dict)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpListener) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner._received(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        self.owner.errors += 1


class UdpListener:
    """Listen on ``host:port``; ``async for batch in listener`` yields lists of ``(source, data, t)``."""

    def __init__(self, host: str, port: int, *, rcvbuf: int = 4 * 1024 * 1024, max_packet: int = 65536,
                 rate_limit: int = 0, max_pending: int = 50_000,
                 clock: Callable[[], float] = time.monotonic,
                 on_flood: Callable[[Address], None] | None = None) -> None:
        self.host = host
        self.port = port
        self.rcvbuf = rcvbuf
        self.max_packet = max_packet
        self.rate_limit = rate_limit
        self.max_pending = max_pending
        self.clock = clock
        self.on_flood = on_flood
        self.stats = ListenerStats()
        self.errors = 0
        self._pending: list[Received] = []
        self._event = asyncio.Event()
        self._buckets: dict[Address, TokenBucket] = {}
        self._transport: asyncio.DatagramTransport | None = None
        self._closed = False
        self.effective_rcvbuf = 0

    async def start(self) -> UdpListener:
        loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        if self.rcvbuf:
            set_rcvbuf(sock, self.rcvbuf)
        self.effective_rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        sock.bind((self.host, self.port))
        sock.setblocking(False)
        self.port = sock.getsockname()[1]
        transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        self._transport = transport
        return self

    def _received(self, data: bytes, addr: Address) -> None:
        st = self.stats
        st.received += 1
        if len(data) > self.max_packet:
            st.oversize += 1
            return
        now = self.clock()
        if self.rate_limit:
            b = self._buckets.get(addr)
            if b is None:
                if len(self._buckets) > 4096:  # bounded under a spray of spoofed sources
                    self._buckets.clear()
                b = self._buckets[addr] = TokenBucket(self.rate_limit, self.rate_limit / 4 + 16, now)
            if not b.take(now):
                st.flood += 1
                st.flood_sources[addr] = st.flood_sources.get(addr, 0) + 1
                if len(st.flood_sources) > 1024:
                    st.flood_sources.clear()
                if self.on_flood is not None:
                    self.on_flood(addr)
                return
        if len(self._pending) >= self.max_pending:
            st.overflow += 1
            return
        self._pending.append((addr, data, now))
        if len(self._pending) == 1:
            self._event.set()

    def __aiter__(self) -> AsyncIterator[list[Received]]:
        return self._batches()

    async def _batches(self) -> AsyncIterator[list[Received]]:
        while not self._closed:
            await self._event.wait()
            self._event.clear()
            batch, self._pending = self._pending, []
            if batch:
                yield batch

    def close(self) -> None:
        self._closed = True
        self._event.set()
        if self._transport is not None:
            self._transport.close()


class UdpSender:
    """One socket sending to any address; what comes back to it (a receiver's ``Set/Period`` or
    ``Set/Req``) is handed to ``on_reply``."""

    def __init__(self, on_reply: Callable[[bytes, Address], None] | None = None, host: str = "0.0.0.0") -> None:
        self.on_reply = on_reply
        self.host = host
        self.sent = 0
        self.errors = 0
        self._transport: asyncio.DatagramTransport | None = None

    async def start(self) -> UdpSender:
        loop = asyncio.get_running_loop()
        owner = self

        class Reply(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                if owner.on_reply is not None:
                    owner.on_reply(data, (addr[0], addr[1]))

            def error_received(self, exc: Exception) -> None:  # ICMP port unreachable on loopback
                owner.errors += 1

        transport, _ = await loop.create_datagram_endpoint(Reply, local_addr=(self.host, 0))
        self._transport = transport
        return self

    @property
    def port(self) -> int:
        assert self._transport is not None
        return int(self._transport.get_extra_info("sockname")[1])

    def send(self, data: Any, addr: Address) -> None:
        if self._transport is None or self._transport.is_closing():
            return
        try:
            self._transport.sendto(data, addr)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
