"""Issue 9 without sockets: what one frame, one command or one sink could do to the whole service, through
the hub, the performer lifecycle, the VMC frame assembly and the command model, with an injected clock.
Each test names the defect it pins (the numbers of issue 9)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from protocols.osc import codec as osc
from protocols.vmc.codec import BLEND_APPLY, BLEND_VAL, BONE, TIME, FrameAssembler, VmcDecoder
from stream_filter.config import load_config
from stream_filter.control import Controller
from stream_filter.epoch import Order, Verdict
from stream_filter.errors import ConfigError
from stream_filter.filters.base import increment_taps
from stream_filter.hub import Hub
from stream_filter.performer import MAX_FPS, MIN_FPS, State, estimate_fps
from stream_filter.pose import Frame
from stream_filter.synthetic import SyntheticPerformer


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Collect:
    """A sink that keeps what it is given (and can be told to fail for one performer)."""

    name = "collect"

    def __init__(self, fail_for: str | None = None) -> None:
        self.got: dict[str, list[tuple[int, Frame]]] = {}
        self.times: dict[str, list[float]] = {}
        self.fail_for = fail_for
        self.resets: list[str] = []
        self.clock: Clock | None = None

    def hello(self, p: object) -> None:
        pass

    def frames(self, p, frames, seqs) -> None:  # type: ignore[no-untyped-def]
        if p.pid == self.fail_for:
            raise RuntimeError("a bug in this sink, for this performer")
        self.got.setdefault(p.pid, []).extend(zip(seqs, frames, strict=True))
        if self.clock is not None:
            self.times.setdefault(p.pid, []).extend([self.clock.t] * len(frames))

    def gone(self, p: object) -> None:
        pass

    def reset(self, p) -> None:  # type: ignore[no-untyped-def]
        self.resets.append(p.pid)


def _feed(hub: Hub, clock: Clock, pid: str, frames, start: int, n: int, fps: float = 60.0, **kw: object) -> None:  # type: ignore[no-untyped-def]
    for i in range(start, start + n):
        clock.t += 1 / fps
        hub.ingest(pid, "test", frames.frame(i), clock.t, **kw)  # type: ignore[arg-type]


SYN = SyntheticPerformer(fps=60.0).frames(0, 400)


# -- #2: the stream-rate estimate is bounded ----------------------------------------------------------------
def test_rate_from_timestamps_a_microsecond_apart_is_never_a_100khz_pipeline() -> None:
    """Eight frames 1 µs apart froze the loop building a 49,000-frame look-ahead (quadratic taps)."""
    clock = Clock()
    hub = Hub(load_config(preset="cartoony"), clock)
    t0 = time.perf_counter()
    for i in range(70):
        f = Frame(SYN.layout, SYN.meta[i].copy(), SYN.data[i].copy())
        f.meta[0] = 5.0 + i * 1e-6  # the sender's clock: 1 µs per frame
        hub.ingest("burst", "test", f, clock.t)
    p = hub.performers["burst"]
    assert p.pipeline is not None and MIN_FPS <= p.fps <= MAX_FPS  # type: ignore[operator]
    assert p.pipeline.lookahead <= MAX_FPS * p.chain.total_lookahead_ms() / 1000 + 1  # at most at the top rate
    assert time.perf_counter() - t0 < 5.0


def test_rate_estimate_ignores_a_startup_burst_and_nonsense() -> None:
    burst = [0.0] * 6 + list(np.arange(1, 10) / 120.0)  # six frames queued up, then the real stream
    assert estimate_fps(burst) == 120.0
    assert estimate_fps([0.0, 1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 6e-6, 7e-6]) is None  # no usable interval
    assert estimate_fps([math.nan] * 8) is None
    assert estimate_fps([0.0, math.nan, 1 / 60, 2 / 60, math.inf, 3 / 60, 4 / 60]) == 60.0
    assert estimate_fps(list(np.arange(8) * 10.0)) == MIN_FPS  # one frame every 10 s: clamped, a size


def test_increment_taps_satisfy_their_defining_identity() -> None:
    """sum_m g[m] (x(t+m) − x(t)) = sum_k b[k] w(t+k) for any x (checked on random signals), now linear."""
    rng = np.random.default_rng(3)
    for k, past in ((7, 3), (31, 30), (31, 0), (2001, 1000)):
        g = rng.normal(size=k)
        b = increment_taps(g, past)
        x = rng.normal(size=k)
        lhs = float(np.sum(g * (x - x[past])))
        rhs = float(np.sum(b * np.diff(x)))
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9)
    t0 = time.perf_counter()
    increment_taps(rng.normal(size=200_001), 100_000)
    assert time.perf_counter() - t0 < 2.0  # was quadratic: minutes for this size


# -- #3, #13: NaN among a new performer's first frames --------------------------------------------------------
def test_a_nan_time_among_the_first_frames_drops_that_frame_alone() -> None:
    clock = Clock()
    hub = Hub(load_config(preset="neutral", sets=["chain=[]"]), clock)
    for i in range(12):
        f = Frame(SYN.layout, SYN.meta[i].copy(), SYN.data[i].copy())
        f.meta[0] = 1.0 + i / 60
        if i in (2, 5):
            f.meta[0] = math.nan
        if i == 6:
            f.data[5] = math.nan
        hub.ingest("n", "test", f, clock.t)
        clock.t += 1 / 60
    p = hub.performers["n"]
    assert p.counters.dropped == 3 and p.counters.frames_out == 9 and p.fps == 60.0


def test_assembler_ignores_a_t_that_is_no_clock_and_times_the_frame_by_arrival() -> None:
    asm, dec = FrameAssembler(), VmcDecoder()
    out = []
    for i, t in enumerate([0.0, 1 / 60, math.nan, math.inf, 1e9, 5 / 60]):
        dg = osc.encode_bundle([osc.encode_message(TIME, [t]), _bone("Hips", i), osc.encode_message(BLEND_APPLY)])
        out += asm.feed(dec.decode(dg), 10.0 + i / 60)
    assert len(out) == 6 and asm.bad_time == 3 and asm.late == 0
    assert all(math.isfinite(a.frame.time) for a in out)


# -- #8: ordering state has an epoch ----------------------------------------------------------------------
def _bone(name: str, i: int, q: tuple[float, ...] | None = None) -> bytes:
    q = q or (0.0, math.sin(i / 40), 0.0, math.cos(i / 40))
    return osc.encode_message(BONE, [name, 0.0, 1.0, 0.0, *q])


def _frames(asm: FrameAssembler, dec: VmcDecoder, ts: list[float], arrival0: float, extra=()) -> list:  # type: ignore[no-untyped-def]
    out = []
    for i, t in enumerate(ts):
        msgs = [osc.encode_message(TIME, [t]), _bone("Hips", i), *extra, osc.encode_message(BLEND_APPLY)]
        out += asm.feed(dec.decode(osc.encode_bundle(msgs)), arrival0 + i / 60)
    return out


def test_a_vmc_sender_that_restarts_its_clock_starts_a_new_epoch() -> None:
    """Its T starting again from 0 made every later frame 'late': 0 of 120 relayed, nothing counted."""
    asm, dec = FrameAssembler(), VmcDecoder()
    first = _frames(asm, dec, [i / 60 for i in range(300)], 0.0)
    again = _frames(asm, dec, [i / 60 for i in range(120)], 5.0)
    assert len(first) == 300 and len(again) == 120 and asm.late == 0
    assert [a.restart for a in again].count(True) == 1 and again[0].restart


def test_one_frame_from_the_future_does_not_end_the_stream() -> None:
    asm, dec = FrameAssembler(), VmcDecoder()
    ts = [i / 60 for i in range(60)] + [5000.0] + [1 + i / 60 for i in range(60)]
    out = _frames(asm, dec, ts, 0.0)
    assert len(out) == 121  # the stray frame and every frame after it; one restart back to the real clock
    assert sum(a.restart for a in out) == 1


def test_order_tells_late_from_restart_and_a_gap_is_a_new_epoch() -> None:
    o = Order(back=120, gap_s=1.0)
    assert [o.check(s, 0.01 * s).value for s in (0, 1, 2, 1, 2, 3)] == ["ok", "ok", "ok", "late", "late", "ok"]
    assert o.check(2**32 - 1, 0.1) is Verdict.OK  # a hostile seq moves the order once ...
    assert o.check(4, 0.11) is Verdict.RESTART  # ... and the real stream takes it back at once
    assert o.check(5, 0.12) is Verdict.OK
    assert o.check(3, 5.0) is Verdict.RESTART  # after a silence longer than gap_s: anything starts over


def test_restart_resets_the_performer_and_is_counted() -> None:
    clock = Clock()
    hub = Hub(load_config(preset="cartoony"), clock)
    sink = Collect()
    hub.sinks.append(sink)
    _feed(hub, clock, "r", SYN, 0, 100)
    p = hub.performers["r"]
    out_before = p.counters.frames_out
    _feed(hub, clock, "r", SYN, 100, 1, restart=True)
    assert p.counters.restarts == 1 and p.state is State.WARMING and p.pipeline is None
    assert p.counters.frames_out == 100  # the old epoch's look-ahead drained out ...
    assert len(sink.got["r"]) < 100  # ... paced: not all of it at once
    _feed(hub, clock, "r", SYN, 101, 60)
    assert p.state is State.STREAMING and p.counters.frames_out > out_before


# -- #11: a bad value never stays in the latest-state table -------------------------------------------------
def test_a_nan_jaw_drops_its_frame_and_leaves_the_table() -> None:
    asm, dec = FrameAssembler(), VmcDecoder()
    good = _frames(asm, dec, [0.0, 1 / 60], 0.0, extra=[_bone("Jaw", 0)])
    nan_jaw = osc.encode_message(BONE, ["Jaw", 0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 1.0])
    bad = asm.feed(dec.decode(osc.encode_bundle([osc.encode_message(TIME, [2 / 60]), _bone("Hips", 2), nan_jaw,
                                                 osc.encode_message(BLEND_APPLY)])), 2 / 60)
    zero_q = osc.encode_message(BONE, ["Jaw", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    bad += asm.feed(dec.decode(osc.encode_bundle([osc.encode_message(TIME, [3 / 60]), _bone("Hips", 3), zero_q,
                                                  osc.encode_message(BLEND_APPLY)])), 3 / 60)
    after = [a for t in range(4, 10) for a in asm.feed(dec.decode(osc.encode_bundle(
        [osc.encode_message(TIME, [t / 60]), _bone("Hips", t), osc.encode_message(BLEND_APPLY)])), t / 60)]
    assert len(good) == 2 and len(bad) == 2 and asm.invalid == 2
    assert not all(np.isfinite(bad[0].frame.data))  # the bad frame goes on as it came (the pipeline drops it)
    for a in after:  # every later frame is a pose, and Jaw is no longer claimed as sent
        assert np.isfinite(a.frame.data).all() and np.allclose(np.linalg.norm(a.frame.rot, axis=1), 1.0)
        assert not a.sent[8]  # Jaw


def test_blend_shape_names_are_bounded() -> None:
    """1,000 ever-new names cost 246 MiB and 43 datagrams a frame, for good."""
    asm, dec = FrameAssembler(max_curves=16), VmcDecoder()
    for i in range(200):
        blends = [osc.encode_message(BLEND_VAL, [f"shape{i}-{k}", 0.5]) for k in range(5)]
        msgs = [osc.encode_message(TIME, [i / 60]), _bone("Hips", i), *blends, osc.encode_message(BLEND_APPLY)]
        asm.feed(dec.decode(osc.encode_bundle(msgs)), i / 60)
    assert len(asm.curve_names) == 16 and asm.dropped_curves == 200 * 5 - 16
    # a restart of the sender forgets the names it no longer sends
    msgs = [osc.encode_message(TIME, [0.0]), _bone("Hips", 0), osc.encode_message(BLEND_VAL, ["Joy", 1.0]),
            osc.encode_message(BLEND_APPLY)]
    (a,) = asm.feed(dec.decode(osc.encode_bundle(msgs)), 100.0)
    assert a.restart and asm.curve_names == ["Joy"] and a.frame.layout.skeleton.curve_names == ("Joy",)


# -- #5: one validator, all or nothing ---------------------------------------------------------------------
def _streaming_hub(preset: str = "cartoony", pids: tuple[str, ...] = ("a", "b")) -> tuple[Hub, Clock]:
    clock = Clock()
    hub = Hub(load_config(preset=preset), clock)
    for i in range(40):
        clock.t += 1 / 60
        for pid in pids:
            hub.ingest(pid, "test", SYN.frame(i), clock.t, fps=60.0)
    return hub, clock


def test_unknown_region_over_control_is_rejected_whole_and_nothing_changes() -> None:
    hub, clock = _streaming_hub()
    ctl = Controller(hub)
    before = {pid: hub.performers[pid].current_params() for pid in ("a", "b")}
    r = ctl.handle("ws", "t", {"op": "set", "params": {"exaggerate": {"amount": 2.0},
                                                       "cartoon": {"joints": {"@tail": 0.0}}}})
    assert not r["ok"] and "@tail" in r["error"] and "@arms" in r["error"]
    assert {pid: hub.performers[pid].current_params() for pid in ("a", "b")} == before
    pipe = hub.performers["a"].pipeline
    assert pipe is not None and pipe.filter("exaggerate").ramps["amount"].target == before["a"]["exaggerate"]["amount"]
    # the next frames (and a rebuild) run as before: the service did not exit
    for i in range(40, 60):
        clock.t += 1 / 60
        assert hub.ingest("a", "test", SYN.frame(i), clock.t, fps=60.0) == 1


def test_pending_changes_for_a_performer_not_here_yet_are_validated_now() -> None:
    hub, clock = _streaming_hub()
    with pytest.raises(ConfigError, match="@tail"):
        hub.set_pending("later", {"cartoon": {"joints": {"@tail": 0.0}}})
    assert "later" not in hub.pending
    hub.set_pending("later", {"exaggerate": {"amount": 1.7}})
    for i in range(20):
        clock.t += 1 / 60
        hub.ingest("later", "test", SYN.frame(i), clock.t, fps=60.0)
    assert hub.performers["later"].current_params()["exaggerate"]["amount"] == 1.7


def test_retime_while_stale_is_refused_when_the_chain_reserves_no_lookahead() -> None:
    """Accepted while stale, then it crashed the performer's next frame."""
    hub, clock = _streaming_hub()
    clock.t += 2.0
    hub.tick()
    assert hub.performers["a"].state is State.STALE
    r = Controller(hub).handle("ws", "t", {"op": "set", "performer": "a", "params": {"timing": {"mode": "retime"}}})
    assert not r["ok"] and "retime" in r["error"]
    for i in range(40, 80):  # input again: rebuilt and streaming, no exception
        clock.t += 1 / 60
        hub.ingest("a", "test", SYN.frame(i), clock.t, fps=60.0)
    assert hub.performers["a"].state is State.STREAMING and hub.faults.total == 0


def test_fifty_thousand_patterns_are_refused_at_once() -> None:
    hub, _ = _streaming_hub()
    table = {f"Bone{i}*": 0.5 for i in range(50_000)}
    t0 = time.perf_counter()
    r = Controller(hub).handle("ws", "t", {"op": "set", "params": {"exaggerate": {"joints": table}}})
    assert not r["ok"] and "at most 64" in r["error"] and time.perf_counter() - t0 < 0.5
    from stream_filter.filters.weights import _glob, resolve

    for i in range(2000):  # ever-new (valid) patterns: the compiled-pattern cache stays small
        resolve(("Hips", "Spine"), {f"X{i}*": 0.5})
    assert _glob.cache_info().currsize <= 256


# -- #12: performers that never sent a frame age too ----------------------------------------------------------
def test_a_performer_announced_but_never_fed_goes_stale_and_gone() -> None:
    clock = Clock()
    hub = Hub(load_config(preset="neutral", sets=["service.stale_ms=500", "service.gone_ms=2000"]), clock)
    for i in range(300):
        hub.performer(f"hello-only-{i}", "ws", 60.0, clock.t)
    clock.t += 0.6
    hub.tick()
    assert all(p.state is State.STALE for p in hub.performers.values())
    clock.t += 2.0
    hub.tick()
    assert hub.performers == {}


# -- #22: a drained look-ahead is paced at the stream's rate --------------------------------------------------
def test_the_drained_lookahead_goes_out_at_the_stream_rate() -> None:
    clock = Clock()
    hub = Hub(load_config(preset="cartoony", sets=["service.stale_ms=500"]), clock)
    sink = Collect()
    sink.clock = clock
    hub.sinks.append(sink)
    _feed(hub, clock, "p", SYN, 0, 120)
    live = len(sink.got["p"])
    clock.t += 0.6
    for _ in range(400):  # the service's 5 ms tick
        hub.tick()
        clock.t += 0.005
    times = sink.times["p"][live:]
    assert len(times) == round(hub.performers["p"].chain.total_lookahead_ms() * 60 / 1000)  # its look-ahead
    assert times[-1] - times[0] == pytest.approx(17 / 60, abs=0.006)
    assert [s for s, _ in sink.got["p"]] == list(range(120))  # every frame, in order, once


# -- fault boundaries: a sink's exception stays with the sink ---------------------------------------------------
def test_a_failing_sink_is_counted_reset_and_isolated() -> None:
    clock = Clock()
    hub = Hub(load_config(preset="neutral", sets=["chain=[]"]), clock)
    bad, good = Collect(fail_for="victim"), Collect()
    hub.sinks += [bad, good]
    for i in range(30):
        clock.t += 1 / 60
        for pid in ("victim", "bystander"):
            assert hub.ingest(pid, "test", SYN.frame(i), clock.t, fps=60.0) == 1
    assert hub.faults.counts == {"sink:collect": 30} and bad.resets == ["victim"] * 30
    assert len(good.got["victim"]) == len(good.got["bystander"]) == len(bad.got["bystander"]) == 30
    got = np.stack([f.data for _, f in good.got["bystander"]])
    assert np.array_equal(got, SYN.data[:30])  # bit-exact, untouched by the other performer's trouble


def test_a_pipeline_that_raises_resets_its_performer_only(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = Clock()
    hub = Hub(load_config(preset="neutral", sets=["chain=[]"]), clock)
    sink = Collect()
    hub.sinks.append(sink)
    _feed(hub, clock, "a", SYN, 0, 10, fps=60.0)
    _feed(hub, clock, "b", SYN, 0, 10, fps=60.0)
    pa = hub.performers["a"].pipeline
    assert pa is not None

    def boom(*_: object) -> None:
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(pa, "push_block", boom)
    for i in range(10, 20):
        clock.t += 1 / 60
        hub.ingest("a", "test", SYN.frame(i), clock.t, fps=60.0)
        hub.ingest("b", "test", SYN.frame(i), clock.t, fps=60.0)
    assert hub.faults.counts == {"performer": 1}  # once: the reset performer got a fresh pipeline
    assert len(sink.got["b"]) == 20 and len(sink.got["a"]) == 19
