"""The batched safety pass (issue 12): ``Safety.process_rows`` gives each row exactly its solo run's bits.

Real CMU clips, strongly exaggerated upstream (differently per row) so that the pass corrects on many frames
— feet pinned (fully and partly), hinges turned back, arms guarded — with its own live parameters different
per row (margins, contact and release heights, clearance, parts switched off), ramps in flight, bypass, and
a performer joining and leaving a batch. The reference is always the performer's solo pipeline fed frame by
frame with the same events (``np.array_equal``, and the same signs of zero)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from conftest import CLIP_FILES, clip
from helpers import rotation_only

from stream_filter.batch import run_batch
from stream_filter.config import load_config
from stream_filter.filters.safety import Safety
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock
from stream_filter.synthetic import SyntheticPerformer

CLIPS = [p.name for p in CLIP_FILES if "walk" in p.name or "run" in p.name or "jump" in p.name
         or "punch" in p.name or "dance" in p.name] or [p.name for p in CLIP_FILES]

#: the safety pass's own live parameters, cycled over rows (so rows of one batch differ)
SAFETY: list[dict[str, Any]] = [
    {},
    {"hinge_margin_deg": 2.0, "contact_m": 0.09, "release_m": 0.2},
    {"clearance_m": 0.08, "hinge_margin_deg": 0.0},
    {"contact_m": 0.04, "release_m": 0.06, "clearance_m": 0.0},
    {"self_contact": False},
    {"hinge_margin_deg": 30.0, "release_m": 0.3},
    {"heading": False, "clearance_m": 0.05},
    {"feet": False, "hinges": True},
]

BONES = "cmu_07_01_walk.bvh"
Events = dict[int, Callable[[Pipeline], None]]


def _events(k: int) -> Events:
    """Mid-stream events of row ``k``: a ramp in flight (exaggeration and cartoon strength), live safety
    changes (numbers and switches, which move the row between groups of the batch) and bypass."""
    ev: Events = {}
    at = 30 + 2 * (k % 9)
    ev[at] = lambda p: p.update({"exaggerate": {"amount": 1.5 + 0.15 * (k % 6)}, "cartoon": {"strength": 2.5}})
    if k % 3 == 0:
        ev[at + 7] = lambda p: p.update({"safety": {"clearance_m": 0.03 + 0.01 * (k % 4), "contact_m": 0.07}})
    if k % 4 == 1:
        ev[at + 4] = lambda p: p.update({"safety": {"feet": False}})
        ev[at + 15] = lambda p: p.update({"safety": {"feet": True}})
    if k % 5 == 2:
        ev[at + 3] = lambda p: setattr(p, "bypass", True)
        ev[at + 11] = lambda p: setattr(p, "bypass", False)
    return ev


def _performer(k: int, n: int, preset: str) -> tuple[Callable[[], Pipeline], FrameBlock, Events]:
    c = clip(CLIPS[k % len(CLIPS)])
    first = (53 * k) % max(1, len(c.frames) - n)
    # every clip's motion on one subject's bones (the CMU clips share joint names and layout), so that all
    # rows share a batch
    part = c.frames[first : first + n]
    frames = FrameBlock(clip(BONES).frames.layout, part.meta.copy(), part.data.copy())
    if preset == "safety":  # the pass alone behind a strong exaggeration (the pass is most of the work)
        cfg = load_config(preset="neutral", sets=["exaggerate.base='rest'", "safety.enabled=true"]).chain
    else:
        cfg = load_config(preset=preset).chain

    def make() -> Pipeline:
        pipe = Pipeline(frames.layout.skeleton, cfg, c.fps, performer=f"p{k}")
        assert pipe.batch_key == Pipeline(frames.layout.skeleton, cfg, c.fps).batch_key
        pipe.update({"exaggerate": {"amount": 1.4 + 0.12 * (k % 8)}, "safety": SAFETY[k % len(SAFETY)]})
        if preset != "safety":
            pipe.update({"cartoon": {"strength": 1.0 + 0.3 * (k % 5)}})
        pipe.bypass = k % 11 == 4
        return pipe

    return make, frames, _events(k)


def _solo(make: Callable[[], Pipeline], frames: FrameBlock, events: Events) -> list[FrameBlock]:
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
        len(x) == len(y) and np.array_equal(x.data, y.data) and np.array_equal(np.signbit(x.data), np.signbit(y.data))
        and np.array_equal(x.meta, y.meta) for x, y in zip(a, b, strict=True))


class _Spy:
    """Counts what the batched form did: rows through it, and frames each correction changed."""

    def __init__(self) -> None:
        self.rows = 0
        self.changed = {"hinges": 0, "feet": 0, "arms": 0}


@contextmanager
def _spy(monkeypatch: pytest.MonkeyPatch) -> Iterator[_Spy]:
    spy = _Spy()
    orig_pass = Safety._pass_rows

    def pass_rows(fs: Any, windows: Any, starts: Any, key: Any) -> Any:
        spy.rows += len(fs)
        return orig_pass(fs, windows, starts, key)

    monkeypatch.setattr(Safety, "_pass_rows", staticmethod(pass_rows))

    def counting(name: str, part: str) -> None:
        orig = getattr(Safety, name)

        def wrapped(self: Safety, *a: Any) -> Any:
            rot = next(x for x in a if isinstance(x, np.ndarray) and x.ndim == 3 and x.shape[-1] == 4)
            before = rot.copy()
            got = orig(self, *a)
            spy.changed[part] += int(np.count_nonzero(np.any(rot != before, axis=(1, 2))))
            return got

        monkeypatch.setattr(Safety, name, wrapped)

    counting("_limit_hinges_rows", "hinges")
    counting("_pin_feet_rows", "feet")
    counting("_guard_arms_rows", "arms")
    yield spy


def _batched(perfs: list[tuple[Callable[[], Pipeline], FrameBlock, Events]], n: int) -> list[list[FrameBlock]]:
    pipes = [make() for make, _, _ in perfs]
    outs: list[list[FrameBlock]] = [[] for _ in perfs]
    for i in range(n):
        for k, (_, _, events) in enumerate(perfs):
            if i in events:
                events[i](pipes[k])
        res = run_batch([(pipes[k], perfs[k][1][i : i + 1]) for k in range(len(perfs))])
        for k, r in enumerate(res):
            assert isinstance(r, FrameBlock), r
            outs[k].append(r)
    for k in range(len(perfs)):
        outs[k].append(pipes[k].flush())
    return outs


@pytest.mark.parametrize("preset", ["safety", "cartoony"])
@pytest.mark.parametrize("size,n", [(1, 130), (7, 130), (64, 90)])
def test_batched_safety_rows_equal_their_solo_runs_on_cmu_clips(size: int, n: int, preset: str,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    perfs = [_performer(k, n, preset) for k in range(size)]
    solo = [_solo(*p) for p in perfs]
    with _spy(monkeypatch) as spy:
        outs = _batched(perfs, n)
    for k in range(size):
        assert sum(len(b) for b in outs[k]) == n
        assert _same(outs[k], solo[k]), f"row {k} of a batch of {size} ({preset}) differs from its solo run"
    if size > 1:  # the batched form ran, and corrected on many frames
        assert spy.rows > size * 10
        assert spy.changed["feet"] > size * 5 and spy.changed["hinges"] > size and spy.changed["arms"] > 0, \
            spy.changed


def test_a_row_joining_and_leaving_the_batch_matches_its_solo_run() -> None:
    n = 120
    perfs = [_performer(k, n, "cartoony") for k in range(7)]
    solo0 = _solo(*perfs[0])
    pipes = [make() for make, _, _ in perfs]
    out0: list[FrameBlock] = []
    for i in range(n):
        companions = [] if i < 40 else list(range(1, 7)) if i < 65 else [3, 6] if i < 80 else [] if i < 86 \
            else list(range(1, 7))
        for k in (0, *companions):
            if i in perfs[k][2]:
                perfs[k][2][i](pipes[k])
        items = [(pipes[0], perfs[0][1][i : i + 1])] + [(pipes[k], perfs[k][1][i : i + 1]) for k in companions]
        r = run_batch(items)[0]
        assert isinstance(r, FrameBlock)
        out0.append(r)
    out0.append(pipes[0].flush())
    assert _same(out0, solo0)


def test_the_harness_sees_a_row_off_by_1e_15(monkeypatch: pytest.MonkeyPatch) -> None:
    """The invariance check can fail: one row of the batched pass nudged by 1e-15 (relative) is caught."""
    n = 80
    perfs = [_performer(k, n, "safety") for k in range(5)]
    solo = [_solo(*p) for p in perfs]
    orig = Safety._pass_rows
    done = []

    def nudged(fs: Any, windows: Any, starts: Any, key: Any) -> Any:
        out = orig(fs, windows, starts, key)
        if starts[0] >= 20 and not done:  # one row of one call: its pelvis rotation, by a few ulps
            out[-1, 10] *= 1.0 + 1e-15
            done.append(1)
        return out

    monkeypatch.setattr(Safety, "_pass_rows", staticmethod(nudged))
    outs = _batched(perfs, n)
    differ = [k for k in range(5) if not _same(outs[k], solo[k])]
    assert len(differ) == 1


def test_rows_whose_measured_parts_differ_each_match_their_solo_run() -> None:
    """Issue 16: one skeleton (the humanoid with local positions), some performers sending their bone
    positions and some only rotations (every position 0, so the pass turns the parts it cannot measure
    off). One batch key, different parts on — and some senders of positions with those parts switched off
    live, so that their switches are the rotation-only rows': each row is still its solo run, bit for bit."""
    n = 90
    moving = SyntheticPerformer(60.0, has_positions=True, with_curves=False).frames(0, n)
    flat = rotation_only(n)
    cfg = load_config(preset="cartoony").chain
    perfs = []
    for k in range(8):
        frames = flat if k % 2 else moving

        def make(k: int = k) -> Pipeline:
            pipe = Pipeline(moving.layout.skeleton, cfg, 60.0, performer=f"p{k}")  # (one skeleton for all)
            pipe.update({"exaggerate": {"amount": 1.3 + 0.1 * k}})
            if k % 4 == 2:
                pipe.update({"safety": {"hinges": False, "feet": False, "self_contact": False}})
            return pipe

        perfs.append((make, frames, {}))
    solo = [_solo(*p) for p in perfs]
    outs = _batched(perfs, n)  # type: ignore[arg-type]
    for k in range(8):
        assert all(np.isfinite(b.data).all() for b in outs[k]), k
        assert _same(outs[k], solo[k]), f"row {k} differs from its solo run"
