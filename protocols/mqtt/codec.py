"""MQTT topic layout and payloads — pure (documented in ``docs/MQTT.md``).

Topics under a configurable prefix (default ``stream-filter``)::

    <prefix>/<performer>/raw             frames in, one message per performer-frame (binary or JSON)
    <prefix>/<performer>/styled          frames out, one message per performer-frame, QoS 0, expiring
    <prefix>/<performer>/skeleton        retained: the performer's hello (skeleton, fps, look-ahead)
    <prefix>/<performer>/config          retained: live parameter changes the service applies
    <prefix>/<performer>/config/status   retained: the service's answer to the last config message
    <prefix>/nodes/<node-id>/status      retained: online / offline (the Last Will), owned performers

Frame payloads are the WebSocket schema's (``protocols.ws.codec``): binary by default, JSON on request.
Performer ids and node ids must be valid single topic levels — no ``/`` (the level separator), no ``+``
or ``#`` (wildcards, MQTT 5 §4.7.1), no U+0000 (§1.5.4) — and, like every performer id, 1 to
:data:`~stream_filter.pose.MAX_PERFORMER_ID_BYTES` (128) bytes of UTF-8, so whatever arrives on a topic
fits the frames that carry it. ``nodes`` is reserved for the node status topics.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

import orjson

from stream_filter.errors import DecodeError
from stream_filter.pose import performer_id_ok

__all__ = ["Topics", "rendezvous_owner", "status_payload", "parse_status", "valid_level", "NODES"]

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

    @property
    def all_skeletons(self) -> str:
        return f"{self.prefix}/+/skeleton"

    @property
    def all_configs(self) -> str:
        return f"{self.prefix}/+/config"

    @property
    def all_nodes(self) -> str:
        return f"{self.prefix}/{NODES}/+/status"

    def parse(self, topic: str) -> tuple[str, str] | None:
        """``(performer, kind)`` for performer topics, ``("node:<id>", "status")`` for node status, None for
        anything else — including a level that :func:`valid_level` refuses."""
        if not topic.startswith(self.prefix + "/"):
            return None
        parts = topic[len(self.prefix) + 1 :].split("/")
        if len(parts) == 3 and parts[0] == NODES and parts[2] == "status":
            return (f"node:{parts[1]}", "status") if valid_level(parts[1]) else None
        if not valid_level(parts[0]):  # an id no frame could carry (or "nodes"): not one of our topics
            return None
        if len(parts) == 2 and parts[1] in ("raw", "styled", "skeleton", "config"):
            return parts[0], parts[1]
        if len(parts) == 3 and parts[1:] == ["config", "status"]:
            return parts[0], "config/status"
        return None


def _score(node: str, pid: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{node}\x00{pid}".encode(), digest_size=8).digest(), "big")


def rendezvous_owner(pid: str, nodes: Iterable[str]) -> str | None:
    """Highest-random-weight hashing: the node with the highest hash of (node, performer). Every node
    computes the same owner from the same membership, and when a node leaves only its performers move."""
    best: tuple[int, str] | None = None
    for n in nodes:
        s = (_score(n, pid), n)
        if best is None or s > best:
            best = s
    return None if best is None else best[1]


def status_payload(node: str, state: str, performers: Iterable[str] = (), **extra: Any) -> bytes:
    return orjson.dumps({"v": 1, "node": node, "state": state, "performers": sorted(performers), **extra})


def parse_status(payload: bytes) -> dict[str, Any]:
    try:
        msg = orjson.loads(payload)
    except orjson.JSONDecodeError as e:
        raise DecodeError(f"status is not JSON: {e}", 0) from None
    if not isinstance(msg, dict) or msg.get("state") not in ("online", "offline"):
        raise DecodeError("status needs state online or offline", 0)
    return msg
