"""The 15 easing curves: the reference values of ALGORITHMS.md §1.1, endpoints, scalar = vector."""

from __future__ import annotations

import numpy as np
import pytest

from stream_filter.filters.easing import FUNCTIONS, TYPES, ease, easing_scalar

# ALGORITHMS.md §1.1: D(n) = E(n) - n at n = 0.25, 0.5, 0.75
REFERENCE = {
    ("in", "sine"): (-0.173880, -0.207107, -0.132683),
    ("in", "quart"): (-0.246094, -0.437500, -0.433594),
    ("out", "cubic"): (0.328125, 0.375000, 0.234375),
    ("out", "expo"): (0.573223, 0.468750, 0.244476),
    ("both", "quad"): (-0.125000, 0.000000, 0.125000),
    ("both", "quart"): (-0.218750, 0.000000, 0.218750),
}
ALL = [(k, f) for k in TYPES for f in FUNCTIONS]


@pytest.mark.parametrize(("kind", "function"), list(REFERENCE))
def test_reference_values(kind: str, function: str) -> None:
    n = np.array([0.25, 0.5, 0.75])
    assert np.allclose(ease(kind, function, n) - n, REFERENCE[(kind, function)], atol=5e-7)


@pytest.mark.parametrize(("kind", "function"), ALL)
def test_endpoints_are_exact(kind: str, function: str) -> None:
    assert ease(kind, function, [0.0, 1.0]).tolist() == [0.0, 1.0]
    f = easing_scalar(kind, function)
    assert (f(0.0), f(1.0)) == (0.0, 1.0)


@pytest.mark.parametrize(("kind", "function"), ALL)
def test_monotone_and_in_range(kind: str, function: str) -> None:
    n = np.linspace(0.0, 1.0, 2001)
    e = ease(kind, function, n)
    assert np.all(np.diff(e) >= -1e-15)
    assert e.min() >= 0.0 and e.max() <= 1.0


@pytest.mark.parametrize(("kind", "function"), ALL)
def test_scalar_form_agrees_with_vector_form(kind: str, function: str) -> None:
    n = np.linspace(0.0, 1.0, 501)
    scalar = np.array([easing_scalar(kind, function)(float(x)) for x in n])
    assert np.allclose(scalar, ease(kind, function, n), atol=1e-15, rtol=0)


@pytest.mark.parametrize("function", FUNCTIONS)
def test_shapes_in_is_slow_start_out_is_slow_end(function: str) -> None:
    n = np.array([0.1])
    assert ease("in", function, n)[0] < 0.1 < ease("out", function, n)[0]
    # BOTH is odd-symmetric about the middle: E(1 - n) = 1 - E(n)
    m = np.linspace(0, 1, 101)
    assert np.allclose(ease("both", function, 1 - m), 1 - ease("both", function, m), atol=1e-12)


def test_expo_continuity_at_half() -> None:
    """The printed eq. 3.15 has a typo; the implemented BOTH/EXPO is continuous at n = 1/2."""
    eps = 1e-9
    assert abs(ease("both", "expo", [0.5 - eps])[0] - ease("both", "expo", [0.5 + eps])[0]) < 1e-6
