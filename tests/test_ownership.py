"""Ownership, pure (stream_filter/ownership.py): the bounded-load assignment — complete, within its
capacity, a function of the sets alone (every node computes the same), and moving little when a node
joins or leaves."""

from __future__ import annotations

import math
import random
from collections import Counter

from hypothesis import given, settings
from hypothesis import strategies as st

from stream_filter.ownership import assign, capacity, ranking, rendezvous_owner

NODES = st.sets(st.text("abcdefghij", min_size=1, max_size=3), min_size=1, max_size=9)
PERFORMERS = st.sets(st.text("pqrstuvwxyz0123", min_size=1, max_size=4), max_size=40)


def _moved(a: dict[str, str], b: dict[str, str]) -> int:
    return sum(1 for p in a if a[p] != b[p])


@settings(max_examples=300, deadline=None)
@given(NODES, PERFORMERS)
def test_the_assignment_is_complete_bounded_and_a_function_of_the_sets(nodes: set[str], pids: set[str]) -> None:
    got = assign(pids, nodes)
    assert set(got) == pids and set(got.values()) <= nodes
    n, m = len(pids), len(nodes)
    assert max(Counter(got.values()).values(), default=0) <= capacity(n, m) == math.ceil(n / m)  # ≤ ⌈N/M⌉ + 1
    # every node computes the same, whatever order it learnt the nodes and performers in
    shuffled_nodes, shuffled_pids = list(nodes), list(pids)
    random.Random(n * 31 + m).shuffle(shuffled_nodes)
    random.Random(n * 17 + m).shuffle(shuffled_pids)
    assert assign(shuffled_pids, shuffled_nodes) == got
    if n <= 1:  # nothing to balance: the plain rendezvous choice
        assert all(got[p] == rendezvous_owner(p, nodes) for p in pids)


@settings(max_examples=300, deadline=None)
@given(NODES, PERFORMERS, st.text("klmno", min_size=1, max_size=2))
def test_a_join_or_a_leave_moves_little_more_than_the_new_share(nodes: set[str], pids: set[str], new: str) -> None:
    """Minimal movement, per case: a join moves at most twice the new node's fair share plus one per
    member (the capacity can push a performer on to its next choice, never far); a leave the same."""
    if new in nodes:
        return
    before, after = assign(pids, nodes), assign(pids, nodes | {new})
    m = len(nodes) + 1
    assert _moved(before, after) <= 2 * math.ceil(len(pids) / m) + m
    assert all(after[p] == new or after[p] in nodes for p in pids)
    # and back: the node leaves again, the assignment is the one before (no history)
    assert assign(pids, (nodes | {new}) - {new}) == before


def test_on_random_sets_a_join_moves_about_the_share_the_new_node_takes() -> None:
    """Movement on average, over 2,000 seeded random cases: within 1.5× the ideal N/(M+1) of consistent
    hashing (plain rendezvous hashing moves exactly its share, unbalanced)."""
    rnd = random.Random(21)
    moved = ideal = 0.0
    for _ in range(2000):
        m, n = rnd.randint(1, 8), rnd.randint(1, 40)
        nodes = {f"n{rnd.random():.6f}" for _ in range(m)}
        pids = {f"p{rnd.random():.6f}" for _ in range(n)}
        moved += _moved(assign(pids, nodes), assign(pids, nodes | {"new"}))
        ideal += n / (m + 1)
    assert moved <= 1.5 * ideal, (moved, ideal)


def test_eight_performers_on_three_nodes_are_spread_three_three_two() -> None:
    """The performers and nodes of the frozen-node test, where plain rendezvous hashing left a node idle."""
    pids = [f"p{i}" for i in range(8)]
    plain = Counter(rendezvous_owner(p, "abc") for p in pids)
    assert len(plain) < 3 or max(plain.values()) > 3  # (the defect: unbalanced)
    assert sorted(Counter(assign(pids, "abc").values()).values()) == [2, 3, 3]


def test_with_room_to_spare_each_performer_gets_its_first_choice() -> None:
    pids = {f"p{i}" for i in range(3)}
    nodes = {f"n{i}" for i in range(3)}
    got = assign(pids, nodes)
    firsts = Counter(ranking(p, nodes)[0] for p in pids)
    if max(firsts.values()) == 1:  # no two want the same node: each has its first choice
        assert all(got[p] == ranking(p, nodes)[0] for p in pids)
    assert assign(set(), nodes) == {} and assign(pids, set()) == {}
