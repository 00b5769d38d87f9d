"""A reconnecting MQTT 5 link over aiomqtt 2.x — thin: topics and payloads are the bridge's business.

``async for message in link.messages()`` yields incoming messages across reconnects (connecting with
exponential backoff, 0.25 s up to ``max_backoff``), re-subscribing and re-announcing after each one.
Publishing never waits on the broker: :meth:`publish_nowait` puts the message in a bounded queue that a
writer task drains, and while the broker is away frames are dropped and counted, never queued without
bound (PROTOCOLS.md §4, STYLE.md §7). Heartbeats (:meth:`publish_urgent`) go ahead of queued frames.
Nagle's algorithm is off on the client socket (TCP_NODELAY: 9–17 ms of latency otherwise, PROTOCOLS.md
§6). Credentials and TLS are passed to aiomqtt as they are (:class:`TlsOptions`).

Shutdown is bounded, whatever the broker does
---------------------------------------------
Every call into aiomqtt that waits on the broker (connect, subscribe, publish, disconnect) runs under
Python 3.11's ``asyncio.wait_for``, which can swallow a cancellation that races the awaited result — the
call then simply returns. So this module never relies on a cancellation being honoured: loops re-check
their own stop condition, a cancellation the task still counts (``Task.cancelling()``) is raised again
after each such call, waits for a task use ``asyncio.wait`` with a timeout (which never waits for the
cancelled task to finish), and every broker round-trip on the way out has its own short timeout. When
the graceful DISCONNECT cannot be written in time (the broker is stopped or the link is saturated), the
socket is shut down instead and the broker sends the Last Will.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import ssl
import time
from collections import deque
from collections.abc import AsyncGenerator, Callable
from dataclasses import dataclass, field
from typing import Any

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from stream_filter.logs import RateLimitedLog

__all__ = ["MqttLink", "LinkStats", "TlsOptions", "publish_properties"]

log = logging.getLogger("stream_filter.mqtt")
QUEUE_FULL = "Message queue is full"
LATE_ACK = "Unexpected message ID"
SOCKET_ERROR = "failed to receive on socket"  # paho, when the broker closes the connection
#: how long one broker round-trip may take in normal operation (subscribe, a retained status, a frame's
#: hand-off to the socket) before it counts as failed
OP_TIMEOUT = 2.0
#: TCP connect plus TLS handshake. aiomqtt runs them in an executor thread that nothing can interrupt,
#: and the interpreter waits for that thread on exit, so this also bounds how long a stop can take
CONNECT_TIMEOUT = 1.0
#: on the way out: the writer's last publish, then the DISCONNECT round-trip
WRITER_GRACE = 0.1
DISCONNECT_TIMEOUT = 0.4
URGENT_MAX = 16  # heartbeats waiting to go out; older ones are worthless once a newer one is queued
INBOUND_MAX = 4096  # frames waiting to be handled; more arrive while the relay is behind: dropped, counted


class _ClientLog(logging.Filter):
    """aiomqtt logs one warning per message it drops when its inbound queue is full — a log flood under
    overload. This filter counts those drops (``dropped_inbound``) and lets one line through per
    ``interval`` with the count since the last. It also turns aiomqtt's traceback for an acknowledgement
    that arrives after the call gave up waiting (a stalled or overloaded broker) into one counted line."""

    def __init__(self, stats: LinkStats, interval: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.stats = stats
        self.interval = interval
        self.clock = clock
        self._last = -float("inf")
        self._last_late = -float("inf")
        self._quiet = 0

    def filter(self, record: logging.LogRecord) -> bool:
        text = str(record.msg)
        if text.startswith(SOCKET_ERROR):  # the broker closed on us: the reason a bare timeout hides
            self.stats.socket_error = record.getMessage()[len(SOCKET_ERROR):].strip(": ")
        if LATE_ACK in text:
            self.stats.late_acks += 1
            now = self.clock()
            if now - self._last_late < self.interval:
                return False
            record.msg = (f"mqtt: the broker acknowledged a request after it had timed out ({self.stats.late_acks} "
                          "so far): the broker is slow or the link is saturated")
            record.args, record.exc_info, record.exc_text, record.levelno, record.levelname = (
                None, None, None, logging.WARNING, "WARNING")
            self._last_late = now
            return True
        if QUEUE_FULL not in text:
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


@dataclass(frozen=True)
class TlsOptions:
    """TLS to the broker: ``ca_file`` (None: the system's CAs), an optional client certificate and key,
    and ``insecure`` to skip the check that the broker's certificate names the host connected to (the
    certificate chain is still verified)."""

    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    insecure: bool = False

    def parameters(self) -> aiomqtt.TLSParameters:
        return aiomqtt.TLSParameters(ca_certs=self.ca_file, certfile=self.cert_file, keyfile=self.key_file,
                                     cert_reqs=ssl.CERT_REQUIRED)


@dataclass
class LinkStats:
    connects: int = 0
    disconnects: int = 0
    connect_failures: int = 0
    published: int = 0
    publish_failed: int = 0  # handed to the client but not written within OP_TIMEOUT, or the link broke
    dropped_offline: int = 0
    dropped_full: int = 0
    received: int = 0
    dropped_inbound: int = 0  # arrived while the inbound queue was full (the relay fell behind)
    late_acks: int = 0  # acknowledgements that came after their call had timed out
    socket_error: str = ""  # what the socket said last (e.g. the broker reset the connection)
    last_error: str = ""


@dataclass
class _Out:
    topic: str
    payload: bytes
    qos: int
    retain: bool
    properties: Properties | None


def _raise_swallowed_cancel() -> None:
    """Re-raise a cancellation that ``asyncio.wait_for`` inside aiomqtt swallowed (the task still counts
    the request): the caller asked to stop, and must."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


def _retrieve(task: asyncio.Task[Any]) -> None:
    if not task.cancelled():
        task.exception()  # retrieved: a task given up on never logs "exception was never retrieved"


def _paho(client: aiomqtt.Client) -> Any:
    """The paho client under aiomqtt's (private in aiomqtt 2.x, which has no abort and no connect timeout
    of its own; only paho's public API is used on it)."""
    return getattr(client, "_client", None)


def _abort(client: aiomqtt.Client, discard: bool = True) -> None:
    """End the connection now, without a DISCONNECT: shut the socket down, so that paho sees it closed
    and cleans up through its own path, and the broker (if it still listens) sends the Last Will. A
    client being discarded has its disconnect callback detached first (aiomqtt's would trip over the
    futures a cancelled connect left behind)."""
    paho = _paho(client)
    if paho is None:
        return
    if discard:
        paho.on_disconnect = None
    sock = paho.socket()
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)


def _fail(client: aiomqtt.Client) -> None:
    """The event loop can no longer watch this connection's socket: end the connection, and have paho
    notice now (a read of the shut socket) rather than at the next keepalive."""
    _abort(client, discard=False)
    paho = _paho(client)
    if paho is not None:
        with contextlib.suppress(Exception):
            paho.loop_read()


def _guard_write_registration(client: aiomqtt.Client, loop: asyncio.AbstractEventLoop) -> None:
    """aiomqtt 2.x schedules ``add_writer`` for a later turn of the loop (it may be called from the connect
    thread); when the connection closes in between, the loop logs a traceback for a write interest on a
    closed socket. This registers the same interest, but only if the socket is still the client's when
    the turn comes. A write error ends the connection through :func:`_abort`."""
    paho = _paho(client)
    if paho is None:
        return

    def register(pc: Any, userdata: Any, sock: Any) -> None:
        def write() -> None:
            try:
                pc.loop_write()
            except Exception as e:  # a broken socket: end this connection; the reader side reports it
                log.debug("mqtt write failed: %s", e)
                _abort(client, discard=False)

        def add() -> None:
            if pc.socket() is sock and sock.fileno() >= 0:
                try:
                    loop.add_writer(sock.fileno(), write)
                except RuntimeError as e:  # uvloop closed its poll handle on a socket error (a reset)
                    log.debug("mqtt: the loop no longer watches the socket (%s)", e)
                    _fail(client)

        loop.call_soon_threadsafe(add)

    paho.on_socket_register_write = register


@dataclass
class MqttLink:
    host: str
    port: int
    client_id: str
    #: the retained Last Will, (topic, payload), asked for again before every connection attempt
    will: Callable[[], tuple[str, bytes]] | None = None
    keepalive: int = 5
    max_queue: int = 1024
    max_backoff: float = 5.0
    username: str | None = None
    password: str | None = None
    tls: TlsOptions | None = None
    label: str = ""  # what this connection carries, for the log ("frames", "membership")
    warn: RateLimitedLog | None = None  # shared by the links of one bridge: one line for one broker problem
    on_connect: list[Callable[[], list[tuple[str, bytes, bool]]]] = field(default_factory=list)
    stats: LinkStats = field(default_factory=LinkStats)
    connected: bool = False

    def __post_init__(self) -> None:
        self._subs: dict[str, bool] = {}  # topic -> retain-as-published
        self._client: aiomqtt.Client | None = None
        self._frames: deque[_Out] = deque()
        self._urgent: deque[_Out] = deque(maxlen=URGENT_MAX)
        self._wake = asyncio.Event()
        self._stop = False
        self._warn = self.warn if self.warn is not None else RateLimitedLog(log, time.monotonic, interval=5.0)
        # aiomqtt's own log, with its per-message overload warning counted and rate-limited
        self._client_log = logging.getLogger(f"stream_filter.mqtt.client.{self.client_id}")
        if not any(isinstance(f, _ClientLog) for f in self._client_log.filters):
            self._client_log.addFilter(_ClientLog(self.stats))

    @property
    def where(self) -> str:
        return f"mqtt {self.host}:{self.port}"

    # -- subscriptions (kept across reconnects) --------------------------------------------------------
    async def subscribe(self, topic: str, retain_as_published: bool = False) -> None:
        """Subscribe at QoS 0, now and on every reconnect. ``retain_as_published`` keeps the retain flag
        of messages published retained while subscribed (the broker clears it by default), so that a
        retained message can be told from a live one."""
        self._subs[topic] = retain_as_published
        client = self._client
        if client is not None and self.connected:
            try:
                await self._subscribe(client, topic, retain_as_published)
            except aiomqtt.MqttError as e:
                self._warn.warn(self.where, "subscribe failed", f"{topic}: {e}")
            _raise_swallowed_cancel()

    @staticmethod
    async def _subscribe(client: aiomqtt.Client, topic: str, retain_as_published: bool) -> None:
        options = SubscribeOptions(qos=0, retainAsPublished=retain_as_published)
        await client.subscribe(topic, options=options, timeout=OP_TIMEOUT)

    async def unsubscribe(self, topic: str) -> None:
        self._subs.pop(topic, None)
        client = self._client
        if client is not None and self.connected:
            try:
                await client.unsubscribe(topic, timeout=OP_TIMEOUT)
            except aiomqtt.MqttError as e:
                self._warn.warn(self.where, "unsubscribe failed", f"{topic}: {e}")
            _raise_swallowed_cancel()

    # -- publishing --------------------------------------------------------------------------------------
    def publish_nowait(self, topic: str, payload: bytes, qos: int = 0, retain: bool = False,
                       properties: Properties | None = None) -> bool:
        """Queue a message for the broker; ``False`` (and counted) when offline or the queue is full."""
        if not self.connected:
            self.stats.dropped_offline += 1
            return False
        if len(self._frames) >= self.max_queue:
            self.stats.dropped_full += 1
            return False
        self._frames.append(_Out(topic, payload, qos, retain, properties))
        self._wake.set()
        return True

    def publish_urgent(self, topic: str, payload: bytes, properties: Properties | None = None) -> bool:
        """Queue a small QoS 0 message ahead of every queued frame (heartbeats)."""
        if not self.connected:
            return False
        self._urgent.append(_Out(topic, payload, 0, False, properties))
        self._wake.set()
        return True

    def drop_queued(self) -> int:
        """Forget the frames waiting to go out (they are stale); how many there were."""
        n = len(self._frames)
        self._frames.clear()
        self.stats.dropped_full += n
        return n

    async def publish_now(self, topic: str, payload: bytes, retain: bool = True, timeout: float = OP_TIMEOUT) -> bool:
        """Publish at QoS 1 and wait for the broker's acknowledgement, at most ``timeout`` s (status and
        config replies, not frames). Whether it was acknowledged."""
        client = self._client
        ok = False
        if client is not None and self.connected:
            try:
                await client.publish(topic, payload, qos=1, retain=retain, timeout=timeout)
                ok = True
            except aiomqtt.MqttError as e:
                self._warn.warn(self.where, "publish failed", f"{topic}: {e}")
            _raise_swallowed_cancel()
        return ok

    async def _writer(self, client: aiomqtt.Client) -> None:
        """Drain the queues into ``client`` while it is the current one (checked on every turn: a cancel
        may be swallowed by aiomqtt's publish). A publish waits until paho has written the message, which
        is the backpressure that fills the bounded queue when the link is slower than the frames."""
        while self._client is client and not self._stop:
            if not self._urgent and not self._frames:
                self._wake.clear()
                await self._wake.wait()
                continue
            m = self._urgent.popleft() if self._urgent else self._frames.popleft()
            try:
                await client.publish(m.topic, m.payload, qos=m.qos, retain=m.retain, properties=m.properties,
                                     timeout=OP_TIMEOUT)
            except aiomqtt.MqttError:
                self.stats.publish_failed += 1  # not written in time, or the link broke (the reader notices)
                continue
            self.stats.published += 1

    # -- the connection loop ---------------------------------------------------------------------------------
    def _new_client(self) -> aiomqtt.Client:
        will = None
        if self.will is not None:
            topic, payload = self.will()
            will = aiomqtt.Will(topic, payload, qos=1, retain=True)
        client = aiomqtt.Client(
            self.host, self.port, identifier=self.client_id, protocol=aiomqtt.ProtocolVersion.V5,
            username=self.username or None, password=self.password or None,
            tls_params=self.tls.parameters() if self.tls is not None else None,
            tls_insecure=self.tls.insecure if self.tls is not None and self.tls.insecure else None,
            will=will, keepalive=self.keepalive, timeout=OP_TIMEOUT,
            socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)],
            max_queued_incoming_messages=INBOUND_MAX, logger=self._client_log,
        )
        paho = _paho(client)
        if paho is not None:  # paho's own default is 5 s, in a thread the interpreter waits for on exit
            paho.connect_timeout = CONNECT_TIMEOUT
        _guard_write_registration(client, asyncio.get_running_loop())
        return client

    async def messages(self) -> AsyncGenerator[aiomqtt.Message, None]:
        """Incoming messages, across reconnects, until :meth:`stop` (or cancellation). Close it (it is an
        async generator: ``contextlib.aclosing``) so that the connection is torn down in the caller's task."""
        backoff = 0.25
        while not self._stop:
            client = self._new_client()
            try:
                await client.__aenter__()
            except aiomqtt.MqttError as e:
                _abort(client)  # a refused or unanswered CONNECT may have left the socket open
                self._cannot_connect(e, backoff)
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self.max_backoff)
                continue
            except BaseException:
                _abort(client)  # cancelled while connecting: the half-open connection must not linger
                raise
            writer: asyncio.Task[None] | None = None
            try:
                _raise_swallowed_cancel()
                self._client = client
                self.connected = True
                self.stats.connects += 1
                backoff = 0.25
                self._frames.clear()  # stale frames from before the outage
                for topic in sorted(self._subs):
                    await self._subscribe(client, topic, self._subs[topic])
                    _raise_swallowed_cancel()
                for hook in self.on_connect:
                    for topic, payload, retain in hook():
                        await client.publish(topic, payload, qos=1 if retain else 0, retain=retain, timeout=OP_TIMEOUT)
                        _raise_swallowed_cancel()
                writer = asyncio.create_task(self._writer(client), name="mqtt-writer")
                log.info("%s: connected%s", self.where, f" ({self.label})" if self.label else "")
                async for message in client.messages:
                    self.stats.received += 1
                    yield message
                    if self._stop:
                        break
            except aiomqtt.MqttError as e:
                self.stats.disconnects += 1
                self.stats.last_error = str(e)
                log.warning("%s: connection%s lost (%s); reconnecting", self.where,
                            f" ({self.label})" if self.label else "", e)
            finally:
                self.connected = False
                self._client = None
                await self._close(client, writer)
            if self._stop:
                break
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.max_backoff)

    def _cannot_connect(self, e: aiomqtt.MqttError, backoff: float) -> None:
        self.stats.connect_failures += 1
        reason = str(e)
        rc = getattr(e, "rc", None)
        if getattr(rc, "value", rc) in (4, 5, 134, 135):  # v3 codes 4/5, v5 0x86 bad credentials, 0x87 not authorised
            reason += " (check mqtt.username and mqtt.password, or $STREAM_FILTER_MQTT_PASSWORD)"
        elif "timed out" in reason and "SSL" not in self.stats.socket_error:
            # no CONNACK: say what the socket saw, and what it usually means
            said = self.stats.socket_error
            reason = (f"the broker {'closed the connection (' + said + ')' if said else 'did not answer'} "
                      f"before accepting it — at its max_connections limit, or refusing this client ({e})")
        elif "timed out" in reason:
            reason = f"the TLS handshake failed ({self.stats.socket_error}) ({e})"
        self.stats.socket_error = ""
        self.stats.last_error = reason
        what = f"cannot connect{f' ({self.label})' if self.label else ''}"
        self._warn.warn(self.where, what, f"{reason}; retrying with backoff (now {backoff:.2f} s)")

    async def _close(self, client: aiomqtt.Client, writer: asyncio.Task[None] | None) -> None:
        """Tear one connection down in at most WRITER_GRACE + DISCONNECT_TIMEOUT seconds: stop the writer
        (without waiting on its cancellation), then a graceful DISCONNECT with a short timeout, else
        :func:`_abort`."""
        self._wake.set()
        if writer is not None:
            writer.cancel()
            writer.add_done_callback(_retrieve)
            await asyncio.wait({writer}, timeout=WRITER_GRACE)
        client.timeout = DISCONNECT_TIMEOUT  # aiomqtt's __aexit__ waits this long for the disconnection
        clean = False
        try:
            await client.__aexit__(None, None, None)
            clean = True
        except aiomqtt.MqttError:
            pass
        finally:
            if not clean:
                _abort(client)

    def stop(self) -> None:
        """End :meth:`messages` at its next message (its task is normally cancelled as well)."""
        self._stop = True
        self._wake.set()

    @property
    def client(self) -> Any:
        return self._client
