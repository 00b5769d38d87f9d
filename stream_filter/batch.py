"""Batched chains: many performers' frames through their chains as rows of one vectorised call per stage.

Theory of operation
-------------------
Per frame, most of a chain's cost is the fixed dispatch of its numpy calls, not the work per joint: at one
performer a call, capacity is bought with calls, not arithmetic. So the frames of every performer that
completed a frame in one event-loop turn go through the chain together (:func:`run_batch`), grouped by
:attr:`Pipeline.batch_key <stream_filter.pipeline.Pipeline.batch_key>` — the same skeleton, layout, rate and
chain structure — and each stage runs once per group on arrays ``[P, …]`` (P = the rows present).

**State stays with the performer.** Every performer keeps its own :class:`~stream_filter.pipeline.Pipeline`:
its stage buffers, its filters' live parameters, ramps, caches and trackers. The batch owns nothing
between calls: for a call it takes each row's window from that row's own buffer
(:meth:`StageRunner.take <stream_filter.pipeline.StageRunner.take>`), lets the filter class compute every
row at once (:meth:`Filter.process_rows <stream_filter.filters.base.Filter.process_rows>`), and hands each
row's output on to that row's next buffer. So a performer "joins" a batch by having a frame in the same turn
as others of its key and "leaves" by not having one, or by a rebuild that changes its key: nothing moves,
no frame is lost, and there is nothing that could jump. A row that is not steady (warming up, a block of
several frames) runs that stage alone, in the same call.

**A row's output never depends on its batch.** A filter's batched form does per row exactly the arithmetic
of its single-performer form (elementwise operations, reductions and products over the same axis
lengths), so P = 1 is the plain pipeline and every row is bit for bit its solo run (tested at P = 1, 7 and
64 with mixed parameters, ramps in flight and bypass). Filters without a batched form run row by row
inside the batch (the default :meth:`~stream_filter.filters.base.Filter.process_rows`), which is
trivially invariant.

**Faults stay per row.** Validation (:func:`~stream_filter.pipeline.check_block`) and ingest run per row
before any stage: a bad frame fails alone. If a batched stage raises, that stage is run again row by row
and only the rows that raise fail; the others carry on. A failed row's exception is returned in its place.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .filters import Filter
from .pipeline import Pipeline, check_block
from .pose import FrameBlock

__all__ = ["run_batch", "BatchResult"]

F64 = NDArray[np.float64]
#: per item: the frames that came out, or what the row raised
BatchResult = FrameBlock | Exception


def run_batch(items: Sequence[tuple[Pipeline, FrameBlock]], checked: bool = False) -> list[BatchResult]:
    """Push each ``block`` into its ``pipeline``, as :meth:`Pipeline.push_block` would, batching rows of
    equal :attr:`~Pipeline.batch_key`; results in item order (a row that raised gets its exception).

    A pipeline appears at most once (the caller runs a performer's second frame of a turn in a second
    call, so its frames stay in order). ``checked``: every block already passed
    :func:`~stream_filter.pipeline.check_block` for its pipeline (the hub validates as frames arrive)."""
    results: list[BatchResult | None] = [None] * len(items)
    groups: dict[Any, list[int]] = {}
    for i, (pipe, block) in enumerate(items):
        if len(block) == 1 and not pipe.closed:
            groups.setdefault(pipe.batch_key, []).append(i)
        else:
            results[i] = _solo(pipe, block, checked)
    for idx in groups.values():
        if len(idx) == 1:
            i = idx[0]
            results[i] = _solo(*items[i], checked)
        else:
            _run_group(items, idx, results, checked)
    assert all(r is not None for r in results)
    return results  # type: ignore[return-value]


def _solo(pipe: Pipeline, block: FrameBlock, checked: bool) -> BatchResult:
    try:
        return pipe.push_block(block, checked)
    except Exception as e:
        return e


def _run_group(items: Sequence[tuple[Pipeline, FrameBlock]], idx: list[int], results: list[BatchResult | None],
               checked: bool) -> None:
    """One frame for each of several pipelines of one key: every stage once for all steady rows.

    The ends of the chain run for all rows at once too (:meth:`Pipeline.begin_rows`,
    :meth:`Pipeline.end_rows`: the hemisphere handling is one call over the rows); only the validation of
    each frame, which may fail a row alone, stays per row."""
    ok: list[int] = []
    for i in idx:
        pipe, block = items[i]
        if checked:
            ok.append(i)
            continue
        try:
            check_block(block, pipe.layout)
            ok.append(i)
        except Exception as e:  # a frame the pipeline refuses (FrameError) fails alone
            results[i] = e
    if not ok:
        return
    pipes = [items[i][0] for i in ok]
    try:
        first = Pipeline.begin_rows(pipes, [items[i][1] for i in ok], True)
    except Exception as e:  # not expected once validated (a bookkeeping fault): these rows fail with it
        for i in ok:
            results[i] = e
        return
    rows: list[tuple[int, Pipeline, F64]] = [(i, pipe, first[r : r + 1]) for r, (i, pipe) in enumerate(zip(ok, pipes,
                                                                                                          strict=True))]
    n_stages = len(pipes[0].runners)
    for s in range(n_stages):
        nxt: list[tuple[int, Pipeline, F64]] = []
        batch: list[tuple[int, Pipeline]] = []
        filters: list[Filter] = []
        wins: list[F64] = []
        starts: list[int] = []
        for i, pipe, data in rows:
            runner = pipe.runners[s]
            try:
                got = runner.take(data)
                if got is None:  # still filling this stage's look-ahead: no output this frame
                    results[i] = pipe.end(None)
                    pipe.pushed(items[i][1])
                    continue
                win, start, n = got
                if n == 1:
                    batch.append((i, pipe))
                    filters.append(runner.filter)
                    wins.append(win)
                    starts.append(start)
                else:  # the first window of a stage (several rows at once): this row alone
                    nxt.append((i, pipe, runner.filter.process(win, start, n)))
            except Exception as e:
                results[i] = e
        if batch:
            try:
                outs: Sequence[F64] | None = type(filters[0]).process_rows(filters, wins, starts)
            except Exception:
                outs = None
            if outs is None:  # isolate the culprit: the stage again, row by row
                for (i, pipe), f, w, st in zip(batch, filters, wins, starts, strict=True):
                    try:
                        nxt.append((i, pipe, f.process(w, st, 1)))
                    except Exception as e:
                        results[i] = e
            else:
                nxt += [(i, pipe, out) for (i, pipe), out in zip(batch, outs, strict=True)]
        rows = nxt
    single = [(i, pipe, data) for i, pipe, data in rows if len(data) == 1]
    if len(single) > 1:
        try:
            frames: list[BatchResult] = list(Pipeline.end_rows([pipe for _, pipe, _ in single],
                                                               [data for _, _, data in single]))
        except Exception as e:  # not expected (a bookkeeping fault): these rows fail with it
            frames = [e] * len(single)
        for (i, pipe, _), frame in zip(single, frames, strict=True):
            results[i] = frame
            if isinstance(frame, FrameBlock):
                pipe.pushed(items[i][1])
        rows = [r for r in rows if len(r[2]) != 1]
    for i, pipe, data in rows:
        try:
            results[i] = pipe.end(data)
            pipe.pushed(items[i][1])
        except Exception as e:
            results[i] = e
