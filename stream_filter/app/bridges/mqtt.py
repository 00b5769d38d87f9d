"""MQTT: raw frames in, styled frames out, live config, and scale-out across instances by ownership.

Theory of operation
-------------------
**Membership is heartbeats.** Every instance publishes a small heartbeat on
``<prefix>/nodes/<id>/heartbeat`` every ``heartbeat_s`` (QoS 0, not retained, expiring), and a node is a
member while its last heartbeat arrived less than ``node_timeout_s`` ago (:class:`Membership`). Claiming
membership therefore costs a live connection and a steady stream of messages; a retained message — once,
by anyone — grants nothing, and stays nothing after restarts. The retained ``<prefix>/nodes/<id>/status``
(``online`` with the owned performers; the Last Will and a clean stop say ``offline``) is for display and
for the Last Will: an ``offline`` status ends a membership at once, but only if it names the *session*
(the connection) of the node's live heartbeats, so a late Last Will of an earlier connection — or a
forgery that does not know it — ends nothing. The table is bounded (``max_nodes``); oddities (a status
claiming ``online`` with no heartbeat behind it, a retained heartbeat, an unknown session) are logged,
rate-limited.

**A node is its own member only while its own heartbeats come back** (each names its sequence number
and send time, so an echo cannot be replayed or forged without seeing it first) *and* its own event loop
keeps running: it counts itself out a heartbeat interval *before* the others would (``node_timeout_s −
heartbeat_s``). A process that was stopped (SIGSTOP, a VM pause) sees on waking that its clock jumped
and its echoes lapsed, and drops every performer — synchronously, on the first frame or tick it handles,
before it processes the backlog the broker buffered for it — while the others, which stopped hearing
it, have taken them over. It takes its share again like a new node. Membership (heartbeats, statuses,
the Last Will) travels on a connection of its own, so that a node whose frames queue up behind a flood
still hears its peers and itself on time — overload is not death.

**Ownership.** Performers are discovered from their retained ``skeleton`` topic. Each is *owned* by one
member, the rendezvous (highest-random-weight) hash winner, and only its owner subscribes to
``<prefix>/<performer>/raw``: all frames of a performer reach one instance, in order, which stateful
look-ahead filters need (a shared subscription deals consecutive frames to different instances). A node
that joins (or comes back) takes its share only after ``settle_s`` *and* after every node whose status
says ``online`` has been heard (waiting at most two heartbeat intervals), while the others drop theirs
as soon as its first heartbeat arrives — a short gap rather than two instances emitting one performer.
A node emits styled frames only for the MQTT performers it owns now: the look-ahead a node flushes after
giving a performer up is not published.

Output is one message per performer-frame on ``<prefix>/<performer>/styled`` (QoS 0, message expiry
``expiry_s``, user property ``node`` = the emitting instance). While the broker is away, frames for it
are dropped and counted; the other inputs and outputs carry on. A stop is bounded (:meth:`goodbye` and
the link's teardown), whatever the broker does.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import secrets
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import orjson

from protocols.mqtt.adapter import MqttLink, TlsOptions, publish_properties
from protocols.mqtt.codec import (
    NODES,
    Heartbeat,
    Topics,
    heartbeat_payload,
    parse_heartbeat,
    parse_status,
    rendezvous_owner,
    status_payload,
    valid_level,
)
from protocols.pose.codec import (
    FrameMessage,
    Hello,
    decode_message,
    encode_frame,
    encode_hello,
    frame_from_message,
)
from stream_filter import control
from stream_filter.epoch import RESTART_BACK_FRAMES, Order, Verdict
from stream_filter.errors import ConfigError, DecodeError
from stream_filter.hub import Hub
from stream_filter.logs import RateLimitedLog, get_logger
from stream_filter.performer import Performer
from stream_filter.pose import Frame, Layout

__all__ = ["MqttBridge", "Membership", "NodeInfo", "default_node_id"]

info_log = get_logger("mqtt")
#: on the way out: how long to wait for a rebalance in flight, then for the broker to take "offline"
GOODBYE_LOCK_S = 0.2
GOODBYE_PUBLISH_S = 0.3
TIDY_S = 1.0  # how often the node table is pruned and its oddities reported
CONTROL_QUEUE = 64  # messages waiting on the membership connection (heartbeats, statuses)
CLOSE_S = 0.7  # the connections' own teardown (MqttLink: writer, then DISCONNECT), both at once
FORGET_S = 60.0  # a node silent this long (and not a member) is forgotten
OWN_BEATS = 32  # own heartbeats remembered, to recognise their echoes


def default_node_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


@dataclass
class NodeInfo:
    """What one node has told us. Times are ours (when its messages arrived)."""

    beat_at: float = -math.inf  # its last heartbeat
    session: str = ""  # the connection that heartbeat came from
    candidate: bool = True  # it takes its share of performers (its last heartbeat said so)
    state: str = ""  # its retained status: "online", "offline", or "" (none seen)
    seen_at: float = -math.inf  # its last message of any kind


class Membership:
    """The other nodes, and which of them are members now — pure, time passed in.

    A node is a member while its last heartbeat arrived less than ``timeout`` ago. A status never makes a
    node a member; ``offline`` ends a membership at once when it names the session of the node's latest
    heartbeat. At most ``max_nodes`` are remembered: a new node evicts the longest-silent non-member, and
    when every entry is a live member it is refused (counted in :attr:`refused`)."""

    def __init__(self, timeout: float, max_nodes: int) -> None:
        self.timeout = timeout
        self.max_nodes = max_nodes
        self.nodes: dict[str, NodeInfo] = {}
        self.refused = 0

    def fresh(self, info: NodeInfo, now: float) -> bool:
        return now - info.beat_at < self.timeout

    def _entry(self, node: str, now: float) -> NodeInfo | None:
        info = self.nodes.get(node)
        if info is None:
            if len(self.nodes) >= self.max_nodes:
                idle = [n for n, i in self.nodes.items() if not self.fresh(i, now)]
                if not idle:
                    self.refused += 1
                    return None
                del self.nodes[min(idle, key=lambda n: self.nodes[n].seen_at)]
            info = self.nodes[node] = NodeInfo()
        info.seen_at = now
        return info

    def beat(self, node: str, session: str, now: float, candidate: bool = True) -> bool | None:
        """A heartbeat arrived: whether the owners may have changed — the node just became a member, or
        its candidacy flipped (``None``: refused, the table is full)."""
        info = self._entry(node, now)
        if info is None:
            return None
        changed = not self.fresh(info, now) or info.candidate != candidate
        info.beat_at, info.session, info.candidate = now, session, candidate
        return changed

    def status(self, node: str, state: str, session: str, now: float) -> str:
        """A status arrived: ``"left"`` when it ended a membership, ``"mismatch"`` when it said offline for
        another session than the live heartbeats' (ignored), ``"full"`` when refused, else ``""``."""
        info = self._entry(node, now)
        if info is None:
            return "full"
        info.state = state
        if state != "offline" or not self.fresh(info, now):
            return ""
        if session != info.session:
            return "mismatch"
        info.beat_at = -math.inf
        return "left"

    def online(self, now: float, candidates_only: bool = False) -> set[str]:
        return {n for n, i in self.nodes.items() if self.fresh(i, now) and (i.candidate or not candidates_only)}

    def claims(self, now: float) -> set[str]:
        """Nodes whose status says online but whose heartbeat is not fresh: not heard yet, gone without a
        Last Will, or never there (a forged or stale retained status)."""
        return {n for n, i in self.nodes.items() if i.state == "online" and not self.fresh(i, now)}

    def forget(self, now: float, silent_for: float) -> None:
        for n in [n for n, i in self.nodes.items() if not self.fresh(i, now) and now - i.seen_at > silent_for]:
            del self.nodes[n]


def _tls(settings: dict[str, Any]) -> TlsOptions | None:
    if not settings.get("tls"):
        return None
    return TlsOptions(settings["ca_file"] or None, settings["cert_file"] or None, settings["key_file"] or None,
                      bool(settings["tls_insecure"]))


def _retrieve(task: asyncio.Task[Any]) -> None:
    if not task.cancelled():
        task.exception()


class MqttBridge:
    name = "mqtt"

    def __init__(self, hub: Hub, settings: dict[str, Any], log: RateLimitedLog,
                 clock: Callable[[], float] = time.monotonic, controller: control.Controller | None = None) -> None:
        self.hub = hub
        self.controller = controller or control.Controller(hub)
        self.settings = settings
        self.log = log
        self.clock = clock
        self.node = settings["node_id"] or default_node_id()
        if not valid_level(self.node):
            raise ConfigError("mqtt.node_id", self.node, "a topic level: no '/', '+', '#'")
        self.topics = Topics(settings["prefix"])
        self.heartbeat_s = float(settings.get("heartbeat_s", 0.5))
        self.node_timeout = float(settings.get("node_timeout_s", 2.0))
        # a node counts itself out one heartbeat interval before the others would
        self.self_timeout = self.node_timeout - self.heartbeat_s
        self._token = secrets.token_hex(4)
        self._incarnation = 0
        self.session = ""  # this connection's: "<random>.<connection number>", named by heartbeats and statuses
        host, port = settings["broker"]
        user, password, tls = settings.get("username") or None, settings.get("password") or None, _tls(settings)
        # two connections: frames (which may queue up behind a flood) and membership (which must not)
        self.link = MqttLink(host, port, f"stream-filter-{self.node}", keepalive=settings["keepalive"],
                             max_queue=settings["max_queue"], username=user, password=password, tls=tls,
                             label="frames", warn=log)
        self.control = MqttLink(host, port, f"stream-filter-{self.node}.{NODES}", will=self._will,
                                keepalive=settings["keepalive"], max_queue=CONTROL_QUEUE, username=user,
                                password=password, tls=tls, label="membership", warn=log)
        self.link.on_connect.append(self._announce)
        self.control.on_connect.append(self._announce_node)
        self.props = publish_properties(settings["expiry_s"], {"node": self.node})
        self.beat_props = publish_properties(max(1, math.ceil(self.node_timeout)))
        self.members = Membership(self.node_timeout, int(settings.get("max_nodes", 256)))
        self.hellos: dict[str, Hello] = {}  # performers discovered from their retained skeleton
        self._hellos_version = 0
        self.layouts: dict[str, tuple[Layout, bool]] = {}  # pid -> (layout, layout changed since last frame)
        self.owned: set[str] = set()  # performers this node processes and emits now
        self.subscribed: set[str] = set()  # performers whose raw topic this node is subscribed to
        # since when this node's heartbeats, saying it is a candidate, come back (None: they do not)
        self.live_since: float | None = None
        self._echo_at = -math.inf  # when the newest own heartbeat came back
        self._echo_seq = 0
        self._lapsed_at = -math.inf  # own heartbeats sent before this prove nothing any more
        self._data_down_since: float | None = clock()  # the frames connection is down (None: up)
        self._beat_seq = 0
        self._sent: dict[int, tuple[str, float]] = {}  # recent own heartbeats: seq -> (session, t)
        self._next_beat = -math.inf
        self._next_tidy = -math.inf
        self._last_tick: float | None = None
        self._online_before: set[str] = set()
        self._no_heartbeat_reported: set[str] = set()
        self._want_key: tuple[frozenset[str], int] | None = None
        self._rebalancer: asyncio.Task[None] | None = None
        self._rebalance_due = False
        self._want_set: set[str] = set()
        self.order: dict[str, Order] = {}  # the seq order of each owned performer's raw stream
        self.malformed = 0
        self.suppressed = 0  # styled frames not published: the performer is no longer this node's
        self.published_skeletons: set[str] = set()
        self._lock = asyncio.Lock()
        self._closing = False

    # -- membership and ownership ---------------------------------------------------------------------
    def _will(self) -> tuple[str, bytes]:
        """Before every connection attempt: a new session, and the Last Will that names it."""
        self._incarnation += 1
        self.session = f"{self._token}.{self._incarnation}"
        return self.topics.node_status(self.node), status_payload(self.node, "offline", session=self.session)

    def reachable(self, now: float) -> bool:
        """Whether this node's own heartbeats come back, its event loop has not stalled and its frames
        connection is up: whether the others hear it, and it can serve what it owns."""
        if now - self._echo_at > self.self_timeout:
            return False
        if self._data_down_since is not None and now - self._data_down_since > self.self_timeout:
            return False
        return self._last_tick is None or now - self._last_tick <= self.self_timeout

    def self_live(self, now: float) -> bool:
        """Whether this node is a member that takes its share: reachable, and its heartbeats have said so
        (one of those has come back, so the others have heard it too)."""
        return self.live_since is not None and self.reachable(now)

    def _check_live(self, now: float) -> bool:
        """:meth:`self_live`, and if it lapsed, give up what this node owns — at once, before anything else."""
        if self.live_since is None:
            return False
        if self.reachable(now):
            return True
        self._lapse(now)
        return False

    def _lapse(self, now: float) -> None:
        was = self.live_since is not None
        self.live_since = None
        self._lapsed_at = now
        self._next_beat = -math.inf  # say so now: the next heartbeat says "not a candidate"
        if self.owned:
            age = now - self._echo_at
            self.log.warn(f"mqtt node {self.node}", "membership lapsed",
                          f"its own heartbeats last came back {age:.1f} s ago (the process was stopped, its event "
                          f"loop stalled, or its broker connections are down or stalled): dropping its "
                          f"{len(self.owned)} performers, which the other nodes take over; it takes its share "
                          "again once its heartbeats come back")
            self.owned = set()
            self.link.drop_queued()  # frames queued for them are stale, and no longer ours to send
        if was:
            self._kick()

    def online_nodes(self, now: float | None = None) -> set[str]:
        """The members that may own performers: other nodes whose fresh heartbeats say they are
        candidates, and this node while :meth:`self_live`."""
        now = self.clock() if now is None else now
        nodes = self.members.online(now, candidates_only=True)
        if self.self_live(now):
            nodes.add(self.node)
        return nodes

    def owner(self, pid: str) -> str | None:
        return rendezvous_owner(pid, self.online_nodes())

    def settled(self, now: float) -> bool:
        """Whether this node may take performers: a member for ``settle_s``, and every node whose status
        says online heard from (or given two heartbeat intervals to be)."""
        if not self.self_live(now):
            return False
        assert self.live_since is not None
        waited = now - self.live_since
        if waited < self.settings["settle_s"]:
            return False
        return waited >= 2 * self.heartbeat_s or not self.members.claims(now)

    def _want(self, now: float) -> set[str]:
        if not self.settings["input"] or not self.settled(now):
            return set()
        online = frozenset(self.online_nodes(now))
        key = (online, self._hellos_version)
        if key != self._want_key:  # rendezvous over every performer only when membership or performers change
            self._want_key = key
            self._want_set = {p for p in self.hellos if rendezvous_owner(p, online) == self.node}
        return set(self._want_set)

    def _announce_node(self) -> list[tuple[str, bytes, bool]]:
        """On every (re)connect of the membership connection: our status; the first heartbeat goes out at
        the next tick."""
        self._next_beat = -math.inf
        return [(self.topics.node_status(self.node), self._status(), True)]

    def _announce(self) -> list[tuple[str, bytes, bool]]:
        """On every (re)connect of the frames connection: the skeletons of the performers we emit that
        did not come from MQTT (a restarted broker without persistence has forgotten them)."""
        out: list[tuple[str, bytes, bool]] = []
        if self.settings["output"]:
            for p in self.hub.performers.values():
                msg = self._hello_payload(p)
                if msg is not None:
                    out.append((self.topics.skeleton(p.pid), msg, True))
        return out

    def _hello_payload(self, p: Performer) -> bytes | None:
        if p.layout is None or p.source == "mqtt" or not valid_level(p.pid):
            return None
        self.published_skeletons.add(p.pid)
        return encode_hello(p.pid, p.layout.skeleton, p.fps, p.lookahead_ms)

    def _status(self) -> bytes:
        return status_payload(self.node, "online", self.owned, lookahead_ms=self.hub.config.chain.total_lookahead_ms(),
                              session=self.session)

    def _kick(self) -> None:
        """Rebalance soon, in its own task (so that neither the clock nor message handling waits on the
        broker's answers); a kick during a rebalance runs another one after it."""
        if self._closing or not self.settings["input"]:
            return
        self._rebalance_due = True
        if self._rebalancer is None or self._rebalancer.done():
            self._rebalancer = asyncio.create_task(self._rebalance_soon(), name="mqtt-rebalance")
            self._rebalancer.add_done_callback(_retrieve)

    async def _rebalance_soon(self) -> None:
        while self._rebalance_due and not self._closing:
            self._rebalance_due = False
            if self.link.connected:
                await self.rebalance()

    async def rebalance(self) -> None:
        """Take the performers this node owns now, drop the others (one rebalance at a time)."""
        if not self.settings["input"] or self._closing:
            return
        async with self._lock:
            if not self._closing:
                await self._rebalance()

    async def _rebalance(self) -> None:
        before = set(self.owned)
        want = self._want(self.clock())
        self.owned &= want  # dropped at once: frames still on their way for them are ignored
        for pid in sorted(self.subscribed - want):
            self.subscribed.discard(pid)
            await self.link.unsubscribe(self.topics.raw(pid))
        for pid in sorted(want - self.subscribed):
            await self.link.subscribe(self.topics.raw(pid))
            self.subscribed.add(pid)
            self.order.pop(pid, None)
        # membership may have moved (or this node lapsed) while the broker answered
        self.owned = want & self.subscribed & self._want(self.clock())
        if self.owned != before:
            await self.control.publish_now(self.topics.node_status(self.node), self._status())

    # -- the clock: heartbeats, expiry, rebalancing ------------------------------------------------------
    async def _periodic(self) -> None:
        period = min(0.1, self.heartbeat_s / 4)
        while not self._closing:
            await asyncio.sleep(period)
            if not self._closing:
                self.tick(self.clock())

    def tick(self, now: float) -> None:
        """The clock's work, never waiting: notice a stall, send the heartbeat that is due, follow
        membership, and kick a rebalance."""
        if self._last_tick is not None and now - self._last_tick > self.self_timeout:
            self.log.warn(f"mqtt node {self.node}", "stalled",
                          f"its clock jumped: the event loop did not run for {now - self._last_tick:.1f} s (the "
                          "process was stopped, or starved)")
            self._lapse(now)
        self._last_tick = now
        if self.link.connected:
            self._data_down_since = None
        elif self._data_down_since is None:
            self._data_down_since = now
        self._check_live(now)
        if self.control.connected and now >= self._next_beat:
            self._beat(now)
        online = self.members.online(now)
        if online != self._online_before:
            for n in sorted(online - self._online_before):
                info_log.info("mqtt: node %s is a member (heartbeats)", n)
            for n in sorted(self._online_before - online):
                info_log.info("mqtt: node %s is no longer a member", n)
            self._online_before = online
        if now >= self._next_tidy:
            self._tidy(now)
        self._kick()

    def _beat(self, now: float) -> None:
        self._beat_seq += 1
        candidate = bool(self.settings["input"]) and self.reachable(now)
        self._sent[self._beat_seq] = (self.session, now)
        self._sent.pop(self._beat_seq - OWN_BEATS, None)
        payload = heartbeat_payload(self.node, self.session, self._beat_seq, now, candidate=candidate)
        self.control.publish_urgent(self.topics.node_heartbeat(self.node), payload, self.beat_props)
        self._next_beat = max(self._next_beat + self.heartbeat_s, now + self.heartbeat_s / 2)

    def _tidy(self, now: float) -> None:
        self._next_tidy = now + TIDY_S
        self.members.forget(now, max(FORGET_S, 10 * self.node_timeout))
        claims = {n for n in self.members.claims(now) if now - self.members.nodes[n].seen_at >= self.node_timeout}
        new = claims - self._no_heartbeat_reported
        self._no_heartbeat_reported = claims
        if new:
            names = ", ".join(sorted(new)[:10]) + (", ..." if len(new) > 10 else "")
            self.log.warn(f"mqtt {self.topics.prefix}/nodes", "no heartbeat",
                          f"{len(new)} node(s) say online in their retained status but send no heartbeat, so they "
                          f"are not members: {names}")

    def _own_heartbeat(self, hb: Heartbeat, now: float) -> None:
        """Our own heartbeat, back from the broker: proof that the others hear us."""
        sent = self._sent.get(hb.seq)
        if sent is None or sent[0] != hb.session or abs(sent[1] - hb.t) > 1e-3:
            self.log.warn(f"mqtt {self.topics.node_heartbeat(self.node)}", "foreign heartbeat",
                          "a heartbeat in this node's name that it did not send (is another instance using "
                          f"node_id {self.node!r}?)")
            return
        if hb.seq <= self._echo_seq or sent[1] < self._lapsed_at:
            return  # a duplicate, a replay, or sent before this node lapsed: it proves nothing now
        was_reachable = self.reachable(now)
        self._echo_seq = hb.seq
        self._echo_at = now
        if not hb.candidate or not self.settings["input"]:
            if not was_reachable:
                self._next_beat = -math.inf  # reachable again: say "candidate" at once
            return
        if self.live_since is None and self.reachable(now):
            self.live_since = now  # the others have heard this node is a candidate: settle_s counts from here
            self._kick()

    def _node_message(self, node: str, kind: str, payload: bytes, retained: bool, topic: str) -> None:
        now = self.clock()
        if kind == "heartbeat":
            if retained:
                self.log.warn(f"mqtt {topic}", "retained heartbeat",
                              "ignored: only live heartbeats count (clear it with an empty retained message)")
                return
            try:
                hb = parse_heartbeat(payload)
                if hb.node != node:
                    raise DecodeError(f"heartbeat of {hb.node!r} on {node!r}'s topic", 0)
            except DecodeError as e:
                self.log.warn(f"mqtt {topic}", "bad heartbeat", str(e))
                return
            if node == self.node:
                self._own_heartbeat(hb, now)
                return
            changed = self.members.beat(node, hb.session, now, hb.candidate)
            if changed is None:
                self.log.warn(f"mqtt {self.topics.prefix}/nodes", "node table full",
                              f"node {node!r} not counted: {self.members.max_nodes} live nodes already "
                              "(mqtt.max_nodes)")
            elif changed:
                self._kick()
            return
        if node == self.node:
            return  # what others say about us (our own retained status or an old Last Will) changes nothing
        try:
            status = parse_status(payload) if payload else {"state": ""}  # empty: the retained status cleared
        except DecodeError as e:
            self.log.warn(f"mqtt {topic}", "bad status", str(e))
            return
        result = self.members.status(node, status["state"], str(status.get("session", "")), now)
        if result == "left":
            info_log.info("mqtt: node %s said offline (its Last Will or a clean stop)", node)
            self._kick()
        elif result == "mismatch":
            self.log.warn(f"mqtt {topic}", "stale offline",
                          "ignored: it names another session than the node's live heartbeats (a late Last Will "
                          "of an earlier connection, or a forgery)")
        elif result == "full":
            self.log.warn(f"mqtt {self.topics.prefix}/nodes", "node table full",
                          f"status of {node!r} not kept: {self.members.max_nodes} live nodes already (mqtt.max_nodes)")

    # -- incoming ------------------------------------------------------------------------------------------
    async def run(self) -> None:
        """Both connections, the clock and rebalancing, until cancelled (or :meth:`goodbye`); their
        teardowns run at once, bounded (CLOSE_S)."""
        for topic in (self.topics.all_skeletons, self.topics.all_configs):
            await self.link.subscribe(topic)
        await self.control.subscribe(self.topics.all_nodes)
        await self.control.subscribe(self.topics.all_heartbeats, retain_as_published=True)  # retained: ignored
        consumers = {asyncio.create_task(self._consume(self.link), name="mqtt-frames"),
                     asyncio.create_task(self._consume(self.control), name="mqtt-nodes")}
        ticker = asyncio.create_task(self._periodic(), name="mqtt-clock")
        try:
            done, _ = await asyncio.wait(consumers, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                t.result()  # the links end only when stopped (handling is a fault boundary of its own)
        finally:
            self._closing = True
            self.link.stop()
            self.control.stop()
            tasks = {t for t in (*consumers, ticker, self._rebalancer) if t is not None and not t.done()}
            for t in tasks:
                t.cancel()
                t.add_done_callback(_retrieve)
            if tasks:  # they re-check _closing and tear down with timeouts: never wait on a cancellation
                await asyncio.wait(tasks, timeout=CLOSE_S)

    async def _consume(self, link: MqttLink) -> None:
        async with contextlib.aclosing(link.messages()) as messages:
            async for m in messages:
                try:
                    payload = m.payload if isinstance(m.payload, (bytes, bytearray)) else str(m.payload or "").encode()
                    await self._handle(str(m.topic), bytes(payload), bool(m.retain))
                except Exception as e:  # the fault boundary: this message is lost, nothing else
                    self.hub.faults.record("mqtt", e, str(m.topic)[:200])

    async def _handle(self, topic: str, payload: bytes, retained: bool = False) -> None:
        parsed = self.topics.parse(topic)
        if parsed is None:
            return
        who, kind = parsed
        if kind in ("status", "heartbeat"):  # only node topics have these kinds (a performer id may be "node:x")
            self._node_message(who[5:], kind, payload, retained, topic)
            return
        if kind == "raw":
            self._raw(who, payload)
        elif kind == "skeleton":
            self._skeleton(who, payload)
            self._kick()
        elif kind == "config":
            await self._config(who, payload)

    def _skeleton(self, pid: str, payload: bytes) -> None:
        if not payload:
            if self.hellos.pop(pid, None) is not None:  # retained message cleared: the performer is retired
                self._hellos_version += 1
            return
        try:
            msg = decode_message(payload)
            if not isinstance(msg, Hello) or msg.performer != pid:
                raise DecodeError("the skeleton topic carries the performer's hello", 0)
        except DecodeError as e:
            self.malformed += 1
            self.log.warn(f"mqtt {self.topics.skeleton(pid)}", "bad skeleton", str(e))
            return
        if pid in self.published_skeletons:
            return  # our own announcement of a performer from another source
        old = self.hellos.get(pid)
        self.hellos[pid] = msg
        if old is None:
            self._hellos_version += 1
        if old is None or old.skeleton.to_dict() != msg.skeleton.to_dict():
            self.layouts[pid] = (Layout(msg.skeleton), True)

    def _raw(self, pid: str, payload: bytes) -> None:
        now = self.clock()
        got = self.layouts.get(pid)
        hello = self.hellos.get(pid)
        if got is None or hello is None or pid not in self.owned or not self._check_live(now):
            return
        layout, changed = got
        try:
            msg = decode_message(payload, layout.n_joints, layout.n_curves)
            if not isinstance(msg, FrameMessage):
                raise DecodeError("raw topics carry frames (the hello goes to the skeleton topic)", 0)
            if msg.performer != pid:
                raise DecodeError(f"frame for {msg.performer!r} on {pid!r}'s topic", 0)
            frame = frame_from_message(msg, layout)
        except DecodeError as e:
            self.malformed += 1
            self.hub.count(pid, "malformed")
            self.log.warn(f"mqtt {self.topics.raw(pid)}", "malformed frame", str(e))
            return
        order = self.order.get(pid)
        if order is None:
            order = self.order[pid] = Order(RESTART_BACK_FRAMES, self.hub.stale_s)
        verdict = order.check(msg.seq, now)
        if verdict is Verdict.LATE:
            self.hub.count(pid, "late")
            return
        self.layouts[pid] = (layout, False)
        self.hub.ingest(pid, "mqtt", frame, now, new_layout=changed, fps=hello.fps, seq=msg.seq,
                        restart=verdict is Verdict.RESTART)


    async def _config(self, pid: str, payload: bytes) -> None:
        """A retained config message: validated whole, applied, answered on config/status."""
        if not payload:
            return
        reply: dict[str, Any]
        counted = False  # the controller counts and logs what it executes itself
        reason = ""
        try:
            cmd = control.parse_command(orjson.loads(payload))
            if cmd.op in ("list", "describe"):
                raise control.CommandError(f"config messages change things; {cmd.op!r} is for /ws/control")
            cmd = control.Command(cmd.op, pid, cmd.params, cmd.name, cmd.on)
            if pid in self.hub.performers:
                counted = True
                result = self.controller.run("mqtt", pid, cmd)
            elif cmd.op == "set" and cmd.params is not None:
                # not here (yet): check it against the configured chain, keep it for when it arrives
                clean = self.hub.set_pending(pid, cmd.params)
                self.controller.stats.add("mqtt", "ok")
                result = {"applied": clean, "performers": [], "pending": True}
            else:
                raise control.CommandError(f"performer {pid!r} is not streaming on this instance")
            reply = {"v": 1, "ok": True, "node": self.node, **result}
        except (ValueError, orjson.JSONDecodeError) as e:
            reason = f"not JSON: {e}"
        except (ConfigError, control.CommandError) as e:
            reason = str(e)
        if reason:
            if not counted:
                self.controller.reject("mqtt", pid, reason)
            reply = {"v": 1, "ok": False, "node": self.node, "reason": reason}
        owner = self.owner(pid)
        if owner == self.node or (pid in self.hub.performers) or owner is None:
            await self.link.publish_now(self.topics.config_status(pid), orjson.dumps(reply))

    # -- the sink ----------------------------------------------------------------------------------------------
    def hello(self, performer: Performer) -> None:
        msg = self._hello_payload(performer) if self.settings["output"] else None
        if msg is not None:  # offline now: _announce says it on connect
            self.link.publish_nowait(self.topics.skeleton(performer.pid), msg, qos=0, retain=True)

    def frames(self, performer: Performer, frames: list[Frame], seqs: list[int]) -> None:
        if not self.settings["output"] or not frames or not valid_level(performer.pid):
            return
        if performer.source == "mqtt" and (performer.pid not in self.owned or not self._check_live(self.clock())):
            self.suppressed += len(frames)  # given up (its look-ahead flushing) or lapsed: another node emits it
            return
        topic = self.topics.styled(performer.pid)
        fmt = self.settings["format"]
        for f, seq in zip(frames, seqs, strict=True):
            payload = encode_frame(fmt, performer.pid, seq, f)
            self.link.publish_nowait(topic, payload, qos=self.settings["qos"], properties=self.props)

    def gone(self, performer: Performer) -> None:
        pass

    def reset(self, performer: Performer) -> None:
        pass  # nothing is held per performer on the way out

    async def goodbye(self) -> None:
        """A clean stop, bounded (GOODBYE_LOCK_S + GOODBYE_PUBLISH_S, whatever the broker does): say
        offline ourselves (a clean disconnect does not fire the Last Will). A subscription change in flight
        is given a moment to finish, not waited for."""
        self._closing = True
        acquired: bool
        try:
            acquired = await asyncio.wait_for(self._lock.acquire(), GOODBYE_LOCK_S)
        except TimeoutError:
            acquired = False
        if acquired:
            self._lock.release()
        await self.control.publish_now(self.topics.node_status(self.node),
                                       status_payload(self.node, "offline", session=self.session),
                                       timeout=GOODBYE_PUBLISH_S)
        self.link.stop()
        self.control.stop()

    def stats(self) -> dict[str, int]:
        """The counters (for /metrics); :meth:`describe` has the rest."""
        return {k: int(v) for k, v in self.describe().items() if isinstance(v, (int, bool))}

    def describe(self) -> dict[str, Any]:
        st = self.link.stats
        now = self.clock()
        return {"connected": self.link.connected, "nodes_connected": self.control.connected, "node": self.node,
                "owned": sorted(self.owned),
                "live": self.self_live(now), "nodes_online": sorted(self.online_nodes(now)),
                "nodes_known": len(self.members.nodes), "published": st.published,
                "dropped_offline": st.dropped_offline, "dropped_full": st.dropped_full,
                "dropped_inbound": st.dropped_inbound, "publish_failed": st.publish_failed,
                "suppressed": self.suppressed, "connects": st.connects, "disconnects": st.disconnects,
                "connect_failures": st.connect_failures, "last_error": st.last_error, "malformed": self.malformed}
