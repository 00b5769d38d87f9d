"""Chain cost: per-frame cost of the ``cartoony`` and ``neutral`` chains (31-joint CMU and 55-joint humanoid
skeletons), each as a ratio to python-osc's parse of one 55-bone VMC frame measured in the same run (so
that the machine's speed cancels out; issue 17's goals, stated at the issue's 560 us parse: cartoony
<= 30 us at 31 joints and <= 45 us at 55, neutral <= 5 us), against the per-joint Python loop of the same
chain, and offline ``apply`` of the 25-second take."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from stream_filter import quat as Q
from stream_filter.config import load_config
from stream_filter.offline.apply import apply_clip
from stream_filter.offline.bvh import read_bvh, write_bvh
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock, Layout, Skeleton
from stream_filter.synthetic import SyntheticPerformer

from .baseline import loop_filters
from .codec import NAMES, best_us, vmc_frame
from .harness import Context, Row, median_us, suite, temp_path

LONG_CLIP = "cmu_13_26_direct_traffic_wave.bvh"
#: the cartoony chain as it was before issue 10 (exaggeration about the rest pose, no safety pass), over the
#: neutral preset: the baseline of the safety pass's cost goal, and what the per-joint loops implement (the
#: root at weight 0, where the loops leave it)
PREVIOUS_CARTOONY = [
    "exaggerate.amount=1.3", "exaggerate.base='rest'", "exaggerate.max_angle_deg=170",
    "exaggerate.joints={'@legs'=0.5,'@root'=0}", "slow_in_out.amount=0.6", "slow_in_out.max_segment_ms=200",
    "cartoon.strength=0.8", "cartoon.sigma_ms=40", "cartoon.anticipation_ms=100", "cartoon.joints={'@legs'=0.3}",
    "overlap.delay_ms=10", "overlap.falloff=0.8", "overlap.joints={'@legs'=0.0}",
]


def _per_frame_ns(pipe: Pipeline, frames: FrameBlock, warm: int, count: int) -> tuple[list[int], list[FrameBlock]]:
    """Push frames one at a time; time each push after ``warm`` frames."""
    samples: list[int] = []
    outs: list[FrameBlock] = []
    clock = time.perf_counter_ns
    for i in range(warm + count):
        block = frames[i : i + 1]
        t0 = clock()
        out = pipe.push_block(block)
        t1 = clock()
        outs.append(out)
        if i >= warm:
            samples.append(t1 - t0)
    return samples, outs


def _tiny_frames(n: int, fps: float = 120.0) -> FrameBlock:
    """A two-joint skeleton swinging on sines: the chain's cost with almost no per-joint work left."""
    sk = Skeleton(("Hips", "Spine"), (-1, 0), np.zeros((2, 3)))
    t = np.arange(n) / fps
    ang = 0.6 * np.sin(2.0 * np.pi * np.outer(t, [0.7, 1.3]))
    rot = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), ang)
    return FrameBlock.from_arrays(Layout(sk), t, np.zeros((n, 3)), rot)


def _frames_for(name: str, ctx: Context, n: int) -> tuple[FrameBlock, float]:
    if name == "cmu31":
        clip = read_bvh(ctx.data_dir / LONG_CLIP)
        return clip.frames[1 : 1 + n], clip.fps
    perf = SyntheticPerformer(fps=120.0)
    return perf.frames(0, n), perf.fps


#: issue 17's goals as ratios to the python-osc parse it measured (560 us): cartoony at 31 and 55 joints,
#: neutral (the per-frame cost goals of 30, 45 and 5 us)
PARSE_US_THEN = 560.0
GOAL_X = {"cmu31": PARSE_US_THEN / 30.0, "human55": PARSE_US_THEN / 45.0, "neutral": PARSE_US_THEN / 5.0}


def python_osc_parse_us(ctx: Context) -> float:
    """python-osc's ``OscPacket`` over the chunked datagrams of one 55-bone frame (the baseline)."""
    from pythonosc.osc_packet import OscPacket

    from protocols.vmc.codec import EncoderOptions, VmcEncoder

    enc = VmcEncoder(EncoderOptions(bundling="chunked", ok_every=0))
    dgs = [bytes(d) for d in enc.encode(vmc_frame(), np.ones(55, dtype=bool), NAMES, 0.5)]

    def parse() -> None:
        for d in dgs:
            OscPacket(d)

    return best_us(parse, 20 if ctx.quick else 100, 3 if ctx.quick else 7)


@suite("chain")
def chain_cost(ctx: Context) -> list[Row]:
    parse_us = python_osc_parse_us(ctx)
    rows: list[Row] = [Row("chain", "python-osc parse of one 55-bone frame (the baseline)", parse_us, "us",
                           note="OscPacket over the chunked datagrams, median of rounds")]
    cfg = load_config(preset="cartoony")
    previous = load_config(preset="neutral", sets=PREVIOUS_CARTOONY)
    unsafe = load_config(preset="cartoony", sets=["safety.enabled=false"])
    count = 800 if ctx.quick else 3000
    loop_count = {"numpy": 30 if ctx.quick else 150, "math": 60 if ctx.quick else 300}
    warm = 200
    for skel, label in (("cmu31", "31-joint CMU"), ("human55", "55-joint humanoid")):
        frames, fps = _frames_for(skel, ctx, warm + count)
        sk = frames.layout.skeleton
        # the vectorised chains on many frames, interleaved (best of three passes of the median each)
        meds: dict[str, list[float]] = {"new": [], "previous": [], "unsafe": []}
        for _ in range(1 if ctx.quick else 3):
            for key, c in (("new", cfg), ("previous", previous), ("unsafe", unsafe)):
                ns, _ = _per_frame_ns(Pipeline(sk, c.chain, fps), frames, warm, count)
                meds[key].append(median_us(ns))
        vec_us, prev_us, unsafe_us = min(meds["new"]), min(meds["previous"]), min(meds["unsafe"])
        x = parse_us / vec_us
        rows.append(Row("chain", f"cartoony chain per frame, {label}", vec_us, "us", baseline="python-osc parse",
                        baseline_value=parse_us, ratio=x, goal=f">= {GOAL_X[skel]:.1f}x", ok=x >= GOAL_X[skel],
                        note=f"median of {count} single-frame pushes, best of {len(meds['new'])} passes: "
                             + ", ".join(f"{m:.1f}" for m in meds["new"])
                             + f"; goal {PARSE_US_THEN / GOAL_X[skel]:.0f} us at a {PARSE_US_THEN:.0f} us parse"))
        ratio = vec_us / prev_us
        rows.append(Row("chain", "  vs the previous cartoony (about the rest pose, no safety pass)", ratio, "x",
                        baseline="previous cartoony", baseline_value=prev_us, ratio=ratio, goal="<= 1.5x",
                        ok=ratio <= 1.5, note=f"previous {prev_us:.1f} us; cartoony without its safety pass "
                                              f"{unsafe_us:.1f} us (the pass: {vec_us - unsafe_us:.1f} us)"))
        for kind, what in (("numpy", "per-joint Python loop (numpy per joint)"),
                           ("math", "per-joint Python loop (plain-float math)")):
            # correctness first: the loop must produce the same frames as the vectorised chain it mirrors
            n_loop = loop_count[kind]
            loop_ns, loop_out = _per_frame_ns(Pipeline(sk, previous.chain, fps, registry=loop_filters(kind)),
                                              frames, warm, n_loop)
            check = Pipeline(sk, previous.chain, fps)
            ref = FrameBlock.concat(frames.layout, [check.push_block(frames[i : i + 1]) for i in range(warm + n_loop)])
            got = FrameBlock.concat(frames.layout, loop_out)
            same = len(got) == len(ref) and bool(np.allclose(got.data, ref.data, rtol=0, atol=1e-9))
            loop_us = median_us(loop_ns)
            ratio = loop_us / prev_us
            goal = ">= 20x" if kind == "numpy" else None
            rows.append(Row("chain", f"  previous cartoony vs {what}", ratio, "x", baseline=f"loop/{kind}",
                            baseline_value=loop_us, ratio=ratio, goal=goal, ok=(ratio >= 20.0) if goal else None,
                            note=f"loop median {loop_us:.0f} us over {n_loop} frames; same output: {same}"))
        neutral = load_config(preset="neutral")
        ns, _ = _per_frame_ns(Pipeline(sk, neutral.chain, fps), frames, warm, count // 2)
        neutral_us = median_us(ns)
        x = parse_us / neutral_us
        rows.append(Row("chain", f"neutral chain per frame, {label}", neutral_us, "us", baseline="python-osc parse",
                        baseline_value=parse_us, ratio=x, goal=f">= {GOAL_X['neutral']:.0f}x",
                        ok=x >= GOAL_X["neutral"],
                        note="every filter idle: the chain is quiet (a copy through the ends' kernels)"))
    # the floor: what a frame costs whatever the skeleton (numpy calls and interpreter work per stage)
    tiny = _tiny_frames(warm + count)
    tiny_meds = [median_us(_per_frame_ns(Pipeline(tiny.layout.skeleton, cfg.chain, 120.0), tiny, warm, count)[0])
            for _ in range(1 if ctx.quick else 3)]
    rows.append(Row("chain", "cartoony chain per frame, 2-joint skeleton (the fixed cost)", min(tiny_meds), "us",
                    note="what a frame costs with almost no per-joint work: the rest of the rows above is "
                         "this plus a fraction of a microsecond per joint"))
    return rows


@suite("offline")
def offline_apply(ctx: Context) -> list[Row]:
    cfg = load_config(preset="cartoony")
    path = ctx.data_dir / LONG_CLIP
    out_path = temp_path(".bvh")
    times = []
    duration = 0.0
    try:
        for _ in range(2 if ctx.quick else 5):
            t0 = time.perf_counter()
            clip = read_bvh(path)
            out, _ = apply_clip(clip, cfg.chain)
            write_bvh(out_path, out)
            times.append(time.perf_counter() - t0)
            duration = clip.duration
    finally:
        os.unlink(out_path)
    t = statistics.median(times)
    return [Row("offline", f"apply cartoony to {LONG_CLIP[:-4]} ({duration:.1f} s)", duration / t, "x rt",
                baseline="real time", baseline_value=1.0, ratio=duration / t, goal=">= 500x", ok=duration / t >= 500,
                note=f"read + filter + write, median of {len(times)}: {t * 1000:.0f} ms")]
