"""The control surface fuzzed against live chains (issue 16): a hypothesis state machine that interleaves
random ``set``/``preset``/``bypass`` commands — valid and invalid, for one performer, for every performer,
for one that is not there — with the frames of two performers (CMU motion at 120 fps, one of them with a
declared rate and one whose rate the performer measures), restarts, layout changes and silences (each of
which drains a pipeline with whatever ramps are in flight), and the issue's own case: a change of a
parameter that ramps, then a drain while the ramp is still moving (``change_then_drain``; without it a
few seconds of this machine found ``Exaggerate._finish``'s ramping root gain only half the time). Nothing
here uses the hub's batching: frames run through each performer's pipeline as they are ingested.

Invariants after every step: no internal error reached a fault boundary (no performer was reset), every
accepted change applies (the performer's parameters and its live pipeline's filters have it; a rejected
one changed nothing), and every frame that left for a sink is a pose, which no chain had to be repaired
into (``nonfinite`` stays 0). Bounded: 25 runs of up to 30 steps (a few seconds of
``make test``); ``HYPOTHESIS_PROFILE=fuzz`` (``make fuzz``) runs 400 of up to 80 steps (minutes)."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import pytest
from conftest import clip
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from stream_filter.config import load_config, preset_names
from stream_filter.control import Controller
from stream_filter.filters import FILTERS
from stream_filter.filters.params import Param
from stream_filter.hub import Hub
from stream_filter.performer import Performer
from stream_filter.pose import Frame, FrameBlock

FPS = 120.0
PIDS = ("a", "b")
TARGETS = st.sampled_from(["a", "b", "*", "ghost"])
_WALK = clip("cmu_07_01_walk.bvh").frames[1:]
# the run's motion on the walk subject's bones: two performers, one layout, different motion
_RUN = clip("cmu_09_01_run.bvh").frames[1:]
MOTION = {"a": _WALK.data, "b": _RUN.data[:, : _WALK.layout.width]}
LAYOUT = _WALK.layout
BAD_VALUES = st.sampled_from([None, "lots", math.nan, math.inf, -1e9, 1e9, [1.0, 2.0], {"x": 1}, True, -1])
JOINT_PATTERNS = st.sampled_from(["@legs", "@arms", "@fingers", "@head", "Left*", "*Hand*", "Hips", "@nowhere", ""])


def _valid(spec: Param) -> st.SearchStrategy[Any]:
    if spec.kind == "float":
        lo = -1e3 if spec.lo is None else spec.lo
        hi = 1e3 if spec.hi is None else spec.hi
        return st.floats(lo, hi) | st.sampled_from([lo, hi])
    if spec.kind == "int":
        return st.integers(int(spec.lo if spec.lo is not None else -100), int(spec.hi if spec.hi is not None else 100))
    if spec.kind == "bool":
        return st.booleans()
    if spec.kind == "choice":
        return st.sampled_from(spec.choices)
    if spec.kind == "weights":
        return st.dictionaries(JOINT_PATTERNS, st.floats(0.0, 1.0) | st.just(1.5), max_size=3)
    return st.just([]) | st.tuples(st.floats(0.0, 5.0), st.floats(5.5, 20.0)).map(list)


#: every parameter that ramps, by filter: the ones whose values are arrays over a call while they move
RAMPED = [(name, spec) for name, cls in FILTERS.items() for spec in cls.PARAMS if spec.name in cls.RAMPED]


@st.composite
def changes(draw: st.DrawFn) -> dict[str, dict[str, Any]]:
    """A change set of one to three parameters: half of them one that ramps, in range; the others any
    parameter of any filter (live or structural; now and then one that does not exist), in range mostly,
    and now and then anything else."""
    out: dict[str, dict[str, Any]] = {}
    for _ in range(draw(st.integers(1, 3))):
        if draw(st.booleans()):  # a parameter that ramps, in range
            fname, spec = draw(st.sampled_from(RAMPED))
            out.setdefault(fname, {})[spec.name] = draw(_valid(spec))
            continue
        fname = draw(st.sampled_from([*FILTERS, *FILTERS, "warp"]))
        cls = FILTERS.get(fname)
        if cls is None:
            out[fname] = {"amount": 1.0}
            continue
        ramped = [q for q in cls.PARAMS if q.name in cls.RAMPED]  # the ones that ramp: mostly those
        spec = draw(st.sampled_from(ramped if ramped and draw(st.integers(0, 3)) else cls.PARAMS))
        key = draw(st.sampled_from([spec.name] * 6 + ["nope"]))
        value = draw(_valid(spec)) if draw(st.integers(0, 4)) else draw(BAD_VALUES)
        out.setdefault(fname, {})[key] = value
    return out


class Pose:
    """A sink that checks every frame it is given is a pose (finite, unit quaternions)."""

    name = "check"

    def __init__(self) -> None:
        self.seen = 0
        self.bad: list[str] = []

    def hello(self, p: Performer) -> None:
        pass

    def frames(self, p: Performer, frames: list[Frame], seqs: list[int]) -> None:
        for f in frames:
            self.seen += 1
            norms = np.vecdot(f.rot, f.rot)
            if not (np.isfinite(f.data).all() and np.abs(norms - 1.0).max() < 1e-6):
                self.bad.append(f"performer {p.pid} at {f.time:.3f}")

    def reset(self, p: Performer) -> None:
        pass

    def gone(self, p: Performer) -> None:
        pass


class ControlMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.t = 100.0
        # a long ramp (1 s, 120 frames): changes are still moving when a pipeline drains or is rebuilt
        self.hub = Hub(load_config(preset="cartoony", sets=["ramp_ms=1000"]), lambda: self.t)
        self.ctl = Controller(self.hub)
        self.sink = Pose()
        self.hub.sinks.append(self.sink)  # type: ignore[arg-type]
        self.at = {pid: 0 for pid in PIDS}

    @initialize()
    def start(self) -> None:
        self._feed(["a", "b"], 12)

    # -- frames ----------------------------------------------------------------------------------------------
    def _frame(self, pid: str) -> Frame:
        i = self.at[pid] % len(MOTION[pid])
        self.at[pid] += 1
        return FrameBlock(LAYOUT, np.array([[self.t]]), MOTION[pid][i : i + 1].copy()).frame(0)

    def _feed(self, pids: list[str], n: int, **kw: Any) -> None:
        for _ in range(n):
            self.t += 1.0 / FPS
            for pid in pids:
                # "a" declares its rate; "b" is measured (its first frames are held, then pushed as a block)
                self.hub.ingest(pid, "fuzz", self._frame(pid), self.t, fps=FPS if pid == "a" else None, **kw)
                kw = {}

    @rule(who=st.sampled_from([["a"], ["b"], ["a", "b"]]), n=st.integers(1, 8))
    def frames(self, who: list[str], n: int) -> None:
        self._feed(who, n)

    @rule(pid=st.sampled_from(PIDS), restart=st.booleans())
    def new_epoch(self, pid: str, restart: bool) -> None:
        """The sender restarted, or its frame layout changed: the pipeline drains (ramps in flight)."""
        self._feed([pid], 1, **({"restart": True} if restart else {"new_layout": True}))

    @rule(seconds=st.sampled_from([0.3, 1.5, 12.0]))
    def silence(self, seconds: float) -> None:
        """Nothing arrives: stale (the pipeline drains), then gone."""
        self.t += seconds
        self.hub.tick()

    # -- commands --------------------------------------------------------------------------------------------
    def _command(self, msg: dict[str, Any]) -> dict[str, Any]:
        before = {pid: p.current_params() for pid, p in self.hub.performers.items()}
        reply = self.ctl.handle("ws", "fuzz", msg)
        assert set(reply) in ({"ok", "result"}, {"ok", "error"}), reply
        if not reply["ok"]:
            assert isinstance(reply["error"], str) and reply["error"]
            after = {pid: p.current_params() for pid, p in self.hub.performers.items()}
            assert after == before, f"a rejected command changed something: {msg} -> {reply}"
        return reply

    @rule(who=TARGETS, params=changes())
    def set(self, who: str, params: dict[str, dict[str, Any]]) -> None:
        self._set(who, params)

    @rule(pid=st.sampled_from(PIDS), change=st.sampled_from(RAMPED).flatmap(
        lambda fs: st.tuples(st.just(fs[0]), st.just(fs[1].name), _valid(fs[1]))),
          n=st.integers(0, 12), drain=st.sampled_from(["restart", "new_layout", "stale"]))
    def change_then_drain(self, pid: str, change: tuple[str, str, Any], n: int, drain: str) -> None:
        """The issue's case: a parameter that ramps is changed, and the pipeline drains (its look-ahead
        flushed as one block) while the ramp is still in flight (``ramp_ms`` is 120 frames here)."""
        fname, key, value = change
        self._set(pid, {fname: {key: value}})
        self._feed([pid], n)
        if drain == "stale":
            self.silence(1.5)
        else:
            self._feed([pid], 1, **{drain: True})

    def _set(self, who: str, params: dict[str, dict[str, Any]]) -> None:
        reply = self._command({"op": "set", "performer": who, "params": params})
        if not reply["ok"]:
            return
        applied = reply["result"]["applied"]
        pids = reply["result"]["performers"]
        assert who == "*" or pids == [who]
        for pid in pids:
            p = self.hub.performers[pid]
            now = p.current_params()
            for fname, kv in applied.items():
                for key, value in kv.items():
                    assert now[fname][key] == value, (pid, fname, key)
                    if p.pipeline is not None:  # the live pipeline has it now (numbers ramp towards it)
                        flt = p.pipeline.filter(fname)
                        assert flt.params[key] == value, (pid, fname, key)
                        if key in flt.ramps:
                            assert np.array_equal(flt.ramps[key].target, value), (pid, fname, key)
        if who == "*":
            glob = self.hub.global_live.current()
            assert all(glob[f][k] == v for f, kv in applied.items() for k, v in kv.items())

    @rule(who=TARGETS, name=st.sampled_from([*preset_names(), "wobbly", "", "../neutral"]))
    def preset(self, who: str, name: str) -> None:
        known = who == "*" or who in self.hub.performers
        reply = self._command({"op": "preset", "performer": who, "name": name})
        assert reply["ok"] is (known and name in preset_names()), reply
        if not reply["ok"]:
            return
        chain = load_config(preset=name).chain
        for pid in reply["result"]["performers"]:
            p = self.hub.performers[pid]
            assert p.preset == name and p.chain == chain
            assert p.current_params() == {k: dict(v) for k, v in chain.filters.items()}
            if p.pipeline is not None:  # not rebuilt: the live values ramp to the preset's
                for fname in chain.order:
                    flt = p.pipeline.filter(fname)
                    for spec in FILTERS[fname].PARAMS:
                        if spec.live and not spec.offline_only:
                            assert flt.params[spec.name] == chain.filters[fname][spec.name], (pid, fname, spec.name)

    @rule(who=TARGETS, on=st.booleans())
    def bypass(self, who: str, on: bool) -> None:
        known = who == "*" or who in self.hub.performers
        reply = self._command({"op": "bypass", "performer": who, "on": on})
        assert reply["ok"] is known, reply
        if not known:
            return
        for pid in self.hub.performers if who == "*" else [who]:
            p = self.hub.performers[pid]
            assert p.bypass is on and (p.pipeline is None or p.pipeline.bypass is on)

    @precondition(lambda self: bool(self.hub.performers))
    @rule(op=st.sampled_from(["list", "describe", "recalibrate"]))
    def ask(self, op: str) -> None:
        reply = self._command({"op": op})
        assert reply["ok"], reply

    # -- invariants ------------------------------------------------------------------------------------------
    @invariant()
    def no_internal_error(self) -> None:
        assert self.hub.faults.total == 0, self.hub.faults.stats()

    @invariant()
    def every_output_is_a_pose(self) -> None:
        assert not self.sink.bad, self.sink.bad[:5]
        assert all(p.counters.nonfinite == 0 for p in self.hub.performers.values())


FUZZ = os.environ.get("HYPOTHESIS_PROFILE") == "fuzz"
pytestmark = pytest.mark.timeout(1800 if FUZZ else 300)  # the long run outlasts pytest's default per test
ControlMachine.TestCase.settings = settings(
    max_examples=400 if FUZZ else 25, stateful_step_count=80 if FUZZ else 30, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
test_control_surface_against_live_chains = ControlMachine.TestCase
