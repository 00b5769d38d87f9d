"""Cluster membership — which nodes are members now, and whether this node is one — pure: no I/O, every
time passed in.

Theory of operation
-------------------
**Others are members while their heartbeats are fresh** (:class:`Membership`). A node is a member while
its last heartbeat arrived less than ``timeout`` ago. A retained status never makes a node a member; an
``offline`` status ends a membership at once, but only if it names the *session* (the connection) of the
node's live heartbeats, so that a late Last Will of an earlier connection — or a forgery that does not
know the session — ends nothing. The table is bounded (``max_nodes``).

**This node is a member only while its own heartbeats come back** (:class:`Liveness`): each names its
sequence number and send time, so that an echo cannot be replayed or forged without seeing it first,
and the node counts itself out ``self_timeout`` after the last echo — a heartbeat interval before the
others would. It is out too while its event loop stalls (the clock jumped between two ticks: the process
was stopped, or starved) or its frames connection is down, because then it cannot serve what it owns.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

__all__ = ["NodeInfo", "Membership", "Liveness", "Echo", "OWN_BEATS"]

OWN_BEATS = 32  # own heartbeats remembered, to recognise their echoes


@dataclass
class NodeInfo:
    """What one node has told us. Times are ours (when its messages arrived)."""

    beat_at: float = -math.inf  # its last heartbeat
    session: str = ""  # the connection that heartbeat came from
    candidate: bool = True  # it takes its share of performers (its last heartbeat said so)
    state: str = ""  # its retained status: "online", "offline", or "" (none seen)
    seen_at: float = -math.inf  # its last message of any kind
    #: what its last heartbeat said it emits: performer -> the first source frame (stream_filter.ownership)
    claims: Mapping[str, int] = field(default_factory=dict)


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

    def beat(self, node: str, session: str, now: float, candidate: bool = True,
             claims: Mapping[str, int] | None = None) -> bool | None:
        """A heartbeat arrived: whether the owners may have changed — the node just became a member, its
        candidacy flipped, or what it claims to emit changed (``None``: refused, the table is full)."""
        info = self._entry(node, now)
        if info is None:
            return None
        claims = claims or {}
        changed = not self.fresh(info, now) or info.candidate != candidate or info.claims != claims
        info.beat_at, info.session, info.candidate, info.claims = now, session, candidate, claims
        return changed

    def claimed(self, now: float) -> dict[str, Mapping[str, int]]:
        """What each member says it emits (its latest heartbeat's claims)."""
        return {n: i.claims for n, i in self.nodes.items() if self.fresh(i, now)}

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


class Echo(enum.Enum):
    """What one of this node's own heartbeats, back from the broker, changed."""

    FOREIGN = "foreign"  # not one this node sent (another instance with its node id, or a forgery)
    STALE = "stale"  # a duplicate, a replay, or sent before the node lapsed: it proves nothing now
    NOTED = "noted"  # fresh: the node is reachable
    REACHABLE_AGAIN = "reachable again"  # fresh after a lapse, but it did not say "candidate": say so now
    LIVE = "live"  # fresh, said "candidate", and the node was not live: it is now (settle_s counts from here)


class Liveness:
    """Whether this node is a member itself — pure, time passed in (see the module docstring).

    ``self_timeout``: how long after its last own echo (or its last tick, or since its frames connection
    went down) the node counts itself out."""

    def __init__(self, self_timeout: float, now: float) -> None:
        self.self_timeout = self_timeout
        #: since when this node's heartbeats, saying it is a candidate, come back (None: they do not)
        self.live_since: float | None = None
        self.echo_at = -math.inf  # when the newest own heartbeat came back
        self.echo_seq = 0
        self.lapsed_at = -math.inf  # own heartbeats sent before this prove nothing any more
        self.data_down_since: float | None = now  # the frames connection is down (None: up)
        self.last_tick: float | None = None
        self.beat_seq = 0
        self._sent: dict[int, tuple[str, float]] = {}  # recent own heartbeats: seq -> (session, t)

    def reachable(self, now: float) -> bool:
        """Whether this node's own heartbeats come back, its event loop has not stalled and its frames
        connection is up: whether the others hear it, and it can serve what it owns."""
        if now - self.echo_at > self.self_timeout:
            return False
        if self.data_down_since is not None and now - self.data_down_since > self.self_timeout:
            return False
        return self.last_tick is None or now - self.last_tick <= self.self_timeout

    def live(self, now: float) -> bool:
        """Whether this node is a member that takes its share: reachable, and its heartbeats have said so
        (one of those has come back, so the others have heard it too)."""
        return self.live_since is not None and self.reachable(now)

    def lapse(self, now: float) -> bool:
        """Count this node out now; whether it was live."""
        was = self.live_since is not None
        self.live_since = None
        self.lapsed_at = now
        return was

    def tick(self, now: float) -> float | None:
        """The clock ticked: how long it had not, when that is a stall (longer than ``self_timeout``)."""
        gap = None if self.last_tick is None or now - self.last_tick <= self.self_timeout else now - self.last_tick
        self.last_tick = now
        return gap

    def data_link(self, up: bool, now: float) -> None:
        if up:
            self.data_down_since = None
        elif self.data_down_since is None:
            self.data_down_since = now

    def sent(self, session: str, now: float) -> int:
        """A heartbeat goes out now: its sequence number."""
        self.beat_seq += 1
        self._sent[self.beat_seq] = (session, now)
        self._sent.pop(self.beat_seq - OWN_BEATS, None)
        return self.beat_seq

    def echo(self, seq: int, session: str, t: float, candidate: bool, now: float) -> Echo:
        """One of this node's heartbeats came back: ``candidate`` — it said so, and the node takes input."""
        sent = self._sent.get(seq)
        if sent is None or sent[0] != session or abs(sent[1] - t) > 1e-3:
            return Echo.FOREIGN
        if seq <= self.echo_seq or sent[1] < self.lapsed_at:
            return Echo.STALE
        was_reachable = self.reachable(now)
        self.echo_seq = seq
        self.echo_at = now
        if not candidate:
            return Echo.NOTED if was_reachable else Echo.REACHABLE_AGAIN
        if self.live_since is None and self.reachable(now):
            self.live_since = now
            return Echo.LIVE
        return Echo.NOTED
