"""The benchmark's per-joint loop baseline computes the same chain as the vectorised filters — otherwise its
ratio would compare different work. (Nothing here is timed.)"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip

from bench.baseline import loop_filters
from bench.chain_cost import PREVIOUS_CARTOONY
from stream_filter.config import load_config
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock
from stream_filter.synthetic import SyntheticPerformer


def _push_one_by_one(pipe: Pipeline, frames: FrameBlock) -> FrameBlock:
    return FrameBlock.concat(frames.layout, [pipe.push_block(frames[i : i + 1]) for i in range(len(frames))])


@pytest.mark.parametrize("kind", ["numpy", "math"])
@pytest.mark.parametrize("source", ["cmu", "humanoid"])
def test_loop_baseline_equals_the_vectorised_chain(kind: str, source: str) -> None:
    if source == "cmu":
        c = clip("cmu_13_26_direct_traffic_wave.bvh")
        frames, fps = c.frames[1:261], c.fps
    else:
        frames, fps = SyntheticPerformer(fps=120.0).frames(0, 260), 120.0
    chain = load_config(preset="neutral", sets=PREVIOUS_CARTOONY).chain  # what the loops mirror
    sk = frames.layout.skeleton
    ours = _push_one_by_one(Pipeline(sk, chain, fps), frames)
    loop = _push_one_by_one(Pipeline(sk, chain, fps, registry=loop_filters(kind)), frames)
    assert len(ours) == len(loop) > 200
    assert np.allclose(loop.data, ours.data, rtol=0, atol=1e-9)
    assert not np.allclose(ours.data, frames[: len(ours)].data, atol=1e-3)  # the chain did something
