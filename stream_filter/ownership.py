"""Ownership — which member processes and emits which performer — pure: no I/O, every time passed in.

Each performer is owned by one member, the rendezvous (highest-random-weight) hash winner, so that every
node computes the same owner from the same membership.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

__all__ = ["rendezvous_owner", "Ownership"]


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


class Ownership:
    """What this node owns now, and what it should own given the members and the performers."""

    def __init__(self, node: str) -> None:
        self.node = node
        self.owned: set[str] = set()  # performers this node processes and emits now
        self._key: tuple[frozenset[str], int] | None = None
        self._want: set[str] = set()

    def want(self, performers: Iterable[str], version: int, online: frozenset[str]) -> set[str]:
        """The performers this node wins among ``online`` (``version`` changes whenever ``performers``
        does: the hashing runs only when membership or performers change)."""
        key = (online, version)
        if key != self._key:
            self._key = key
            self._want = {p for p in performers if rendezvous_owner(p, online) == self.node}
        return set(self._want)
