"""What leaves a chain is a pose (issue 16): the end guard of ``Pipeline.end`` and ``Pipeline.end_rows``, the
``nonfinite`` counter it feeds, a property over random (and degenerate) skeletons and presets, and the
issue's reproduction end to end — a rotation-only VMC sender through ``cartoony`` over real loopback UDP."""

from __future__ import annotations

import asyncio
import logging
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
from conftest import PRESETS, clip
from helpers import chain, chain_skeleton, rotation_only
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from netutil import UdpReceiver, eventually, running_service
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import SimpleUDPClient
from rigs import blender_rig

from protocols.vmc.codec import BLEND_APPLY, BONE, TIME, FrameAssembler, VmcDecoder
from stream_filter import quat as Q
from stream_filter.app.telemetry import Telemetry
from stream_filter.config import load_config
from stream_filter.filters import FILTERS, Filter
from stream_filter.filters.base import FilterContext
from stream_filter.hub import Hub
from stream_filter.humanoid import HUMAN_BONES, humanoid_skeleton
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock, Layout, Skeleton
from stream_filter.synthetic import SyntheticPerformer

F64 = np.ndarray

#: (frame % SPOIL_EVERY == SPOIL_AT) frames get spoiled
SPOIL_EVERY, SPOIL_AT = 7, 3


class Spoil(Filter):
    """Stands in for ``overlap`` (its parameters, no look-ahead): turns joint 1 by 10° on every frame (a
    filter's honest work, which must survive), and on every seventh frame writes what is not a pose —
    joint 2's rotation NaN, joint 4's twice its length, joint 5's position infinite (where the layout has
    positions), the root translation NaN and the first blend shape NaN."""

    name = "overlap"
    PARAMS = FILTERS["overlap"].PARAMS
    TURN = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(10.0))

    def __init__(self, ctx: FilterContext, params: Mapping[str, Any]) -> None:
        super().__init__(ctx, params)
        self.spoiled = 0  # frames spoiled

    def process(self, data: F64, start: int, n: int) -> F64:
        lay = self.ctx.layout
        out = data.copy()
        rot = lay.rot_view(out)
        rot[:, 1] = Q.mul(rot[:, 1], self.TURN)
        out[:, lay.rot] = rot.reshape(n, -1)
        for i in range(n):
            if (start + i) % SPOIL_EVERY != SPOIL_AT:
                continue
            self.spoiled += 1
            r = lay.rot_view(out[i : i + 1])[0]
            r[2] = np.nan
            r[4] *= 2.0
            out[i, lay.rot] = r.ravel()
            pos = lay.pos_view(out[i : i + 1])
            if pos is not None:
                pos[0, 5] = np.inf
                out[i, lay.pos] = pos.ravel()  # type: ignore[index]
            out[i, 0] = np.nan
            if lay.n_curves:
                out[i, lay.curves.start] = np.nan
        return out


def _registry() -> dict[str, type[Filter]]:
    return {**FILTERS, "overlap": Spoil}


def _expected(frames: FrameBlock) -> FrameBlock:
    """The neutral chain with :class:`Spoil` as the guard must leave it: joint 1 turned on every frame;
    on a spoiled frame joints 0 (the root translation is its), 2, 4 and 5 and the first curve are the
    input's exactly — so they are on every frame."""
    lay = frames.layout
    want = frames.data.copy()
    rot = lay.rot_view(want)
    rot[:, 1] = Q.mul(rot[:, 1], Spoil.TURN)
    want[:, lay.rot] = rot.reshape(len(want), -1)
    return FrameBlock(lay, frames.meta, want)


def _units_per_spoiled_frame(lay: Layout) -> int:
    return 3 + (1 if lay.pos is not None else 0) + (1 if lay.n_curves else 0)  # joints 0, 2, 4 (5) (curve)


def _spoilable() -> FrameBlock:
    perf = SyntheticPerformer(60.0, has_positions=True, with_curves=True)
    return perf.frames(0, 200)


def _same_pose(got: FrameBlock, want: FrameBlock) -> bool:
    """Equal but for the sign of each quaternion (the pipeline puts rotations back in the sender's
    hemisphere, a sign per joint) and float rounding of the one turned joint."""
    lay = got.layout
    g, w = lay.rot_view(got.data), lay.rot_view(want.data)
    sign = np.where(np.vecdot(g, w) < 0, -1.0, 1.0)[..., None]
    rest = np.ones(lay.width, dtype=bool)
    rest[lay.rot] = False
    return bool(np.allclose(g, w * sign, atol=1e-12) and np.array_equal(got.data[:, rest], want.data[:, rest]))


# -- the guard --------------------------------------------------------------------------------------------------
def test_a_joint_that_is_not_a_pose_leaves_as_the_input_counted_and_said_once(caplog: pytest.LogCaptureFixture
                                                                               ) -> None:
    frames = _spoilable()
    pipe = Pipeline(frames.layout.skeleton, chain(), 60.0, performer="p", registry=_registry())
    assert pipe.lookahead > 0  # the held raw rows and the output rows are of the same frames
    with caplog.at_level(logging.WARNING, logger="stream_filter"):
        outs = [pipe.push_block(frames[i : i + 1]) for i in range(150)]
        outs += [pipe.push_block(frames[150:]), pipe.flush()]
    out = FrameBlock.concat(frames.layout, outs)
    assert len(out) == len(frames)
    spoiled = pipe.filter("overlap").spoiled  # type: ignore[attr-defined]
    assert spoiled == len(range(SPOIL_AT, len(frames), SPOIL_EVERY))
    assert np.isfinite(out.data).all()
    assert _same_pose(out, _expected(frames))
    assert pipe.nonfinite == spoiled * _units_per_spoiled_frame(frames.layout)
    lines = [r.getMessage() for r in caplog.records if "not a pose" in r.getMessage()]
    assert len(lines) == 1 and "performer p" in lines[0], lines
    for name in ("Hips", "Chest", "Neck", "Head", "Blink"):  # joints 0, 2, 4, 5 and the curve
        assert name in lines[0]


def test_bypass_and_clean_chains_are_left_alone() -> None:
    """The guard never touches a chain that gives poses (the neutral chain is the input bit for bit) nor
    what bypass sends (the input)."""
    frames = _spoilable()
    pipe = Pipeline(frames.layout.skeleton, chain(), 60.0)
    out = FrameBlock.concat(frames.layout, [pipe.push_block(frames), pipe.flush()])
    assert np.array_equal(out.data, frames.data) and pipe.nonfinite == 0
    spoilt = Pipeline(frames.layout.skeleton, chain(), 60.0, registry=_registry())
    spoilt.bypass = True
    out = FrameBlock.concat(frames.layout, [spoilt.push_block(frames), spoilt.flush()])
    assert np.array_equal(out.data, frames.data) and spoilt.nonfinite == 0


class _Clock:
    t = 50.0

    def __call__(self) -> float:
        return self.t


def test_the_performer_counts_it_and_prometheus_shows_it(monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setitem(FILTERS, "overlap", Spoil)
    frames = _spoilable()
    clock = _Clock()
    hub = Hub(load_config(preset="neutral"), clock)
    with caplog.at_level(logging.WARNING, logger="stream_filter"):
        for i in range(120):
            clock.t += 1 / 60
            for pid in ("a", "b"):
                hub.ingest(pid, "test", frames.frame(i), clock.t, fps=60.0)
        a = hub.performers["a"]
        assert a.pipeline is not None
        first = a.pipeline.nonfinite
        # a rebuild (a new layout): a new pipeline, the same performer: counted on, not said again
        hub.ingest("a", "test", frames.frame(120), clock.t + 1 / 60, new_layout=True)
        for i in range(121, 200):
            clock.t += 1 / 60
            hub.ingest("a", "test", frames.frame(i), clock.t)
    per_frame = _units_per_spoiled_frame(frames.layout)
    assert first > 0 and first % per_frame == 0
    assert a.counters.nonfinite > first and a.counters.nonfinite % per_frame == 0
    assert a.describe()["nonfinite"] == a.counters.nonfinite
    lines = [r.getMessage() for r in caplog.records if "not a pose" in r.getMessage()]
    assert sum("performer a" in m for m in lines) == 1 and sum("performer b" in m for m in lines) == 1, lines
    assert hub.faults.total == 0
    text = Telemetry({}, hub.performers.values, lambda: 1.0).exposition().decode()
    for pid, p in hub.performers.items():
        m = re.search(rf'^stream_filter_nonfinite_total\{{performer="{pid}"\}} (\S+)$', text, re.M)
        assert m and float(m.group(1)) == p.counters.nonfinite > 0, pid


# -- the property ---------------------------------------------------------------------------------------------
def _random_tree(rng: np.random.Generator, n: int, scale: float) -> Skeleton:
    """A random tree of ``n`` joints named from the humanoid's bones (so the mapper finds some roles)."""
    parents = (-1, *(int(rng.integers(0, i)) for i in range(1, n)))
    names = tuple(str(x) for x in rng.choice(np.array(HUMAN_BONES), size=n, replace=False))
    offsets = rng.normal(size=(n, 3)) * scale
    offsets[0] = 0.0
    return Skeleton(names, parents, offsets, (), bool(rng.integers(0, 2)), 1.0, 1, "unity")


def _body(spec: dict[str, Any]) -> FrameBlock:
    """Frames of a skeleton made from ``spec`` (plain data, so that hypothesis can shrink and print it):
    a base rig, bones of zero length in its rest offsets and, where it carries positions, in its frames,
    and a random motion."""
    rng = np.random.default_rng(spec["seed"])
    kind = spec["kind"]
    if kind == "humanoid":
        sk = humanoid_skeleton(("Blink",) if spec["curves"] else (), spec["positions"])
    elif kind == "cmu":
        sk = clip("cmu_07_01_walk.bvh").skeleton
    elif kind == "blender":
        sk = blender_rig(clip("cmu_07_01_walk.bvh")).skeleton
    elif kind == "chain":
        sk = chain_skeleton(int(rng.integers(2, 8)))
    else:
        sk = _random_tree(rng, int(rng.integers(2, 30)), float(spec["scale"]))
    offsets = np.array(sk.offsets) * spec["scale"]
    zero = rng.random(sk.n_joints) < spec["zero_offsets"]
    offsets[zero] = 0.0
    sk = Skeleton(sk.names, sk.parents, offsets, sk.curve_names, sk.has_positions, sk.unit_m, sk.up_axis,
                  sk.convention)
    lay = Layout(sk)
    n = spec["frames"]
    base = Q.normalize(rng.normal(size=(1, sk.n_joints, 4)))
    base = Q.slerp(np.broadcast_to(Q.IDENTITY, base.shape), base, spec["pose"])
    wobble = rng.normal(size=(n, sk.n_joints, 3)).cumsum(axis=0) * spec["speed"]
    rot = Q.mul(np.broadcast_to(base, (n, sk.n_joints, 4)), Q.exp(wobble))
    root = rng.normal(size=(n, 3)).cumsum(axis=0) * spec["root"] * spec["scale"]
    pos = None
    if sk.has_positions:
        pos = np.broadcast_to(offsets, (n, sk.n_joints, 3)).copy()
        pos[:, rng.random(sk.n_joints) < spec["zero_positions"]] = 0.0
    curves = rng.random((n, lay.n_curves)) if lay.n_curves else None
    return FrameBlock.from_arrays(lay, np.arange(n) / 60.0, root, rot, pos, curves)


SPECS = st.fixed_dictionaries({
    "kind": st.sampled_from(["humanoid", "cmu", "blender", "chain", "tree"]),
    "seed": st.integers(0, 2**16),
    "positions": st.booleans(),
    "curves": st.booleans(),
    "scale": st.sampled_from([1e-6, 1e-3, 0.1, 1.0, 10.0]),
    "zero_offsets": st.sampled_from([0.0, 0.0, 0.2, 0.6, 1.0]),
    "zero_positions": st.sampled_from([0.0, 0.3, 1.0, 1.0]),
    "frames": st.integers(8, 60),
    "pose": st.floats(0.0, 1.0),
    "speed": st.sampled_from([0.0, 0.01, 0.1, 0.5]),
    "root": st.sampled_from([0.0, 0.01]),
})
VMC_ROTATION_ONLY = {"kind": "humanoid", "seed": 1, "positions": True, "curves": False, "scale": 1.0,
                     "zero_offsets": 0.0, "zero_positions": 1.0, "frames": 40, "pose": 0.2, "speed": 0.05, "root": 0.0}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=SPECS, preset=st.sampled_from(PRESETS), safety=st.booleans(), chunk=st.sampled_from([1, 5, 64]),
       amount=st.floats(0.0, 5.0))
@example(spec=VMC_ROTATION_ONLY, preset="cartoony", safety=True, chunk=1, amount=1.0)
def test_every_output_of_any_skeleton_and_preset_is_a_pose(spec: dict[str, Any], preset: str, safety: bool,
                                                           chunk: int, amount: float) -> None:
    frames = _body(spec)
    sets = ["safety.enabled=true"] if safety else []
    cfg = chain(*sets, preset=preset)
    pipe = Pipeline(frames.layout.skeleton, cfg, 60.0, performer="prop")
    pipe.update({"exaggerate": {"amount": amount}})  # ramping for the first frames
    outs = [pipe.push_block(frames[a : a + chunk]) for a in range(0, len(frames), chunk)]
    out = FrameBlock.concat(frames.layout, [*outs, pipe.flush()])
    assert len(out) == len(frames)
    assert np.isfinite(out.data).all() and np.isfinite(out.meta).all()
    norms = np.vecdot(out.rot, out.rot)
    assert norms.min() >= 0.9025 and norms.max() <= 1.1025  # |q| in [0.95, 1.05], what ingest takes


# -- the reproduction, end to end ---------------------------------------------------------------------
def _bundle(frames: FrameBlock, i: int) -> bytes:
    """One frame as a rotation-only sender sends it: every bone at position (0, 0, 0), float32 (python-osc's
    own encoder, not ours)."""
    b = OscBundleBuilder(IMMEDIATELY)
    t = OscMessageBuilder(TIME)
    t.add_arg(float(i) / 60.0)
    b.add_content(t.build())  # type: ignore[arg-type]
    rot = frames.rot[i]
    for j, name in enumerate(frames.layout.skeleton.names):
        m = OscMessageBuilder(BONE)
        m.add_arg(name)
        for v in (0.0, 0.0, 0.0, *rot[j]):
            m.add_arg(float(v), "f")
        b.add_content(m.build())  # type: ignore[arg-type]
    b.add_content(OscMessageBuilder(BLEND_APPLY).build())  # type: ignore[arg-type]
    return b.build().dgram


@pytest.mark.timeout(60)
async def test_a_rotation_only_vmc_sender_through_cartoony_gets_poses_back() -> None:
    frames = rotation_only(150)
    rx = UdpReceiver().start()
    try:
        async with running_service("cartoony", targets=[rx.addr]) as svc:
            host, port = svc.endpoints["vmc_in"][0]
            sender = SimpleUDPClient(host, port)
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            desc: dict[str, Any] = {}
            for i in range(len(frames)):
                sender._sock.sendto(_bundle(frames, i), (host, port))
                await asyncio.sleep(max(0.0, t0 + (i + 1) / 60.0 - loop.time()))
                if i == 100:  # streaming (once drained, the performer has no pipeline to describe)
                    (perf,) = svc.hub.performers.values()
                    desc = perf.describe()

            def decoded() -> list[Any]:
                dec, asm = VmcDecoder(), FrameAssembler()
                got = []
                for d, _ in list(rx.datagrams):
                    got += [a.frame for a in asm.feed(dec.decode(d), 0.0)]
                return got

            await eventually(lambda: len(decoded()) >= len(frames), 15, "every frame back (drained when stale)")
            metrics = svc.telemetry.exposition().decode()
        out = decoded()
        rot = np.stack([f.rot for f in out])
        assert np.isfinite(rot).all(), f"{int((~np.isfinite(rot).all(axis=(1, 2))).sum())} frames not finite"
        assert np.allclose(np.vecdot(rot, rot), 1.0, atol=1e-5)
        assert desc["state"] == "streaming" and desc.get("safety", {}).get("off", {}).keys() == {
            "hinges", "feet", "self_contact"}, desc
        assert re.search(r'^stream_filter_nonfinite_total\{performer="[^"]+"\} 0\.0$', metrics, re.M), \
            "the parts that cannot be measured are off: the end guard had nothing to repair"
    finally:
        rx.close()
