"""A reconnecting MQTT 5 link over aiomqtt 2.x — thin: topics and payloads are the bridge's business.

``async for message in link.messages()`` yields incoming messages across reconnects (connecting with
exponential backoff, 0.25 s up to ``max_backoff``), re-subscribing and re-announcing after each one.
Publishing never waits on the broker: :meth:`publish_nowait` puts the message in a bounded queue that a
writer task drains, and while the broker is away frames are dropped and counted, never queued without
bound (PROTOCOLS.md §4, STYLE.md §7). Nagle's algorithm is off on the client socket (TCP_NODELAY: 9–17 ms
of latency otherwise, PROTOCOLS.md §6).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

__all__ = ["MqttLink", "LinkStats", "publish_properties"]

log = logging.getLogger("stream_filter.mqtt")
QUEUE_FULL = "Message queue is full"


class _ClientLog(logging.Filter):
    """aiomqtt logs one warning per message it drops when its inbound queue is full — a log flood under
    overload. This filter counts those drops (``dropped_inbound``) and lets one line through per
    ``interval`` with the count since the last."""

    def __init__(self, stats: LinkStats, interval: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.stats = stats
        self.interval = interval
        self.clock = clock
        self._last = -float("inf")
        self._quiet = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if QUEUE_FULL not in str(record.msg):
            return True
        self.stats.dropped_inbound += 1
        now = self.clock()
        if now - self._last < self.interval:
            self._quiet += 1
            return False
        more = f" (and {self._quiet} more in the last {self.interval:g} s)" if self._quiet else ""
        record.msg = f"mqtt inbound queue full: a frame dropped{more}; the relay is overloaded"
        record.args = None
        self._last, self._quiet = now, 0
        return True


def publish_properties(expiry_s: int | None = None, user: dict[str, str] | None = None) -> Properties | None:
    if not expiry_s and not user:
        return None
    props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
    if expiry_s:
        props.MessageExpiryInterval = int(expiry_s)
    if user:
        props.UserProperty = list(user.items())
    return props


@dataclass
class LinkStats:
    connects: int = 0
    disconnects: int = 0
    published: int = 0
    dropped_offline: int = 0
    dropped_full: int = 0
    received: int = 0
    dropped_inbound: int = 0  # arrived while the inbound queue was full (the relay fell behind)


@dataclass
class _Out:
    topic: str
    payload: bytes
    qos: int
    retain: bool
    properties: Properties | None


@dataclass
class MqttLink:
    host: str
    port: int
    client_id: str
    will: tuple[str, bytes] | None = None  # retained Last Will: (topic, payload)
    keepalive: int = 5
    max_queue: int = 1024
    max_backoff: float = 5.0
    on_connect: list[Callable[[], list[tuple[str, bytes, bool]]]] = field(default_factory=list)
    stats: LinkStats = field(default_factory=LinkStats)
    connected: bool = False

    def __post_init__(self) -> None:
        self._subs: set[str] = set()
        self._client: aiomqtt.Client | None = None
        self._out: asyncio.Queue[_Out] = asyncio.Queue(self.max_queue)
        self._stop = False
        self._connected_evt = asyncio.Event()
        # aiomqtt's own log, with its per-message overload warning counted and rate-limited
        self._client_log = logging.getLogger(f"stream_filter.mqtt.client.{self.client_id}")
        if not any(isinstance(f, _ClientLog) for f in self._client_log.filters):
            self._client_log.addFilter(_ClientLog(self.stats))

    # -- subscriptions (kept across reconnects) --------------------------------------------------------
    async def subscribe(self, topic: str) -> None:
        self._subs.add(topic)
        if self._client is not None and self.connected:
            with contextlib.suppress(aiomqtt.MqttError):
                await self._client.subscribe(topic, qos=0)

    async def unsubscribe(self, topic: str) -> None:
        self._subs.discard(topic)
        if self._client is not None and self.connected:
            with contextlib.suppress(aiomqtt.MqttError):
                await self._client.unsubscribe(topic)

    # -- publishing --------------------------------------------------------------------------------------
    def publish_nowait(self, topic: str, payload: bytes, qos: int = 0, retain: bool = False,
                       properties: Properties | None = None) -> bool:
        """Queue a message for the broker; ``False`` (and counted) when offline or the queue is full."""
        if not self.connected:
            self.stats.dropped_offline += 1
            return False
        try:
            self._out.put_nowait(_Out(topic, payload, qos, retain, properties))
        except asyncio.QueueFull:
            self.stats.dropped_full += 1
            return False
        return True

    async def _writer(self, client: aiomqtt.Client) -> None:
        while True:
            m = await self._out.get()
            await client.publish(m.topic, m.payload, qos=m.qos, retain=m.retain, properties=m.properties)
            self.stats.published += 1

    # -- the connection loop ---------------------------------------------------------------------------------
    async def wait_connected(self, timeout: float) -> None:
        await asyncio.wait_for(self._connected_evt.wait(), timeout)

    async def messages(self) -> AsyncIterator[aiomqtt.Message]:
        backoff = 0.25
        will = aiomqtt.Will(self.will[0], self.will[1], qos=1, retain=True) if self.will else None
        while not self._stop:
            try:
                async with aiomqtt.Client(
                    self.host, self.port, identifier=self.client_id, protocol=aiomqtt.ProtocolVersion.V5,
                    will=will, keepalive=self.keepalive, timeout=5.0,
                    socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)],
                    max_queued_incoming_messages=4096, logger=self._client_log,
                ) as client:
                    self._client = client
                    self.connected = True
                    self.stats.connects += 1
                    backoff = 0.25
                    while not self._out.empty():  # stale frames from before the outage
                        self._out.get_nowait()
                    for topic in sorted(self._subs):
                        await client.subscribe(topic, qos=0)
                    for hook in self.on_connect:
                        for topic, payload, retain in hook():
                            await client.publish(topic, payload, qos=1 if retain else 0, retain=retain)
                    self._connected_evt.set()
                    writer = asyncio.create_task(self._writer(client), name="mqtt-writer")
                    try:
                        async for message in client.messages:
                            self.stats.received += 1
                            yield message
                    finally:
                        writer.cancel()
                        with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                            await writer
            except aiomqtt.MqttError as e:
                if self.connected:
                    log.warning("mqtt %s:%d: connection lost (%s); reconnecting", self.host, self.port, e)
                    self.stats.disconnects += 1
                else:
                    log.warning("mqtt %s:%d: cannot connect (%s); retrying in %.2f s", self.host, self.port, e,
                                backoff)
            finally:
                self.connected = False
                self._client = None
                self._connected_evt.clear()
            if self._stop:
                break
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.max_backoff)

    async def publish_now(self, topic: str, payload: bytes, retain: bool = True) -> None:
        """Publish and wait (status and config replies, not frames)."""
        if self._client is not None and self.connected:
            with contextlib.suppress(aiomqtt.MqttError):
                await self._client.publish(topic, payload, qos=1, retain=retain)

    def stop(self) -> None:
        self._stop = True

    @property
    def client(self) -> Any:
        return self._client
