"""A performer's lifecycle (one transition table) and the hub's routing, with an injected clock."""

from __future__ import annotations

import numpy as np
import pytest

from stream_filter.config import load_config
from stream_filter.hub import Hub
from stream_filter.live import LiveParams
from stream_filter.performer import TRANSITIONS, IllegalTransition, Performer, State, estimate_fps
from stream_filter.synthetic import SyntheticPerformer


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Collect:
    """A sink that keeps what it is given."""

    name = "collect"

    def __init__(self) -> None:
        self.got: list = []  # type: ignore[type-arg]
        self.hellos = 0
        self.gone_ids: list[str] = []

    def hello(self, p: Performer) -> None:
        self.hellos += 1

    def frames(self, p: Performer, frames: list, seqs: list[int]) -> None:  # type: ignore[type-arg]
        self.got += frames

    def reset(self, p: Performer) -> None:
        pass

    def gone(self, p: Performer) -> None:
        self.gone_ids.append(p.pid)


def test_lifecycle_warming_streaming_stale_gone_and_back() -> None:
    cfg = load_config(preset="cartoony", sets=["service.stale_ms=500", "service.gone_ms=2000"])
    clock = Clock()
    hub = Hub(cfg, clock)
    sink = Collect()
    hub.sinks.append(sink)
    perf = SyntheticPerformer(fps=60.0)
    frames = perf.frames(0, 200)
    for i in range(100):
        clock.t = 100.0 + i / 60
        hub.ingest("a", "test", frames.frame(i), clock.t)
    p = hub.performers["a"]
    assert p.state is State.STREAMING and p.fps == 60.0  # measured from the first 8 frames
    lookahead = round(cfg.chain.total_lookahead_ms() * 60 / 1000)  # cartoony's look-ahead, in frames
    assert p.counters.frames_out == 100 - lookahead
    clock.t += 0.6
    hub.tick()
    assert p.state is State.STALE and p.counters.frames_out == 100  # the look-ahead was drained
    assert len(sink.got) == 100 - lookahead + 1  # ... and goes out at the stream's rate: the first of it now
    clock.t += (lookahead - 1) / 60
    hub.tick()
    assert len(sink.got) == 100
    for i in range(8):  # input again: a new epoch, the rate is measured again, then a fresh pipeline
        hub.ingest("a", "test", frames.frame(150 + i), clock.t + i / 60)
        assert (p.pipeline is None) == (i < 7)
    assert p.state is State.WARMING and p.pipeline is not None and p.pipeline.n_in == 8
    assert sink.hellos == 2 and len(sink.got) == 100  # a hello per pipeline built
    clock.t += 3.0
    hub.tick()
    hub.tick()
    assert "a" not in hub.performers and sink.gone_ids == ["a"]


def test_transition_table_refuses_illegal_moves() -> None:
    p = Performer("x", "test", LiveParams(load_config().chain))
    assert (State.GONE, "input") not in TRANSITIONS
    p.state = State.GONE
    with pytest.raises(IllegalTransition, match="gone"):
        p._go("input")


def test_rate_estimate_snaps_to_common_rates() -> None:
    assert estimate_fps(list(np.arange(10) / 59.7)) == 60.0
    assert estimate_fps(list(np.arange(10) / 119.0 + np.random.default_rng(0).normal(0, 1e-4, 10))) == 120.0
    assert estimate_fps(list(np.arange(10) / 37.0)) == pytest.approx(37.0)
    assert estimate_fps([1.0, 1.0]) is None


def test_layout_change_rebuilds_the_pipeline() -> None:
    from protocols.vmc.codec import ROOT_AUX, vmc_skeleton
    from stream_filter.pose import FrameBlock, Layout

    clock = Clock()
    hub = Hub(load_config(preset="neutral", sets=["chain=[]"]), clock)
    for curves, n in ((("A",), 20), (("A", "Joy"), 20)):
        lay = Layout(vmc_skeleton(curves), ROOT_AUX)
        for i in range(n):
            b = FrameBlock.from_arrays(lay, [clock.t], np.zeros(3), np.tile([0, 0, 0, 1.0], (55, 1)),
                                       curves=np.zeros(len(curves)))
            hub.ingest("v", "vmc", b.frame(0), clock.t, new_layout=(i == 0))
            clock.t += 1 / 60
    p = hub.performers["v"]
    assert p.counters.rebuilds == 1 and p.layout is not None and p.layout.n_curves == 2
    assert p.counters.frames_out == 40


def test_a_new_epoch_keeps_the_latched_neutral_pose() -> None:
    """A take starts a fresh pipeline (so that it replays exactly); the look must not change with it: the
    new pipeline starts from the neutral pose the old one latched at its first frame, not from whatever
    pose the performer holds when record is pressed."""
    cfg = load_config(preset="cartoony")
    clock = Clock()
    hub = Hub(cfg, clock)
    frames = SyntheticPerformer(fps=60.0).frames(0, 200)
    for i in range(120):
        clock.t = 100.0 + i / 60
        hub.ingest("a", "test", frames.frame(i), clock.t)
    p = hub.performers["a"]
    assert p.pipeline is not None
    before = p.pipeline.neutral_pose()
    assert before is not None
    assert not np.allclose(before, frames.data[119])  # the pose when "record" is pressed is another
    p.new_epoch()
    assert p.neutral_row is not None and np.array_equal(p.neutral_row, before)
    for i in range(120, 140):
        clock.t = 100.0 + i / 60
        hub.ingest("a", "test", frames.frame(i), clock.t)
    assert p.pipeline is not None and p.pipeline.n_in > 0
    after = p.pipeline.neutral_pose()
    assert after is not None and np.array_equal(after, before)
