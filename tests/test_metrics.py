"""The quality measures on cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import chain_skeleton, frames_from_angles

from stream_filter.offline import measures as M
from stream_filter.pose import Skeleton


def test_forward_kinematics_of_a_bent_chain() -> None:
    """Three unit bones along +X; bend the root by 90° about Z and the middle joint by 90° more."""
    ang = np.array([[np.pi / 2, np.pi / 2, 0.0]])
    frames = frames_from_angles(ang, 60.0, skeleton=chain_skeleton(3), root=np.array([[1.0, 2.0, 3.0]]))
    pos, _ = M.forward_kinematics(frames)
    assert np.allclose(pos[0], [[1, 2, 3], [1, 3, 3], [0, 3, 3]], atol=1e-12)
    assert M.bone_length_error(frames) < 1e-15


def test_bone_length_error_detects_stretch() -> None:
    sk = chain_skeleton(3)
    frames = frames_from_angles(np.zeros((2, 3)), 60.0, skeleton=sk)
    pos, _ = M.forward_kinematics(frames)
    pos[:, 2, 0] += 0.1  # stretch the last bone by 10%
    assert M.bone_length_error(frames, pos) == pytest.approx(0.1)


def test_foot_skate_counts_sliding_contact_frames() -> None:
    sk = Skeleton(("Hips", "LeftToe"), (-1, 0), np.array([[0, 0, 0], [0, -1, 0]]), unit_m=1.0)
    fps = 30.0
    n = 60
    pos = np.zeros((n, 2, 3))
    pos[:, 1, 1] = 0.0  # on the ground the whole time
    pos[30:, 1, 0] = np.arange(30) * 0.05  # slides 5 cm a frame in the second half
    assert M.foot_skate(pos, sk, fps) == pytest.approx(29 / 59)
    pos[:, 1, 1] = 1.0 + np.arange(n) * 0.0  # lifted: no contact, no skate
    pos[0, 1, 1] = 0.0
    assert M.foot_skate(pos, sk, fps) == 0.0


def test_jitter_of_a_cubic_is_its_constant_third_derivative() -> None:
    fps = 100.0
    t = np.arange(50) / fps
    pos = np.zeros((50, 1, 3))
    pos[:, 0, 0] = 2.0 * t**3
    assert M.jitter(pos, fps) == pytest.approx(12.0, rel=1e-6)


def test_anticipation_and_overshoot_of_a_hand_made_step() -> None:
    x = np.concatenate([np.zeros(10), np.linspace(0, 2, 11), np.full(10, 2.0)])
    y = x.copy()
    y[8] = -0.2  # 10% dip before the move
    y[24] = 2.3  # 15% past the end after it
    a, o = M.anticipation_overshoot(x, y)
    assert a == pytest.approx(0.1) and o == pytest.approx(0.15)


def test_extremum_shift_of_a_delayed_sine() -> None:
    t = np.arange(400)
    x = np.sin(0.05 * t)
    assert M.extremum_shift(x, np.sin(0.05 * (t - 3))) == pytest.approx(3.0, abs=0.01)
    assert M.extremum_shift(x, 1.7 * x) == pytest.approx(0.0, abs=1e-9)


def test_peak_gain() -> None:
    x = np.sin(np.linspace(0, 20, 500))
    assert M.peak_gain(x, 1.5 * x) == pytest.approx(1.5)
