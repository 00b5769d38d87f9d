"""Ownership — which member processes and emits which performer — pure: no I/O, every time passed in.

**The assignment** (:func:`assign`) is a pure function of the sets of members and performers, so nodes
that agree on those agree on every owner, whatever order they heard of them in. It is rendezvous
(highest-random-weight) hashing with a capacity — bounded-load consistent hashing: the performers, taken
in the order of their own hash, each go to the highest-ranked member of *their* ranking that still has
room, the room being ⌈N/M⌉. Plain rendezvous hashing gave three nodes 6, 2 and 0 of eight performers;
this gives 3, 3 and 2, and never more than ⌈N/M⌉ (the promise is ⌈N/M⌉ + 1). A join or a leave moves
little more than it must: a performer keeps its node unless that node is gone, a higher-ranked node
appeared with room, or the capacity pushed it out — on random sets about 1.2× the share a new node
takes (``tests/test_ownership.py``). A tighter or looser capacity trades balance for movement: with
⌈N/M⌉ + 1 fewer performers move, but one node of three can be left idle.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Iterable

__all__ = ["rendezvous_owner", "ranking", "assign", "capacity", "Ownership"]


@functools.lru_cache(maxsize=65536)
def _score(node: str, pid: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{node}\x00{pid}".encode(), digest_size=8).digest(), "big")


def ranking(pid: str, nodes: Iterable[str]) -> list[str]:
    """``nodes`` in ``pid``'s order of preference: the highest hash of (node, performer) first."""
    return sorted(nodes, key=lambda n: (_score(n, pid), n), reverse=True)


def capacity(n_performers: int, n_nodes: int) -> int:
    """The most performers :func:`assign` gives one node: ⌈N/M⌉."""
    return -(-n_performers // n_nodes) if n_nodes else 0


def assign(performers: Iterable[str], nodes: Iterable[str]) -> dict[str, str]:
    """Every performer's owner among ``nodes``: rendezvous hashing with a capacity (the module docstring).
    The same sets give the same answer, in any order."""
    members = sorted(set(nodes))
    if not members:
        return {}
    order = sorted(set(performers), key=lambda p: (_score("", p), p))
    room = capacity(len(order), len(members))
    load = dict.fromkeys(members, 0)
    out: dict[str, str] = {}
    for pid in order:
        for n in ranking(pid, members):
            if load[n] < room:
                out[pid] = n
                load[n] += 1
                break
    return out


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
            self._want = {p for p, n in assign(performers, online).items() if n == self.node}
        return set(self._want)
