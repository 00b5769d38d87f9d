"""Exaggeration: identity at 1, composition about rest, angle scaling, bases, clamps, hemispheres."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import angles_of, chain, frames_from_angles, run

from stream_filter import quat as Q
from stream_filter.synthetic import SyntheticPerformer

FPS = 120.0


def _walk():  # type: ignore[no-untyped-def]
    c = clip("cmu_07_01_walk.bvh")
    return c.frames[1:], c.fps


@pytest.mark.parametrize("base", ["rest", "first", "mean", "min", "max", "center", "none"])
def test_amount_one_is_the_identity_for_every_base(base: str) -> None:
    frames, fps = _walk()
    out = run(frames, chain("exaggerate.amount=1.0", f"exaggerate.base='{base}'"), fps)
    assert np.array_equal(out.data, frames.data)


def test_amounts_compose_about_rest() -> None:
    """A then B equals A·B (rotations about identity, root about the first frame)."""
    frames, fps = _walk()
    a = chain("exaggerate.amount=1.3", "exaggerate.root=1.1")
    b = chain("exaggerate.amount=1.2", "exaggerate.root=1.2")
    ab = chain("exaggerate.amount=1.56", "exaggerate.root=1.32")
    twice = run(run(frames, a, fps), b, fps)
    once = run(frames, ab, fps)
    assert np.max(np.abs(np.abs(np.vecdot(twice.rot, once.rot)) - 1)) < 1e-12
    assert np.allclose(twice.root, once.root, atol=1e-9)


def test_single_axis_angle_scales_by_amount() -> None:
    t = np.arange(400) / FPS
    ang = np.stack([0.6 * np.sin(2 * np.pi * 0.7 * t), -0.3 + 0.2 * np.cos(2 * np.pi * 1.3 * t)], axis=1)
    out = run(frames_from_angles(ang, FPS, axis=(0.6, 0.8, 0.0)), chain("exaggerate.amount=1.7"), FPS)
    assert np.allclose(angles_of(out, (0.6, 0.8, 0.0)), 1.7 * ang, atol=1e-12)


def test_outputs_are_unit_quaternions_and_bones_keep_their_length() -> None:
    frames, fps = _walk()
    out = run(frames, chain("exaggerate.amount=2.5"), fps)
    assert np.allclose(np.linalg.norm(out.rot, axis=-1), 1.0, atol=1e-12)
    from stream_filter.metrics import bone_length_error

    assert bone_length_error(out) < 1e-12


def test_hemisphere_flipped_input_gives_the_same_rotations() -> None:
    frames, fps = _walk()
    flipped = frames.copy()
    rng = np.random.default_rng(3)
    flipped.rot[:] *= np.where(rng.random(flipped.rot.shape[:2]) < 0.5, -1.0, 1.0)[..., None]
    cfg = chain("exaggerate.amount=1.4")
    a, b = run(frames, cfg, fps), run(flipped, cfg, fps)
    assert np.max(np.abs(np.abs(np.vecdot(a.rot, b.rot)) - 1)) < 1e-12
    # and each comes back in its sender's hemisphere
    assert np.all(np.vecdot(b.rot, flipped.rot) > 0)


def test_max_angle_clamps_the_result() -> None:
    ang = np.linspace(0.0, np.radians(80), 200)
    out = run(frames_from_angles(ang, FPS), chain("exaggerate.amount=3.0", "exaggerate.max_angle_deg=120"), FPS)
    got = np.degrees(angles_of(out)[:, 0])
    assert got.max() == pytest.approx(120.0, abs=1e-9)
    assert np.allclose(got, np.minimum(3.0 * np.degrees(ang), 120.0), atol=1e-9)


def test_root_gain_scales_translation_about_the_first_frame() -> None:
    frames, fps = _walk()
    out = run(frames, chain("exaggerate.root=1.5", "exaggerate.amount=1.0"), fps)
    dev_in = frames.root - frames.root[0]
    assert np.allclose(out.root - frames.root[0], 1.5 * dev_in, atol=1e-9)
    assert np.array_equal(out.rot, frames.rot)  # amount 1: rotations untouched


def test_base_none_scales_about_the_origin() -> None:
    frames, fps = _walk()
    out = run(frames, chain("exaggerate.base='none'", "exaggerate.root=0.5", "exaggerate.amount=1.0"), fps)
    assert np.allclose(out.root, 0.5 * frames.root, atol=1e-12)


def test_base_first_scales_rotations_relative_to_the_first_pose() -> None:
    t = np.arange(300) / FPS
    ang = 0.4 + 0.3 * np.sin(2 * np.pi * t)
    out = run(frames_from_angles(ang, FPS), chain("exaggerate.base='first'", "exaggerate.amount=2.0"), FPS)
    assert np.allclose(angles_of(out)[:, 0], ang[0] + 2.0 * (ang - ang[0]), atol=1e-12)


def test_curves_are_exaggerated_and_clamped_to_unit_range() -> None:
    perf = SyntheticPerformer(fps=60.0)
    frames = perf.frames(0, 600)
    out = run(frames, chain("exaggerate.amount=3.0"), perf.fps)
    assert out.curves.min() >= 0.0 and out.curves.max() <= 1.0
    assert np.isclose(out.curves.max(), 1.0)
    inside = frames.curves * 3.0 < 1.0
    assert np.allclose(out.curves[inside], 3.0 * frames.curves[inside])


def test_joint_weights_limit_the_effect() -> None:
    t = np.arange(200) / FPS
    ang = np.stack([0.3 * np.sin(2 * np.pi * t)] * 3, axis=1)
    out = run(frames_from_angles(ang, FPS), chain("exaggerate.amount=2.0", "exaggerate.joints={'j1'=0.5, 'j2'=0}"),
              FPS)
    got = angles_of(out)
    assert np.allclose(got[:, 0], 2.0 * ang[:, 0], atol=1e-12)
    assert np.allclose(got[:, 1], 1.5 * ang[:, 1], atol=1e-12)
    assert np.allclose(got[:, 2], ang[:, 2], atol=1e-12)


def test_mean_base_gain_is_amount_at_high_frequency_and_one_at_low() -> None:
    t = np.arange(3000) / FPS
    fast = 0.2 * np.sin(2 * np.pi * 8.0 * t)  # period 0.125 s, well inside a 1 s window
    slow = 0.2 * np.sin(2 * np.pi * 0.05 * t)  # period 20 s
    cfg = chain("exaggerate.base='mean'", "exaggerate.amount=1.8", "exaggerate.root=1.8", "exaggerate.window_ms=1000")
    out_fast = run(frames_from_angles(fast, FPS, root=np.stack([fast, 0 * t, 0 * t], 1)), cfg, FPS)
    out_slow = run(frames_from_angles(slow, FPS), cfg, FPS)
    mid = slice(600, 2400)
    assert np.ptp(angles_of(out_fast)[mid, 0]) / np.ptp(fast[mid]) == pytest.approx(1.8, rel=0.02)
    assert np.ptp(out_fast.root[mid, 0]) / np.ptp(fast[mid]) == pytest.approx(1.8, rel=0.02)
    assert np.max(np.abs(angles_of(out_slow)[mid, 0] - slow[mid])) < 0.002


@pytest.mark.parametrize(("base", "sign"), [("max", -1.0), ("min", 1.0)])
def test_extreme_bases_push_away_from_the_extreme(base: str, sign: float) -> None:
    """About the windowed max the output never rises above the input; about the min never below."""
    t = np.arange(1200) / FPS
    x = 0.3 * np.sin(2 * np.pi * 0.9 * t) + 0.1 * np.sin(2 * np.pi * 3.1 * t)
    cfg = chain(f"exaggerate.base='{base}'", "exaggerate.amount=1.6", "exaggerate.root=1.6",
                "exaggerate.window_ms=400")
    out = run(frames_from_angles(x, FPS, root=np.stack([x, 0 * t, 0 * t], 1)), cfg, FPS)
    for got in (angles_of(out)[:, 0], out.root[:, 0]):
        assert np.all(sign * (got - x) >= -1e-12)
        assert np.max(np.abs(got - x)) > 0.05


def test_center_base_stays_between() -> None:
    t = np.arange(1200) / FPS
    x = 0.3 * np.sin(2 * np.pi * 0.9 * t)
    out = run(frames_from_angles(x, FPS), chain("exaggerate.base='center'", "exaggerate.amount=1.5",
                                                "exaggerate.window_ms=1200"), FPS)
    got = angles_of(out)[:, 0]
    mid = slice(300, 900)
    # a full period inside the window: the centre is ~0, so the swing grows by the amount
    assert np.ptp(got[mid]) / np.ptp(x[mid]) == pytest.approx(1.5, rel=0.03)


def test_positions_untouched_unless_asked() -> None:
    perf = SyntheticPerformer(fps=60.0, has_positions=True)
    frames = perf.frames(0, 100)
    frames.pos[:] += 0.01 * np.sin(np.arange(100))[:, None, None]  # moving local positions
    plain = run(frames, chain("exaggerate.amount=2.0"), perf.fps)
    assert np.array_equal(plain.pos, frames.pos)
    rubber = run(frames, chain("exaggerate.amount=2.0", "exaggerate.positions=true"), perf.fps)
    off = frames.layout.skeleton.offsets
    assert np.allclose(rubber.pos[:, 1:] - off[1:], 2.0 * (frames.pos[:, 1:] - off[1:]), atol=1e-12)


def test_quaternion_scaling_is_not_per_component() -> None:
    """Exaggerating a rotation about a tilted axis keeps the axis: a per-component scaling would not."""
    axis = Q.normalize(np.array([1.0, 2.0, 3.0, 0.0]))[:3]
    ang = np.full(10, 0.5)
    out = run(frames_from_angles(ang, FPS, axis=axis), chain("exaggerate.amount=2.0"), FPS)
    v = out.rot[:, 0, :3]
    assert np.allclose(v / np.linalg.norm(v, axis=1, keepdims=True), axis, atol=1e-12)
