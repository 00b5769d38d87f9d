"""The membership connection's side of the MQTT bridge: this node's heartbeats and retained status, and
everyone else's — what arrives goes to the pure :class:`~stream_filter.membership.Membership` and
:class:`~stream_filter.membership.Liveness`; this module sends, logs and decides when.

Membership (heartbeats, statuses, the Last Will) travels on a connection of its own, so that a node whose
frames queue up behind a flood still hears its peers and itself on time — overload is not death. Oddities
(a status claiming ``online`` with no heartbeat behind it, a retained heartbeat, an unknown session, a
heartbeat in this node's name that it did not send) are logged, rate-limited.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Callable, Mapping
from typing import Any

from protocols.mqtt.adapter import MqttLink, publish_properties
from protocols.mqtt.codec import Heartbeat, Topics, heartbeat_payload, parse_heartbeat, parse_status, status_payload
from stream_filter.errors import DecodeError
from stream_filter.logs import RateLimitedLog, get_logger
from stream_filter.membership import Echo, Liveness, Membership

__all__ = ["NodeChannel", "TIDY_S", "FORGET_S"]

info_log = get_logger("mqtt")
TIDY_S = 1.0  # how often the node table is pruned and its oddities reported
FORGET_S = 60.0  # a node silent this long (and not a member) is forgotten


class NodeChannel:
    """Heartbeats out and in, statuses, and this node's own membership.

    ``owned()`` is what this node owns now (its status names it); ``claims()`` what its heartbeats say it
    emits, from which frame; ``give_up()`` drops all of it when this node lapses and returns how many
    performers that was; ``kick()`` says the members (or what they claim) changed: follow ownership."""

    def __init__(self, node: str, topics: Topics, settings: dict[str, Any], control: MqttLink,
                 log: RateLimitedLog, clock: Callable[[], float], lookahead_ms: float,
                 owned: Callable[[], set[str]], give_up: Callable[[], int], kick: Callable[[], None],
                 claims: Callable[[], Mapping[str, int]] = dict) -> None:
        self.node = node
        self.topics = topics
        self.settings = settings
        self.control = control
        self.log = log
        self.clock = clock
        self.lookahead_ms = lookahead_ms
        self.owned = owned
        self.give_up = give_up
        self.kick = kick
        self.claims = claims
        self.heartbeat_s = float(settings.get("heartbeat_s", 0.5))
        self.node_timeout = float(settings.get("node_timeout_s", 2.0))
        # a node counts itself out one heartbeat interval before the others would
        self.self_timeout = self.node_timeout - self.heartbeat_s
        self.members = Membership(self.node_timeout, int(settings.get("max_nodes", 256)))
        self.liveness = Liveness(self.self_timeout, clock())
        self.beat_props = publish_properties(max(1, math.ceil(self.node_timeout)))
        self._token = secrets.token_hex(4)
        self._incarnation = 0
        self.session = ""  # this connection's: "<random>.<connection number>", named by heartbeats and statuses
        self._next_beat = -math.inf
        self._next_tidy = -math.inf
        self._online_before: set[str] = set()
        self._no_heartbeat_reported: set[str] = set()

    # -- this node -------------------------------------------------------------------------------------------
    def will(self) -> tuple[str, bytes]:
        """Before every connection attempt: a new session, and the Last Will that names it."""
        self._incarnation += 1
        self.session = f"{self._token}.{self._incarnation}"
        return self.topics.node_status(self.node), status_payload(self.node, "offline", session=self.session)

    def announce(self) -> list[tuple[str, bytes, bool]]:
        """On every (re)connect of the membership connection: our status; the first heartbeat goes out at
        the next tick."""
        self._next_beat = -math.inf
        return [(self.topics.node_status(self.node), self.status(), True)]

    def status(self) -> bytes:
        return status_payload(self.node, "online", self.owned(), lookahead_ms=self.lookahead_ms, session=self.session)

    def offline(self) -> bytes:
        return status_payload(self.node, "offline", session=self.session)

    def reachable(self, now: float) -> bool:
        return self.liveness.reachable(now)

    def self_live(self, now: float) -> bool:
        return self.liveness.live(now)

    def check_live(self, now: float) -> bool:
        """:meth:`self_live`, and if it lapsed, give up what this node owns — at once, before anything else."""
        if self.liveness.live_since is None:
            return False
        if self.liveness.reachable(now):
            return True
        self.lapse(now)
        return False

    def lapse(self, now: float) -> None:
        was = self.liveness.lapse(now)
        self._next_beat = -math.inf  # say so now: the next heartbeat says "not a candidate"
        owned = len(self.owned())
        if owned:
            age = now - self.liveness.echo_at
            self.log.warn(f"mqtt node {self.node}", "membership lapsed",
                          f"its own heartbeats last came back {age:.1f} s ago (the process was stopped, its event "
                          f"loop stalled, or its broker connections are down or stalled): dropping its "
                          f"{owned} performers, which the other nodes take over; it takes its share "
                          "again once its heartbeats come back")
            self.give_up()
        if was:
            self.kick()

    def online_nodes(self, now: float) -> set[str]:
        """The members that may own performers: other nodes whose fresh heartbeats say they are
        candidates, and this node while :meth:`self_live`."""
        nodes = self.members.online(now, candidates_only=True)
        if self.self_live(now):
            nodes.add(self.node)
        return nodes

    def settled(self, now: float) -> bool:
        """Whether this node may take performers: a member for ``settle_s``, and every node whose status
        says online heard from (or given two heartbeat intervals to be)."""
        if not self.self_live(now):
            return False
        assert self.liveness.live_since is not None
        waited = now - self.liveness.live_since
        if waited < self.settings["settle_s"]:
            return False
        return waited >= 2 * self.heartbeat_s or not self.members.claims(now)

    # -- the clock -------------------------------------------------------------------------------------------
    def tick(self, now: float, data_up: bool) -> None:
        """Notice a stall, send the heartbeat that is due, follow membership — never waiting."""
        gap = self.liveness.tick(now)
        if gap is not None:
            self.log.warn(f"mqtt node {self.node}", "stalled",
                          f"its clock jumped: the event loop did not run for {gap:.1f} s (the "
                          "process was stopped, or starved)")
            self.lapse(now)
        self.liveness.data_link(data_up, now)
        self.check_live(now)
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

    def beat_now(self, now: float) -> None:
        """A heartbeat at once (what this node claims changed: the others must hear it now)."""
        if self.control.connected:
            self._beat(now, scheduled=False)

    def _beat(self, now: float, scheduled: bool = True) -> None:
        candidate = bool(self.settings["input"]) and self.reachable(now)
        seq = self.liveness.sent(self.session, now)
        payload = heartbeat_payload(self.node, self.session, seq, now, candidate=candidate, claims=self.claims())
        self.control.publish_urgent(self.topics.node_heartbeat(self.node), payload, self.beat_props)
        if scheduled:  # (an extra one leaves the schedule alone: a burst of them must not postpone it)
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

    # -- what arrives ----------------------------------------------------------------------------------------
    def _own_heartbeat(self, hb: Heartbeat, now: float) -> None:
        """Our own heartbeat, back from the broker: proof that the others hear us."""
        got = self.liveness.echo(hb.seq, hb.session, hb.t, hb.candidate and bool(self.settings["input"]), now)
        if got is Echo.FOREIGN:
            self.log.warn(f"mqtt {self.topics.node_heartbeat(self.node)}", "foreign heartbeat",
                          "a heartbeat in this node's name that it did not send (is another instance using "
                          f"node_id {self.node!r}?)")
        elif got is Echo.REACHABLE_AGAIN:
            self._next_beat = -math.inf  # reachable again: say "candidate" at once
        elif got is Echo.LIVE:
            self.kick()  # the others have heard this node is a candidate: settle_s counts from here

    def message(self, node: str, kind: str, payload: bytes, retained: bool, topic: str) -> None:
        """A heartbeat or a status of ``node``."""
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
            changed = self.members.beat(node, hb.session, now, hb.candidate, hb.claims)
            if changed is None:
                self.log.warn(f"mqtt {self.topics.prefix}/nodes", "node table full",
                              f"node {node!r} not counted: {self.members.max_nodes} live nodes already "
                              "(mqtt.max_nodes)")
            elif changed:
                self.kick()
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
            self.kick()
        elif result == "mismatch":
            self.log.warn(f"mqtt {topic}", "stale offline",
                          "ignored: it names another session than the node's live heartbeats (a late Last Will "
                          "of an earlier connection, or a forgery)")
        elif result == "full":
            self.log.warn(f"mqtt {self.topics.prefix}/nodes", "node table full",
                          f"status of {node!r} not kept: {self.members.max_nodes} live nodes already (mqtt.max_nodes)")
