"""Batched chains (issue 12): a performer's output must not depend on who else is in its batch.

The reference is always the performer's solo run (a plain :class:`Pipeline` fed frame by frame, with the
same live changes and bypass at the same frames); the batched run must equal it bit for bit
(``np.array_equal``), for batches of 1, 7 and 64 rows of different parameters, ramps in flight and bypass
states, and for a performer that joins and leaves a batch mid-stream.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from stream_filter.batch import run_batch
from stream_filter.config import load_config
from stream_filter.errors import FrameError
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock
from stream_filter.synthetic import SyntheticPerformer

FPS = 60.0

#: live changes that differ per performer (cycled), so rows of a batch never share parameters
VARIANTS: list[dict[str, dict[str, Any]]] = [
    {},
    {"exaggerate": {"amount": 2.2}, "cartoon": {"strength": 1.0}},
    {"exaggerate": {"amount": 1.0}, "slow_in_out": {"amount": 0.0}},
    {"exaggerate": {"joints": {"@arms": 0.2}}, "cartoon": {"strength": 0.0}},
    {"smooth": {"enabled": True, "min_cutoff": 2.0, "beta": 0.4}},
    {"exaggerate": {"amount": 0.7, "max_angle_deg": 60.0}, "cartoon": {"root": 0.3}},
    {"overlap": {"delay_ms": 12.0}, "cartoon": {"joints": {"@legs": 1.0, "Left*": 0.5}}},
    {"exaggerate": {"root": 1.8, "root_yaw": 0.5}, "timing": {"mode": "steps", "steps": 3}},
]


def _events(k: int) -> dict[int, Callable[[Pipeline], None]]:
    """Mid-stream events of performer ``k``, by the frame index they come before: live changes that ramp
    (in flight while the batch runs) and bypass switches."""
    ev: dict[int, Callable[[Pipeline], None]] = {}
    at = 20 + 3 * (k % 7)
    ev[at] = lambda p: p.update({"exaggerate": {"amount": 1.2 + 0.1 * (k % 5)}, "cartoon": {"strength": 2.0}})
    if k % 3 == 1:
        ev[at + 9] = lambda p: setattr(p, "bypass", True)
        ev[at + 17] = lambda p: setattr(p, "bypass", False)
    if k % 4 == 2:
        ev[at + 5] = lambda p: p.update({"exaggerate": {"joints": {"@legs": 0.9}}, "slow_in_out": {"amount": 0.9}})
    return ev


def _performer(k: int, n: int) -> tuple[Callable[[], Pipeline], FrameBlock, dict[int, Callable[[Pipeline], None]]]:
    frames = SyntheticPerformer(fps=FPS, seed=100 + k).frames(7 * k, n)
    cfg = load_config(preset="cartoony")

    def make() -> Pipeline:
        pipe = Pipeline(frames.layout.skeleton, cfg.chain, FPS, performer=f"p{k}")
        pipe.update(VARIANTS[k % len(VARIANTS)])
        pipe.bypass = k % 5 == 3
        return pipe

    return make, frames, _events(k)


def _solo(make: Callable[[], Pipeline], frames: FrameBlock, events: dict[int, Callable[[Pipeline], None]]
          ) -> list[FrameBlock]:
    pipe = make()
    outs = []
    for i in range(len(frames)):
        if i in events:
            events[i](pipe)
        outs.append(pipe.push_block(frames[i : i + 1]))
    outs.append(pipe.flush())
    return outs


def _same(a: list[FrameBlock], b: list[FrameBlock]) -> bool:
    return len(a) == len(b) and all(
        len(x) == len(y) and np.array_equal(x.data, y.data) and np.array_equal(x.meta, y.meta)
        for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("size,n", [(1, 90), (7, 90), (64, 44)])
def test_each_row_equals_its_solo_run_bit_for_bit(size: int, n: int) -> None:
    perfs = [_performer(k, n) for k in range(size)]
    solo = [_solo(*p) for p in perfs]
    pipes = [make() for make, _, _ in perfs]
    outs: list[list[FrameBlock]] = [[] for _ in range(size)]
    for i in range(n):
        for k, (_, _, events) in enumerate(perfs):
            if i in events:
                events[i](pipes[k])
        res = run_batch([(pipes[k], perfs[k][1][i : i + 1]) for k in range(size)])
        for k, r in enumerate(res):
            assert isinstance(r, FrameBlock), r
            outs[k].append(r)
    for k in range(size):
        outs[k].append(pipes[k].flush())
    assert sum(len(b) for b in outs[0]) == n  # every frame came out
    for k in range(size):
        assert _same(outs[k], solo[k]), f"performer {k} of a batch of {size} differs from its solo run"


def test_joining_and_leaving_mid_stream_loses_nothing_and_matches_solo() -> None:
    """Performer 0 runs alone, joins a batch of 6 others, leaves it (a frame alone, then frames in a batch
    with other companions), and drops out for turns where it has no frame: its output is its solo run's."""
    n = 100
    perfs = [_performer(k, n) for k in range(7)]
    solo0 = _solo(*perfs[0])
    pipes = [make() for make, _, _ in perfs]
    out0: list[FrameBlock] = []
    # which companions share performer 0's turn at each frame: none, all, a few, then all again
    for i in range(n):
        companions = [] if i < 30 else list(range(1, 7)) if i < 55 else [2, 5] if i < 70 else [] if i < 75 \
            else list(range(1, 7))
        for k in (0, *companions):
            if i in perfs[k][2]:
                perfs[k][2][i](pipes[k])
        # a companion's frames are only those of its turns; what it misses it never gets (its own stream
        # skips), which does not matter to performer 0
        items = [(pipes[0], perfs[0][1][i : i + 1])] + [(pipes[k], perfs[k][1][i : i + 1]) for k in companions]
        r = run_batch(items)[0]
        assert isinstance(r, FrameBlock)
        out0.append(r)
    out0.append(pipes[0].flush())
    assert sum(len(b) for b in out0) == n
    assert _same(out0, solo0)
    got = FrameBlock.concat(out0[0].layout, out0)
    assert np.all(np.diff(got.meta[:, 0]) > 0)  # every frame once, in order


def test_a_bad_frame_fails_alone() -> None:
    n = 50
    perfs = [_performer(k, n) for k in range(4)]
    solo = [_solo(*p) for p in perfs]
    pipes = [make() for make, _, _ in perfs]
    outs: list[list[FrameBlock]] = [[] for _ in range(4)]
    for i in range(n):
        for k in range(4):
            if i in perfs[k][2]:
                perfs[k][2][i](pipes[k])
        blocks = [perfs[k][1][i : i + 1] for k in range(4)]
        if i == 30:
            bad = FrameBlock(blocks[2].layout, blocks[2].meta.copy(), blocks[2].data.copy())
            bad.data[0, 5] = np.nan
            blocks[2] = bad
        res = run_batch([(pipes[k], blocks[k]) for k in range(4)])
        for k, r in enumerate(res):
            if i == 30 and k == 2:
                assert isinstance(r, FrameError)
                continue
            assert isinstance(r, FrameBlock)
            outs[k].append(r)
    for k in (0, 1, 3):
        outs[k].append(pipes[k].flush())
        assert _same(outs[k], solo[k])


def test_a_stage_that_raises_in_the_batch_is_isolated_per_row(monkeypatch: pytest.MonkeyPatch) -> None:
    """The batched call raising makes the runner redo that stage row by row: only the row whose own
    filter raises fails, the others still equal their solo runs."""
    n = 45
    perfs = [_performer(k, n) for k in range(3)]
    solo = [_solo(*p) for p in perfs]
    pipes = [make() for make, _, _ in perfs]
    cartoon = type(pipes[0].filter("cartoon"))

    def broken(cls: Any, *a: Any) -> Any:
        raise RuntimeError("batched form broken")

    monkeypatch.setattr(cartoon, "process_rows", classmethod(broken))
    bad = pipes[1].filter("cartoon")
    original = bad.process

    def raising(data: Any, start: int, nn: int) -> Any:
        if start == 10:
            raise RuntimeError("this performer's filter fails")
        return original(data, start, nn)

    bad.process = raising  # type: ignore[method-assign]
    outs: list[list[FrameBlock]] = [[] for _ in range(3)]
    failed = 0
    for i in range(n):
        for k in range(3):
            if i in perfs[k][2]:
                perfs[k][2][i](pipes[k])
        for k, r in enumerate(run_batch([(pipes[k], perfs[k][1][i : i + 1]) for k in range(3)])):
            if isinstance(r, Exception):
                assert k == 1
                failed += 1
            else:
                outs[k].append(r)
    assert failed == 1
    for k in (0, 2):
        outs[k].append(pipes[k].flush())
        assert _same(outs[k], solo[k])


def test_rows_of_different_chains_or_layouts_are_batched_apart() -> None:
    a = _performer(0, 60)
    neutral = load_config(preset="neutral")
    frames_b = SyntheticPerformer(fps=FPS, seed=3, with_curves=False).frames(0, 60)
    pa = a[0]()
    pb = Pipeline(frames_b.layout.skeleton, neutral.chain, FPS)
    pc = Pipeline(frames_b.layout.skeleton, load_config(preset="cartoony").chain, FPS)
    assert len({pa.batch_key, pb.batch_key, pc.batch_key}) == 3
    ref_b = Pipeline(frames_b.layout.skeleton, neutral.chain, FPS)
    for i in range(60):
        ra, rb, rc = run_batch([(pa, a[1][i : i + 1]), (pb, frames_b[i : i + 1]), (pc, frames_b[i : i + 1])])
        want = ref_b.push_block(frames_b[i : i + 1])
        assert isinstance(ra, FrameBlock) and isinstance(rc, FrameBlock)
        assert isinstance(rb, FrameBlock) and np.array_equal(rb.data, want.data)


class _Collect:
    name = "collect"

    def __init__(self) -> None:
        self.got: dict[str, list[tuple[int, np.ndarray]]] = {}

    def hello(self, performer: Any) -> None:
        pass

    def frames(self, performer: Any, frames: list[Any], seqs: list[int]) -> None:
        self.got.setdefault(performer.pid, []).extend((s, f.data.copy()) for f, s in zip(frames, seqs, strict=True))

    def gone(self, performer: Any) -> None:
        pass

    def reset(self, performer: Any) -> None:
        pass


def _hub_run(batched: bool) -> tuple[dict[str, list[tuple[int, np.ndarray]]], Any]:
    """Eight performers through a hub, frames of one "turn" then a flush; live changes, bypass, a
    performer with two frames in one turn and a NaN frame on the way."""
    from stream_filter.hub import Hub

    t = [0.0]
    hub = Hub(load_config(preset="cartoony"), lambda: t[0])
    sink = _Collect()
    hub.sinks.append(sink)
    turns: list[Callable[[], None]] = []
    if batched:
        hub.batch_with(turns.append)
    streams = [SyntheticPerformer(fps=FPS, seed=40 + k).frames(0, 80) for k in range(8)]
    for i in range(80):
        t[0] = i / FPS
        for k, fr in enumerate(streams):
            if k == 5 and i % 9 == 4:
                continue  # its frame comes with the next one, two in one turn
            for ii in ([i - 1, i] if k == 5 and i % 9 == 5 else [i]):
                frame = fr.frame(ii)
                if k == 2 and ii == 50:
                    bad = fr[ii : ii + 1]
                    data = bad.data.copy()
                    data[0, 7] = np.nan
                    frame = FrameBlock(bad.layout, bad.meta.copy(), data).frame(0)
                hub.ingest(f"p{k}", "test", frame, t[0], fps=FPS, seq=ii)
            if i == 30 and k == 3:
                hub.performers["p3"].update({"exaggerate": {"amount": 2.5}})
            if i == 40 and k == 1:
                hub.set_bypass(True, ["p1"])
        while turns:
            turns.pop(0)()
    return sink.got, hub


def test_the_hub_batched_delivers_what_it_delivers_synchronously() -> None:
    sync, hub_s = _hub_run(False)
    batched, hub_b = _hub_run(True)
    assert hub_b.batches_run > 0 and hub_b.batch_rows > hub_b.batches_run  # it did batch
    assert sync.keys() == batched.keys()
    for pid in sync:
        a, b = sync[pid], batched[pid]
        assert [s for s, _ in a] == [s for s, _ in b], pid
        assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(a, b, strict=True)), pid
    assert hub_s.performers["p2"].counters.dropped == hub_b.performers["p2"].counters.dropped == 1
    for pid, p in hub_s.performers.items():
        assert p.counters.as_dict() == hub_b.performers[pid].counters.as_dict()


# -- each filter's batched form against its own solo run ------------------------------------------------------
# Rows are bare filters (no pipeline): every row its own stream, its own live changes at its own frames (ramps
# in flight while the batch runs), fed through its own StageRunner; the batched call of a frame is
# ``process_rows`` over every row's window, the solo reference the same filter built and changed alike and
# called with ``process``. Structural parameters (exaggerate's base, timing's look-ahead) are per test: rows
# of one batch share them by construction.

from stream_filter import quat as Q  # noqa: E402
from stream_filter.filters import FILTERS, Filter, FilterContext  # noqa: E402
from stream_filter.pipeline import StageRunner  # noqa: E402
from stream_filter.pose import Layout  # noqa: E402

#: per filter: live changes per row (cycled by row), applied at frames 0 and 9 + row % 6
LIVE: dict[str, list[dict[str, Any]]] = {
    "exaggerate": [
        {"amount": 1.6, "joints": {"@legs": 0.5, "@root": 0.0, "@torso": 0.8}},
        {"amount": 2.4, "max_angle_deg": 50.0},
        {"amount": 1.0},
        {"amount": 0.6, "root": 1.7},
        {"amount": 1.9, "root_yaw": 0.6},
        {"amount": 1.3, "joints": {"Left*": 0.0}, "root": 0.4},
        {"amount": 3.0, "max_angle_deg": 120.0, "root_yaw": 1.0, "joints": {"@arms": 0.3}},
    ],
    "slow_in_out": [
        {"amount": 0.5},
        {"amount": 0.0},
        {"amount": 1.0, "type": "in", "function": "cubic"},
        {"amount": 0.8, "type": "out", "min_segment_ms": 60.0, "hysteresis": 0.2},
        {"amount": 0.3, "joints": {"@arms": 2.0}},
    ],
    "timing": [
        {"mode": "off"},
        {"mode": "steps", "steps": 3},
        {"mode": "steps", "steps": 2},
        {"mode": "retime", "max_lag_ms": 40.0},
    ],
    "overlap": [
        {"delay_ms": 0.0},
        {"delay_ms": 12.0},
        {"delay_ms": 30.0, "falloff": 0.6},
        {"delay_ms": 8.0, "joints": {"@legs": 0.0, "Right*": 2.0}},
    ],
    "smooth": [
        {"enabled": False},
        {"enabled": True, "min_cutoff": 2.0, "beta": 0.4},
        {"enabled": True, "min_cutoff": 0.5, "d_cutoff": 3.0, "joints": {"@arms": 0.5}},
    ],
    "cartoon": [
        {"strength": 3.0},
        {"strength": 0.0},
        {"strength": 1.5, "root": 0.3, "joints": {"@legs": 0.3}},
    ],
}

#: (filter, structural parameters) the per-filter tests run
STRUCTURES: list[tuple[str, dict[str, Any]]] = [
    *(("exaggerate", {"base": b}) for b in ("neutral", "mean", "first", "rest", "none", "min", "max", "center")),
    ("exaggerate", {"base": "neutral", "positions": True}),
    ("slow_in_out", {"max_segment_ms": 150.0}),
    ("timing", {"mode": "off"}),
    ("timing", {"mode": "steps", "hold": "middle", "base_fps": 24.0}),
    ("timing", {"mode": "retime", "max_segment_ms": 150.0}),
    ("overlap", {}),
    ("smooth", {}),
    ("cartoon", {}),
]


def _rows_of(name: str, struct: dict[str, Any], size: int, n: int
             ) -> list[tuple[FilterContext, F64, Callable[[Filter, int], None]]]:
    out = []
    for k in range(size):
        frames = SyntheticPerformer(fps=FPS, seed=300 + k).frames(5 * k, n)
        data = frames.data.copy()
        lay = frames.layout
        lay.rot_view(data)[:], _ = Q.continuous(lay.rot_view(data))  # what ingest does
        ctx = FilterContext(lay.skeleton, Layout(lay.skeleton, lay.aux_size), FPS, 12)
        variants = LIVE[name]
        first, later = variants[k % len(variants)], variants[(k + 2) % len(variants)]
        if name == "timing" and struct["mode"] != "retime":  # retime needs its look-ahead reserved
            first = first if first.get("mode") != "retime" else {"mode": "steps", "steps": 4}
            later = later if later.get("mode") != "retime" else {"mode": "off"}
        at = 9 + k % 6

        def event(f: Filter, i: int, first: dict[str, Any] = first, later: dict[str, Any] = later, at: int = at,
                  k: int = k, data: F64 = data) -> None:
            if i == 0:
                f.update(first)
            elif i == at:
                f.update(later)
            elif i == at + 4 and k % 3 == 0 and hasattr(f, "calibrate"):
                f.calibrate(data[i - 3])  # a new neutral pose slerping in
        out.append((ctx, data, event))
    return out


F64 = np.ndarray


def _run_filter_rows(name: str, struct: dict[str, Any], size: int, n: int, nudge: tuple[int, int] | None = None
                     ) -> tuple[list[list[F64]], list[list[F64]]]:
    """Every row's outputs batched and solo. ``nudge = (row, frame)`` adds 1e-15 to that row's input of
    that frame in the batched run only."""
    cls = FILTERS[name]
    rows = _rows_of(name, struct, size, n)
    params = cls.defaults() | struct
    solo = [cls(ctx, params) for ctx, _, _ in rows]
    batch = [cls(ctx, params) for ctx, _, _ in rows]
    width = rows[0][1].shape[1]
    rs = [StageRunner(f, width) for f in solo]
    rb = [StageRunner(f, width) for f in batch]
    got: list[list[F64]] = [[] for _ in range(size)]
    want: list[list[F64]] = [[] for _ in range(size)]
    for i in range(n):
        wins, starts, who = [], [], []
        for k, (_, data, event) in enumerate(rows):
            event(solo[k], i)
            event(batch[k], i)
            o = rs[k].push(data[i : i + 1])
            if o is not None:
                want[k].append(o.copy())
            row = data[i : i + 1]
            if nudge == (k, i):
                row = row.copy()
                row[0, 3] += 1e-15
            t = rb[k].take(row)
            if t is None:
                continue
            w, s, m = t
            if m != 1:
                got[k].append(batch[k].process(w, s, m).copy())
            else:
                wins.append(w)
                starts.append(s)
                who.append(k)
        if who:
            outs = cls.process_rows([batch[k] for k in who], wins, starts)
            for k, o in zip(who, outs, strict=True):
                assert o.shape == (1, width)
                got[k].append(np.array(o))
    return got, want


@pytest.mark.parametrize("size,n", [(1, 60), (7, 60), (64, 36)])
@pytest.mark.parametrize("name,struct", STRUCTURES,
                         ids=[f"{n}-{'-'.join(map(str, s.values()))}" for n, s in STRUCTURES])
def test_each_filter_batched_equals_its_solo_rows_bit_for_bit(name: str, struct: dict[str, Any], size: int,
                                                               n: int) -> None:
    got, want = _run_filter_rows(name, struct, size, n)
    assert sum(len(g) for g in got) > 0
    for k in range(size):
        assert len(got[k]) == len(want[k])
        for i, (a, b) in enumerate(zip(got[k], want[k], strict=True)):
            assert np.array_equal(a, b), f"{name} row {k} of {size}, output {i}: differs from its solo run"


@pytest.mark.parametrize("name,struct", [("exaggerate", {"base": "neutral"}), ("overlap", {}), ("cartoon", {}),
                                         ("slow_in_out", {"max_segment_ms": 150.0})])
def test_a_perturbation_of_1e_15_in_one_row_is_caught(name: str, struct: dict[str, Any]) -> None:
    """The comparison is bit-exact, not approximate: 1e-15 added to one input value of one row at one
    frame makes that row (and only it) differ from its solo run."""
    size, n = 7, 40
    got, want = _run_filter_rows(name, struct, size, n, nudge=(4, 25))
    differs = [k for k in range(size)
               if not all(np.array_equal(a, b) for a, b in zip(got[k], want[k], strict=True))]
    assert differs == [4]


def test_a_batch_runner_bug_is_a_fault_not_an_exception_in_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """``flush_batch`` runs as an event-loop callback: whatever the batch runner raises is counted at the
    hub's fault boundary and resets the performers involved, who warm up again; nothing escapes."""
    from stream_filter import hub as hub_module
    from stream_filter.hub import Hub

    t = [0.0]
    hub = Hub(load_config(preset="neutral"), lambda: t[0])
    sink = _Collect()
    hub.sinks.append(sink)
    turns: list[Callable[[], None]] = []
    hub.batch_with(turns.append)
    streams = [SyntheticPerformer(fps=FPS, seed=60 + k).frames(0, 40) for k in range(3)]

    def turn(i: int) -> None:
        t[0] = i / FPS
        for k, fr in enumerate(streams):
            hub.ingest(f"p{k}", "test", fr.frame(i), t[0])
        while turns:
            turns.pop()()

    for i in range(20):
        turn(i)
    assert all(hub.performers[f"p{k}"].pipeline is not None for k in range(3))

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("a bug in the batch runner")

    monkeypatch.setattr(hub_module, "run_batch", broken)
    turn(20)  # must not raise
    assert hub.faults.counts.get("performer", 0) >= 1
    assert all(hub.performers[f"p{k}"].pipeline is None for k in range(3))  # reset: they warm up again
    monkeypatch.undo()
    for i in range(21, 40):
        turn(i)
    assert all(hub.performers[f"p{k}"].pipeline is not None for k in range(3))
