"""MQTT topic layout and payloads — pure (documented in ``docs/MQTT.md``).

Topics under a configurable prefix (default ``stream-filter``)::

    <prefix>/<performer>/raw             frames in, one message per performer-frame (binary or JSON)
    <prefix>/<performer>/styled          frames out, one message per performer-frame, QoS 0, expiring
    <prefix>/<performer>/skeleton        retained: the performer's hello (skeleton, fps, look-ahead)
    <prefix>/<performer>/config          retained: live parameter changes the service applies
    <prefix>/<performer>/config/status   retained: the service's answer to the last config message
    <prefix>/nodes/<node-id>/status      retained: online / offline (the Last Will), owned performers
    <prefix>/nodes/<node-id>/heartbeat   not retained, expiring: the node is alive (membership is these)

Frame payloads are the WebSocket schema's (``protocols.pose.codec``): binary by default, JSON on request.
Performer ids and node ids must be valid single topic levels — no ``/`` (the level separator), no ``+``
or ``#`` (wildcards, MQTT 5 §4.7.1), no U+0000 (§1.5.4) — and, like every performer id, 1 to
:data:`~stream_filter.pose.MAX_PERFORMER_ID_BYTES` (128) bytes of UTF-8, so whatever arrives on a topic
fits the frames that carry it. ``nodes`` is reserved for the node status topics.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import orjson

from stream_filter.errors import DecodeError
from stream_filter.pose import performer_id_ok

__all__ = ["Topics", "status_payload", "parse_status", "valid_level", "NODES", "Heartbeat",
           "heartbeat_payload", "parse_heartbeat"]

NODES: Final = "nodes"
_FORBIDDEN = re.compile(r"[/+#\x00]")


def valid_level(name: str) -> bool:
    """Can ``name`` be a performer's or node's topic level (see the module docstring)?"""
    return performer_id_ok(name) and not _FORBIDDEN.search(name) and name != NODES


@dataclass(frozen=True)
class Topics:
    prefix: str = "stream-filter"

    def raw(self, pid: str) -> str:
        return f"{self.prefix}/{pid}/raw"

    def styled(self, pid: str) -> str:
        return f"{self.prefix}/{pid}/styled"

    def skeleton(self, pid: str) -> str:
        return f"{self.prefix}/{pid}/skeleton"

    def config(self, pid: str) -> str:
        return f"{self.prefix}/{pid}/config"

    def config_status(self, pid: str) -> str:
        return f"{self.prefix}/{pid}/config/status"

    def node_status(self, node: str) -> str:
        return f"{self.prefix}/{NODES}/{node}/status"

    def node_heartbeat(self, node: str) -> str:
        return f"{self.prefix}/{NODES}/{node}/heartbeat"

    @property
    def all_skeletons(self) -> str:
        return f"{self.prefix}/+/skeleton"

    @property
    def all_configs(self) -> str:
        return f"{self.prefix}/+/config"

    @property
    def all_nodes(self) -> str:
        return f"{self.prefix}/{NODES}/+/status"

    @property
    def all_heartbeats(self) -> str:
        return f"{self.prefix}/{NODES}/+/heartbeat"

    def parse(self, topic: str) -> tuple[str, str] | None:
        """``(performer, kind)`` for performer topics, ``("node:<id>", "status" | "heartbeat")`` for nodes,
        None for anything else — including a level that :func:`valid_level` refuses."""
        if not topic.startswith(self.prefix + "/"):
            return None
        parts = topic[len(self.prefix) + 1 :].split("/")
        if len(parts) == 3 and parts[0] == NODES and parts[2] in ("status", "heartbeat"):
            return (f"node:{parts[1]}", parts[2]) if valid_level(parts[1]) else None
        if not valid_level(parts[0]):  # an id no frame could carry (or "nodes"): not one of our topics
            return None
        if len(parts) == 2 and parts[1] in ("raw", "styled", "skeleton", "config"):
            return parts[0], parts[1]
        if len(parts) == 3 and parts[1:] == ["config", "status"]:
            return parts[0], "config/status"
        return None


def status_payload(node: str, state: str, performers: Iterable[str] = (), **extra: Any) -> bytes:
    """The retained status: ``state`` online or offline (the Last Will says offline), the performers the
    node owns, and ``session`` — the connection it describes, so that a late Last Will of an earlier
    connection cannot end the membership of a later one. Display and Last Will only: a status never makes
    a node a member (its heartbeats do)."""
    return orjson.dumps({"v": 1, "node": node, "state": state, "performers": sorted(performers), **extra})


def parse_status(payload: bytes) -> dict[str, Any]:
    try:
        msg = orjson.loads(payload)
    except orjson.JSONDecodeError as e:
        raise DecodeError(f"status is not JSON: {e}", 0) from None
    if not isinstance(msg, dict) or msg.get("state") not in ("online", "offline"):
        raise DecodeError("status needs state online or offline", 0)
    if not isinstance(msg.get("session", ""), str):
        raise DecodeError("status session must be a string", 0)
    return msg


#: the most claims one heartbeat may carry (a node never owns more than its share of the performers)
MAX_CLAIMS = 4096


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """One heartbeat: the node, its connection's ``session``, a sequence number, the sender's own
    monotonic clock ``t`` (meaningful to the sender only: it is how a node recognises its own echo),
    ``candidate``: whether the node takes its share of performers now (it takes raw input, and its own
    heartbeats come back to it) — a node that is not a candidate is alive but owns nothing — and
    ``claims``: the performers it emits now, each with the first source frame it emits (-1: every frame),
    which is how a hand-over is made before it is broken (:mod:`stream_filter.ownership`)."""

    node: str
    session: str
    seq: int
    t: float
    candidate: bool = True
    claims: Mapping[str, int] = field(default_factory=dict)


def heartbeat_payload(node: str, session: str, seq: int, t: float, candidate: bool = True,
                      claims: Mapping[str, int] | None = None) -> bytes:
    return orjson.dumps({"v": 1, "node": node, "session": session, "seq": seq, "t": round(t, 6),
                         "candidate": bool(candidate), "claims": dict(claims or {})})


def parse_heartbeat(payload: bytes) -> Heartbeat:
    try:
        msg = orjson.loads(payload)
    except orjson.JSONDecodeError as e:
        raise DecodeError(f"heartbeat is not JSON: {e}", 0) from None
    if not isinstance(msg, dict) or msg.get("v") != 1:
        raise DecodeError("a heartbeat is a JSON object with v = 1", 0)
    node, session, seq, t = msg.get("node"), msg.get("session"), msg.get("seq"), msg.get("t")
    if not isinstance(node, str) or not isinstance(session, str) or not session or len(session) > 64:
        raise DecodeError("heartbeat needs node and session strings (session at most 64 characters)", 0)
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise DecodeError("heartbeat seq must be a non-negative integer", 0)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise DecodeError("heartbeat t must be a finite number", 0)
    candidate = msg.get("candidate", True)
    if not isinstance(candidate, bool):
        raise DecodeError("heartbeat candidate must be true or false", 0)
    claims = msg.get("claims", {})
    if not isinstance(claims, dict) or len(claims) > MAX_CLAIMS:
        raise DecodeError(f"heartbeat claims must be an object of at most {MAX_CLAIMS} performers", 0)
    for pid, since in claims.items():
        if not valid_level(pid) or not isinstance(since, int) or isinstance(since, bool) or since < -1:
            raise DecodeError("heartbeat claims map performer ids to a frame number (-1 or more)", 0)
    return Heartbeat(node, session, seq, float(t), candidate, claims)
