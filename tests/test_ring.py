"""Look-ahead buffers: rows by absolute index, whatever the pushes; bounded; windows stay valid."""

from __future__ import annotations

import numpy as np
import pytest

from stream_filter.ring import RollingArray


def _rows(a: int, b: int) -> np.ndarray:
    return np.arange(a, b, dtype=np.float64)[:, None] * np.array([1.0, -1.0])


def test_rows_come_back_by_absolute_index_across_compaction_and_growth() -> None:
    ring = RollingArray((2,), keep=4, origin=10, spare=3)
    at = 10
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 9))  # sometimes more than the store holds: it grows
        ring.append(_rows(at, at + n))
        at += n
        assert ring.end == at
        lo = max(ring.start, at - 6)
        assert np.array_equal(ring.window(lo, at), _rows(lo, at))
        ring.trim(at - 4)
        assert ring.start == max(at - 4, 10)
    assert len(ring._store) <= 4 + 8 + 3  # bounded by the largest window ever asked of it, not the stream


def test_window_then_trim_returns_the_rows_and_forgets_the_older_ones() -> None:
    ring = RollingArray((2,), keep=8, origin=0)
    ring.append(_rows(0, 6))
    view = ring.window_then_trim(2, 6, 4)
    assert np.array_equal(view, _rows(2, 6))  # the view is still valid after the trim
    assert ring.start == 4 and ring.end == 6
    with pytest.raises(IndexError):
        ring.window(3, 6)
    # trimming never moves past the end, and an earlier keep point changes nothing
    ring.window_then_trim(4, 6, 99)
    assert ring.start == 6
    ring.append(_rows(6, 7))
    ring.window_then_trim(6, 7, 0)
    assert ring.start == 6 and np.array_equal(ring.window(6, 7), _rows(6, 7))


def test_asking_for_rows_not_held_is_an_error() -> None:
    ring = RollingArray((2,), keep=4, origin=5)
    ring.append(_rows(5, 8))
    for a, b in ((4, 6), (6, 9), (7, 6)):
        with pytest.raises(IndexError):
            ring.window(a, b)
        with pytest.raises(IndexError):
            ring.window_then_trim(a, b, 6)
