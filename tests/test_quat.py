"""Quaternion algebra against SciPy's Rotation (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from stream_filter import quat as Q

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
rng = np.random.default_rng(1234)


def random_quats(n: int) -> np.ndarray:
    return Q.normalize(rng.normal(size=(n, 4)))


def same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest deviation of |a·b| from 1 (0 when every pair is the same rotation)."""
    return float(np.max(np.abs(np.abs(np.vecdot(a, b)) - 1.0)))


def test_mul_matches_scipy_composition() -> None:
    a, b = random_quats(500), random_quats(500)
    ref = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    assert same_rotation(Q.mul(a, b), ref) < 1e-14
    assert np.allclose(Q.mul_conj(a, b), Q.mul(Q.conj(a), b), atol=1e-15)


def test_rotate_matches_scipy() -> None:
    q = random_quats(200)
    v = rng.normal(size=(200, 3))
    assert np.allclose(Q.rotate(q, v), Rotation.from_quat(q).apply(v), atol=1e-13)


def test_log_exp_round_trip_and_angle() -> None:
    q = random_quats(500)
    assert np.allclose(Q.exp(Q.log(q)), q, atol=1e-14)
    # the principal log's length is half the rotation angle
    half = np.linalg.norm(Q.log_canonical(q), axis=-1)
    assert np.allclose(2 * half, Rotation.from_quat(q).magnitude(), atol=1e-12)
    assert np.allclose(Q.log_canonical(q), Q.log(Q.canonical(q)), atol=1e-15)


def test_power_scales_the_angle_about_the_same_axis() -> None:
    q = random_quats(300)
    t = rng.uniform(0.0, 3.0, size=300)
    p = Q.power(q, t)
    ref = Rotation.from_rotvec(Rotation.from_quat(Q.canonical(q)).as_rotvec() * t[:, None]).as_quat()
    assert same_rotation(p, ref) < 1e-12
    # capped half angle
    capped = Q.power(q, 5.0, max_half=np.pi / 4)
    assert np.all(Q.angle(capped) <= np.pi / 2 + 1e-12)


def test_slerp_matches_scipy_and_is_exact_at_ends() -> None:
    a, b = random_quats(300), random_quats(300)
    t = rng.uniform(0.0, 1.0, 300)
    ref = np.array([Slerp([0, 1], Rotation.from_quat([a[i], b[i]]))(t[i]).as_quat() for i in range(300)])
    assert same_rotation(Q.slerp(a, b, t), ref) < 1e-13
    assert np.array_equal(Q.slerp(a, b, 0.0), a)
    assert same_rotation(Q.slerp(a, b, 1.0), b) < 1e-15
    # coincident inputs need no special case
    assert np.allclose(Q.slerp(a, a, 0.37), a, atol=1e-15)


def test_angle_between_is_accurate_for_tiny_angles() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    for theta in (1e-9, 1e-6, 1e-3, 1.0, 3.0):
        a = Q.from_axis_angle(axis, 0.0)
        b = Q.from_axis_angle(axis, theta)
        assert Q.angle_between(a, b) == pytest.approx(theta, rel=1e-9)


def test_continuous_removes_sign_flips_and_reports_signs() -> None:
    q = random_quats(50)
    # a smooth path, then randomly negated
    path = Q.slerp(q[0], q[1], np.linspace(0, 1, 200)[:, None][:, 0])
    flips = np.where(rng.random(200) < 0.3, -1.0, 1.0)
    cont, signs = Q.continuous(path * flips[:, None])
    assert np.all(np.vecdot(cont[1:], cont[:-1]) > 0)
    assert np.allclose(cont, path * flips[0], atol=1e-15)
    assert np.array_equal(np.abs(signs), np.ones(200))


@pytest.mark.parametrize("order", ORDERS)
def test_euler_to_quat_matches_scipy_intrinsic(order: str) -> None:
    ang = rng.uniform(-np.pi, np.pi, size=(400, 3))
    q = Q.from_euler(ang, order)
    assert same_rotation(q, Rotation.from_euler(order, ang).as_quat()) < 1e-14


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip_exact_to_float_precision(order: str) -> None:
    ang = rng.uniform(-np.pi, np.pi, size=(2000, 3))
    ang[:, 1] = rng.uniform(-1.55, 1.55, 2000)
    back = Q.to_euler(Q.from_euler(ang, order), order)
    assert np.max(np.abs(back - ang)) < 1e-12


@pytest.mark.parametrize("order", ORDERS)
def test_euler_keeps_wrap_around_given_a_reference(order: str) -> None:
    """Angles beyond ±180° (CMU goes to 448°) come back as written when the writer passes them as the
    reference: the solution and the turn closest to it are chosen."""
    ang = rng.uniform(-np.pi, np.pi, size=(500, 3))
    ang[:, 1] = rng.uniform(-1.5, 1.5, 500)
    ang += 2 * np.pi * rng.integers(-2, 3, size=ang.shape)
    back = Q.to_euler(Q.from_euler(ang, order), order, ref=ang)
    assert np.max(np.abs(back - ang)) < 1e-11


@pytest.mark.parametrize("order", ORDERS)
def test_euler_at_gimbal_lock_reproduces_the_rotation(order: str) -> None:
    ang = rng.uniform(-np.pi, np.pi, size=(200, 3))
    ang[:, 1] = np.pi / 2 * rng.choice([-1.0, 1.0], size=200)
    q = Q.from_euler(ang, order)
    back = Q.to_euler(q, order, ref=ang)
    assert same_rotation(Q.from_euler(back, order), q) < 1e-14
    assert np.allclose(back[:, 0], ang[:, 0])  # the free angle follows the reference


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-7.0, 7.0), min_size=3, max_size=3), st.sampled_from(ORDERS))
def test_euler_round_trip_property(angles: list[float], order: str) -> None:
    ang = np.array([angles])
    q = Q.from_euler(ang, order)
    back = Q.to_euler(q, order, ref=ang)
    assert same_rotation(Q.from_euler(back, order), q) < 1e-13


def test_slerp_pairs_is_slerp_bit_for_bit() -> None:
    """The cached-coefficient slerp (overlap's gather) does slerp's arithmetic, opposite hemispheres
    included."""
    rng = np.random.default_rng(11)
    a = Q.normalize(rng.normal(size=(7, 55, 4)))
    b = Q.normalize(a + 0.3 * rng.normal(size=a.shape))
    b[:, ::5] *= -1.0  # some pairs on opposite hemispheres: the shorter arc is taken
    t = rng.random((7, 55))
    t[:, ::7] = 0.0
    got = Q.slerp_pairs(np.stack([a, b]), Q.slerp_coefficients(t))
    assert np.array_equal(got, Q.slerp(a, b, t))
    assert np.array_equal(got[:, ::7], a[:, ::7])  # t = 0 returns the first exactly
