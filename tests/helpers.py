"""Small builders for tests: skeletons, frames from angle or position signals, running a chain."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from stream_filter import quat as Q
from stream_filter.config import ChainConfig, load_config
from stream_filter.pipeline import Pipeline
from stream_filter.pose import FrameBlock, Layout, Skeleton
from stream_filter.synthetic import SyntheticPerformer


def chain(*sets: str, preset: str = "neutral") -> ChainConfig:
    return load_config(preset=preset, sets=list(sets)).chain


def chain_skeleton(n_joints: int = 3, curves: Sequence[str] = ()) -> Skeleton:
    """A straight chain root -> j1 -> j2 ... along +X, unit bones."""
    names = tuple(f"j{i}" for i in range(n_joints))
    parents = tuple(range(-1, n_joints - 1))
    offsets = np.zeros((n_joints, 3))
    offsets[1:, 0] = 1.0
    return Skeleton(names, parents, offsets, tuple(curves))


def frames_from_angles(angles: np.ndarray, fps: float, axis: Sequence[float] = (0.0, 0.0, 1.0),
                       skeleton: Skeleton | None = None, root: np.ndarray | None = None,
                       curves: np.ndarray | None = None) -> FrameBlock:
    """Frames whose joint j rotates about ``axis`` by ``angles[:, j]`` radians."""
    angles = np.asarray(angles, dtype=np.float64)
    if angles.ndim == 1:
        angles = angles[:, None]
    t, j = angles.shape
    sk = skeleton or chain_skeleton(j)
    rot = Q.from_axis_angle(np.asarray(axis, dtype=np.float64), angles)
    r = np.zeros((t, 3)) if root is None else root
    return FrameBlock.from_arrays(Layout(sk), np.arange(t) / fps, r, rot, None, curves)


def angles_of(frames: FrameBlock, axis: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Signed angle about ``axis`` of every joint (for single-axis rotations)."""
    v = frames.rot[..., :3] @ np.asarray(axis, dtype=np.float64)
    return 2.0 * np.arctan2(v, frames.rot[..., 3])


def run(frames: FrameBlock, cfg: ChainConfig, fps: float) -> FrameBlock:
    pipe = Pipeline(frames.layout.skeleton, cfg, fps)
    return FrameBlock.concat(frames.layout, [pipe.push_block(frames), pipe.flush()])


def run_chunked(frames: FrameBlock, cfg: ChainConfig, fps: float, cuts: Sequence[int]) -> FrameBlock:
    pipe = Pipeline(frames.layout.skeleton, cfg, fps)
    edges = [0, *sorted(set(c for c in cuts if 0 < c < len(frames))), len(frames)]
    outs = [pipe.push_block(frames[a:b]) for a, b in itertools.pairwise(edges)]
    outs.append(pipe.flush())
    return FrameBlock.concat(frames.layout, outs)


#: cartoony as it was before issue 10 (about the T-pose rest, the root's yaw exaggerated, no safety pass),
#: over the neutral preset: a look that breaks the body, for tests of what the measures and reports flag
BROKEN_LOOK = (
    "exaggerate.amount=1.3", "exaggerate.base='rest'", "exaggerate.max_angle_deg=170", "exaggerate.root_yaw=1",
    "exaggerate.joints={'@legs'=0.5}", "slow_in_out.amount=0.6", "slow_in_out.max_segment_ms=200",
    "cartoon.strength=0.8", "cartoon.sigma_ms=40", "cartoon.anticipation_ms=100", "cartoon.joints={'@legs'=0.3}",
    "overlap.delay_ms=10", "overlap.falloff=0.8", "overlap.joints={'@legs'=0.0}",
)


def rotation_only(n: int, fps: float = 60.0) -> FrameBlock:
    """What a rotation-only VMC sender gives: the humanoid with local positions (VMC carries them), every
    bone's position and the root translation (0, 0, 0), rotations that walk."""
    perf = SyntheticPerformer(fps, has_positions=True, with_curves=False)
    frames = perf.frames(0, n)
    pos = frames.layout.pos_view(frames.data)
    assert pos is not None
    pos[:] = 0.0
    frames.data[:, 0:3] = 0.0
    return frames
