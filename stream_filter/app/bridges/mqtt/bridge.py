"""MQTT: raw frames in, styled frames out, live config, and scale-out across instances by ownership.

Theory of operation
-------------------
**Membership is heartbeats.** Every instance publishes a small heartbeat on
``<prefix>/nodes/<id>/heartbeat`` every ``heartbeat_s`` (QoS 0, not retained, expiring), and a node is a
member while its last heartbeat arrived less than ``node_timeout_s`` ago
(:class:`~stream_filter.membership.Membership`). Claiming membership therefore costs a live connection
and a steady stream of messages; a retained message — once, by anyone — grants nothing, and stays
nothing after restarts. The retained ``<prefix>/nodes/<id>/status`` (``online`` with the owned
performers; the Last Will and a clean stop say ``offline``) is for display and for the Last Will: an
``offline`` status ends a membership at once, but only if it names the *session* (the connection) of
the node's live heartbeats. :mod:`.nodes` sends and receives all of it.

**A node is its own member only while its own heartbeats come back**
(:class:`~stream_filter.membership.Liveness`) *and* its own event loop keeps running: it counts itself
out a heartbeat interval *before* the others would (``node_timeout_s − heartbeat_s``). A process that was
stopped (SIGSTOP, a VM pause) sees on waking that its clock jumped and its echoes lapsed, and drops every
performer — synchronously, on the first frame or tick it handles, before it processes the backlog the
broker buffered for it — while the others, which stopped hearing it, have taken them over. It takes its
share again like a new node. Membership travels on a connection of its own, so that a node whose frames
queue up behind a flood still hears its peers and itself on time — overload is not death.

**Ownership.** Performers are discovered from their retained ``skeleton`` topic (:mod:`.inputs`). Each
is *owned* by one member, by rendezvous hashing with a capacity of ⌈N/M⌉
(:func:`stream_filter.ownership.assign`), and only its owner subscribes to ``<prefix>/<performer>/raw``
(:mod:`.subscriptions`): all frames of a performer reach one instance, in order, which stateful
look-ahead filters need (a shared subscription deals consecutive frames to different instances). A node
that joins (or comes back) counts itself only after ``settle_s`` *and* after every node whose status
says ``online`` has been heard (waiting at most two heartbeat intervals). **Hand-overs are
make-before-break** (:class:`~stream_filter.ownership.Ownership`): heartbeats carry each node's claims
(performer → the first frame it emits); a new owner subscribes and warms its pipeline without emitting,
claims a frame S a margin ahead in a heartbeat sent at once, and the old owner emits only frames before
S, then stops. Whether a frame may go out is asked for every frame as it is emitted (:meth:`frames`), so
a backlog — the look-ahead a node flushes after giving a performer up, or what a frozen node finds queued
on waking — goes nowhere.

Output is one message per performer-frame on ``<prefix>/<performer>/styled`` (QoS 0, message expiry
``expiry_s``, user property ``node`` = the emitting instance). While the broker is away, frames for it
are dropped and counted; the other inputs and outputs carry on. A stop is bounded (:meth:`goodbye` and
the link's teardown), whatever the broker does.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import socket
import time
from collections.abc import Callable
from typing import Any

from protocols.mqtt.adapter import MqttLink, TlsOptions, publish_properties
from protocols.mqtt.codec import NODES, Topics, valid_level
from protocols.pose.codec import encode_frame, encode_hello
from stream_filter import control
from stream_filter.errors import ConfigError
from stream_filter.hub import Hub
from stream_filter.logs import RateLimitedLog
from stream_filter.membership import Membership
from stream_filter.ownership import Ownership, assign, rendezvous_owner
from stream_filter.performer import Performer
from stream_filter.pose import Frame

from .inputs import PerformerInputs
from .nodes import NodeChannel
from .subscriptions import RawSubscriptions, retrieve

__all__ = ["MqttBridge", "default_node_id", "client_id"]

#: on the way out: how long to wait for a rebalance in flight, then for the broker to take "offline"
GOODBYE_LOCK_S = 0.2
GOODBYE_PUBLISH_S = 0.3
CONTROL_QUEUE = 64  # messages waiting on the membership connection (heartbeats, statuses)
CLOSE_S = 0.7  # the connections' own teardown (MqttLink: writer, then DISCONNECT), both at once


def default_node_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def client_id(node: str) -> str:
    """``stream-filter-<node>-<64 random bits>``, new at every start: not guessable from the node id."""
    return f"stream-filter-{node}-{secrets.token_hex(8)}"


def _tls(settings: dict[str, Any]) -> TlsOptions | None:
    if not settings.get("tls"):
        return None
    return TlsOptions(settings["ca_file"] or None, settings["cert_file"] or None, settings["key_file"] or None,
                      bool(settings["tls_insecure"]))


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
        host, port = settings["broker"]
        user, password, tls = settings.get("username") or None, settings.get("password") or None, _tls(settings)
        # a hand-over waits this long for the new owner's claim: it settles, hears everyone, then warms
        handover_s = float(settings["settle_s"]) + 2 * float(settings.get("heartbeat_s", 0.5)) + 2.0
        self.ownership = Ownership(self.node, handover_s=handover_s)
        self._claims_sent = self.ownership.claims_version
        self._wanted_seen = self.ownership.wanted_version
        # two connections: frames (which may queue up behind a flood) and membership (which must not)
        # client ids a viewer cannot guess from what it reads (frames name the node): a broker drops the
        # older of two connections with one client id, so a predictable one let anyone knock a node off
        self.client_id = client_id(self.node)
        self.link = MqttLink(host, port, self.client_id, keepalive=settings["keepalive"],
                             max_queue=settings["max_queue"], username=user, password=password, tls=tls,
                             label="frames", warn=log)
        self.control = MqttLink(host, port, f"{self.client_id}.{NODES}", will=self._will,
                                keepalive=settings["keepalive"], max_queue=CONTROL_QUEUE, username=user,
                                password=password, tls=tls, label="membership", warn=log)
        self.subs = RawSubscriptions(self.link, self.topics, self._rebalance, bool(settings["input"]))
        self.nodes = NodeChannel(self.node, self.topics, settings, self.control, log, clock,
                                 hub.config.chain.total_lookahead_ms(), lambda: self.owned, self._give_up,
                                 self._changed, self.ownership.claims)
        self.inputs = PerformerInputs(hub, self.controller, self.node, self.topics, self.link, log, clock,
                                      self._accepts, self.owner)
        self.link.on_connect.append(self._announce)
        self.control.on_connect.append(self.nodes.announce)
        self.props = publish_properties(settings["expiry_s"], {"node": self.node})
        self.suppressed = 0  # styled frames not published: the performer is not (or no longer) this node's
        self._status_said: set[str] = set()
        self._closing = False

    # -- membership and ownership ---------------------------------------------------------------------
    def _will(self) -> tuple[str, bytes]:
        return self.nodes.will()

    @property
    def members(self) -> Membership:
        return self.nodes.members

    @property
    def owned(self) -> set[str]:
        """The performers this node owns and emits now, their raw topics subscribed (warming ones not yet,
        releasing ones no more)."""
        return self.ownership.active() & self.subs.subscribed

    @property
    def session(self) -> str:
        return self.nodes.session

    def self_live(self, now: float) -> bool:
        return self.nodes.self_live(now)

    def online_nodes(self, now: float | None = None) -> set[str]:
        return self.nodes.online_nodes(self.clock() if now is None else now)

    def owner(self, pid: str) -> str | None:
        """The member that owns ``pid`` (one not discovered yet: the one it would prefer)."""
        online = self.online_nodes()
        if pid not in self.inputs.hellos:
            return rendezvous_owner(pid, online)
        return assign(self.inputs.hellos, online).get(pid)

    def _accepts(self, pid: str, now: float) -> bool:
        """Raw frames of ``pid`` go into the pipeline while this node holds it: warming, active or releasing."""
        return pid in self.ownership.holds and self.nodes.check_live(now)

    def _give_up(self) -> int:
        """This node lapsed: everything it holds goes, and the frames queued for them (stale, and no
        longer ours to send)."""
        n = self.ownership.drop_all()
        self.link.drop_queued()
        self._follow(self.clock())
        return n

    def _changed(self) -> None:
        """The members, their claims or the performers changed: follow ownership now, and rebalance."""
        self._follow(self.clock())
        self.subs.kick()

    def _follow(self, now: float) -> None:
        """Feed ownership what this node knows now: the members it counts (itself once it has settled),
        the performers, the others' claims; then say what changed — a heartbeat at once for new claims, a
        rebalance for new subscriptions."""
        own = self.ownership
        if self.settings["input"] and self.nodes.self_live(now):
            members = self.nodes.online_nodes(now)
            if not self.nodes.settled(now):
                members.discard(self.node)
            own.update(members, self.inputs.hellos.keys(), self.members.claimed(now), now)
        elif own.holds:
            own.drop_all()
        self._announce_changes(now)

    def _announce_changes(self, now: float) -> None:
        own = self.ownership
        if own.claims_version != self._claims_sent:
            self._claims_sent = own.claims_version
            self.nodes.beat_now(now)
        if own.wanted_version != self._wanted_seen:
            self._wanted_seen = own.wanted_version
            self.subs.kick()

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
        self.inputs.published_skeletons.add(p.pid)
        return encode_hello(p.pid, p.layout.skeleton, p.fps, p.lookahead_ms)

    async def rebalance(self) -> None:
        """Take the performers this node owns now, drop the others (one rebalance at a time)."""
        await self.subs.rebalance()

    async def _rebalance(self) -> None:
        """Subscribe to the raw topics of the performers this node holds, drop the others; the retained
        status names what it emits whenever that changed."""
        want = self.ownership.wanted() if self.settings["input"] else set()
        await self.subs.sync(want, lambda pid: self.inputs.order.pop(pid, None))
        active = self.owned
        if active != self._status_said:
            self._status_said = active
            await self.control.publish_now(self.topics.node_status(self.node), self.nodes.status())

    # -- the clock ------------------------------------------------------------------------------------------
    async def _periodic(self) -> None:
        period = min(0.1, self.nodes.heartbeat_s / 4)
        while not self._closing:
            await asyncio.sleep(period)
            if not self._closing:
                self.tick(self.clock())

    def tick(self, now: float) -> None:
        """The clock's work, never waiting: notice a stall, send the heartbeat that is due, follow
        membership, and kick a rebalance."""
        self.nodes.tick(now, self.link.connected)
        self._follow(now)
        self.subs.kick()

    # -- incoming ------------------------------------------------------------------------------------------
    async def run(self) -> None:
        """Both connections, the clock and rebalancing, until cancelled (or :meth:`goodbye`); their
        teardowns run at once, bounded (CLOSE_S)."""
        # skeletons with their retain flag as published: only a retained empty message retires a performer
        await self.link.subscribe(self.topics.all_skeletons, retain_as_published=True)
        await self.link.subscribe(self.topics.all_configs)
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
            self._closing = self.subs.closing = True
            self.link.stop()
            self.control.stop()
            tasks = {t for t in (*consumers, ticker, self.subs.task) if t is not None and not t.done()}
            for t in tasks:
                t.cancel()
                t.add_done_callback(retrieve)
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
            self.nodes.message(who[5:], kind, payload, retained, topic)
            return
        if kind == "raw":
            self.inputs.raw(who, payload)
        elif kind == "skeleton":
            before = self.inputs.hellos_version
            self.inputs.skeleton(who, payload, retained)
            if self.inputs.hellos_version != before:
                self._changed()
        elif kind == "config":
            await self.inputs.config(who, payload)

    # -- the sink ----------------------------------------------------------------------------------------------
    def hello(self, performer: Performer) -> None:
        msg = self._hello_payload(performer) if self.settings["output"] else None
        if msg is not None:  # offline now: _announce says it on connect
            self.link.publish_nowait(self.topics.skeleton(performer.pid), msg, qos=0, retain=True)

    def frames(self, performer: Performer, frames: list[Frame], seqs: list[int]) -> None:
        if not self.settings["output"] or not frames or not valid_level(performer.pid):
            return
        topic = self.topics.styled(performer.pid)
        fmt = self.settings["format"]
        qos = self.settings["qos"]
        if performer.source != "mqtt":
            for f, seq in zip(frames, seqs, strict=True):
                payload = encode_frame(fmt, performer.pid, seq, f)
                self.link.publish_nowait(topic, payload, qos=qos, properties=self.props)
            return
        # ownership is asked for each frame as it goes out: a warming node emits nothing yet, a releasing
        # one only frames before the new owner's first, and nothing of a performer it no longer holds
        now = self.clock()
        own = self.ownership
        pid = performer.pid
        live = self.nodes.check_live(now)
        for f, seq in zip(frames, seqs, strict=True):
            ok = live and own.may_emit(pid, seq, now)
            own.progress(pid, seq, now, performer.fps)
            if ok:
                self.link.publish_nowait(topic, encode_frame(fmt, pid, seq, f), qos=qos, properties=self.props)
            else:
                self.suppressed += 1
        self._announce_changes(now)

    def gone(self, performer: Performer) -> None:
        pass

    def reset(self, performer: Performer) -> None:
        pass  # nothing is held per performer on the way out

    async def goodbye(self) -> None:
        """A clean stop, bounded (GOODBYE_LOCK_S + GOODBYE_PUBLISH_S, whatever the broker does): say
        offline ourselves (a clean disconnect does not fire the Last Will). A subscription change in flight
        is given a moment to finish, not waited for."""
        self._closing = self.subs.closing = True
        acquired: bool
        try:
            acquired = await asyncio.wait_for(self.subs.lock.acquire(), GOODBYE_LOCK_S)
        except TimeoutError:
            acquired = False
        if acquired:
            self.subs.lock.release()
        await self.control.publish_now(self.topics.node_status(self.node), self.nodes.offline(),
                                       timeout=GOODBYE_PUBLISH_S)
        self.link.stop()
        self.control.stop()

    def link_state(self) -> dict[str, Any]:
        """The MQTT link for /healthz and the page: ``state`` online (both connections up), ``partial``
        (one of them down: frames, or membership) or offline; the broker; the last error each gave (kept
        after a reconnect: what went wrong last)."""
        up = {"frames": self.link.connected, "membership": self.control.connected}
        state = "online" if all(up.values()) else "offline" if not any(up.values()) else "partial"
        links = (("frames", self.link), ("membership", self.control))
        errors = [f"{name}: {link.stats.last_error}" for name, link in links if link.stats.last_error]
        return {"state": state, "broker": f"{self.link.host}:{self.link.port}", **up,
                "last_error": "; ".join(errors)}

    def stats(self) -> dict[str, int]:
        """The counters (for /metrics); :meth:`describe` has the rest."""
        return {k: int(v) for k, v in self.describe().items() if isinstance(v, (int, bool))}

    def describe(self) -> dict[str, Any]:
        st = self.link.stats
        now = self.clock()
        return {"connected": self.link.connected, "nodes_connected": self.control.connected, "node": self.node,
                "owned": sorted(self.owned),
                "holds": {p: h.phase.value for p, h in sorted(self.ownership.holds.items())},
                "handovers": self.ownership.handovers, "takeovers": self.ownership.takeovers,
                "live": self.self_live(now), "nodes_online": sorted(self.online_nodes(now)),
                "nodes_known": len(self.members.nodes), "published": st.published,
                "dropped_offline": st.dropped_offline, "dropped_full": st.dropped_full,
                "dropped_inbound": st.dropped_inbound, "publish_failed": st.publish_failed,
                "suppressed": self.suppressed, "connects": st.connects, "disconnects": st.disconnects,
                "connect_failures": st.connect_failures, "last_error": st.last_error,
                "malformed": self.inputs.malformed, "skeleton_ignored": self.inputs.skeleton_ignored}
