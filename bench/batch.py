"""Batched chains (issue 12): the chain's cost per performer-frame when P performers of one layout and
chain run as rows of one batch (:func:`stream_filter.batch.run_batch`), against the same run's solo
pipelines (one :meth:`Pipeline.push_block` per performer-frame, today's path), on the 55-joint humanoid."""

from __future__ import annotations

import statistics
import time

from stream_filter.batch import run_batch
from stream_filter.config import load_config
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock
from stream_filter.synthetic import SyntheticPerformer

from .harness import Context, Row, suite

FPS = 120.0
SIZES = (1, 8, 32, 64)


#: what each measured chain is: a preset and ``--set`` overrides (cartoony without its safety pass shows
#: the batched stages' own cost: the safety pass is batched separately)
CHAINS: dict[str, tuple[str, tuple[str, ...]]] = {
    "neutral": ("neutral", ()),
    "cartoony": ("cartoony", ()),
    "cartoony, safety.enabled=false": ("cartoony", ("safety.enabled=false",)),
}


def _setup(chain: str, p: int, n: int) -> tuple[list[Pipeline], list[FrameBlock]]:
    preset, sets = CHAINS[chain]
    cfg = load_config(preset=preset, sets=sets)
    frames = [SyntheticPerformer(fps=FPS, seed=11 + k).frames(13 * k, n) for k in range(p)]
    pipes = []
    for k, f in enumerate(frames):
        pipe = Pipeline(f.layout.skeleton, cfg.chain, FPS, performer=f"p{k}")
        if preset == "cartoony":  # rows of different live parameters, as on a stage
            pipe.update({"exaggerate": {"amount": 1.3 + 0.05 * (k % 8)}, "cartoon": {"strength": 2.0 + 0.1 * (k % 5)}})
        pipes.append(pipe)
    return pipes, frames


def _batched_us(preset: str, p: int, warm: int, count: int) -> float:
    """Median over rounds of one batched round's time, divided by P: µs per performer-frame."""
    pipes, frames = _setup(preset, p, warm + count)
    clock = time.perf_counter_ns
    samples = []
    for i in range(warm + count):
        items = [(pipe, f[i : i + 1]) for pipe, f in zip(pipes, frames, strict=True)]
        t0 = clock()
        run_batch(items)
        t1 = clock()
        if i >= warm:
            samples.append((t1 - t0) / p)
    return statistics.median(samples) / 1000.0


def _solo_us(preset: str, p: int, warm: int, count: int) -> float:
    """The same P performers, each frame pushed alone (the unbatched path): µs per performer-frame."""
    pipes, frames = _setup(preset, p, warm + count)
    clock = time.perf_counter_ns
    samples = []
    for i in range(warm + count):
        t0 = clock()
        for pipe, f in zip(pipes, frames, strict=True):
            pipe.push_block(f[i : i + 1])
        t1 = clock()
        if i >= warm:
            samples.append((t1 - t0) / p)
    return statistics.median(samples) / 1000.0


@suite("batch")
def batch_cost(ctx: Context) -> list[Row]:
    rows: list[Row] = []
    warm = 60
    for chain in CHAINS:
        preset = chain
        for p in SIZES:
            rounds = max(20, (600 if preset == "neutral" else 200) // p) if ctx.quick else \
                max(40, (3000 if preset == "neutral" else 800) // p)
            solo = _solo_us(preset, p, warm, rounds)
            batched = _batched_us(preset, p, warm, rounds)
            goal, ok = None, None
            if preset == "cartoony" and p == 32:
                goal, ok = "<= 20 us", batched <= 20.0
            elif preset == "cartoony" and p == 1:
                goal, ok = "<= 130 us", batched <= 130.0
            rows.append(Row("batch", f"{preset} chain per performer-frame, batch of P = {p}", batched, "us",
                            baseline="the same performers pushed alone", baseline_value=solo, ratio=solo / batched,
                            goal=goal, ok=ok,
                            note=f"median of {rounds} rounds of one frame per performer (55-joint humanoid, "
                                 f"{FPS:.0f} fps); alone {solo:.1f} us"))
    return rows
