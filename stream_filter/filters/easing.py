"""The 15 easing curves of the dissertation (eq. 3.1–3.15; Penner's easing equations), vectorised.

``E(n)`` maps ``[0, 1]`` onto ``[0, 1]`` with ``E(0) = 0`` and ``E(1) = 1``. IN is the concave curve (starts
slow), OUT the convex one (ends slow), BOTH the sigmoid. The printed eq. 3.15 has a typo in its last branch;
the form used here (ALGORITHMS.md §1.1) is continuous at ``n = 1/2``. EXPO jumps by 2⁻¹⁰ at its ends by
definition, so its exact endpoint cases are kept.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TYPES", "FUNCTIONS", "ease", "easing", "easing_scalar"]

F64 = NDArray[np.float64]
Curve = Callable[[F64], F64]

TYPES: Final = ("in", "out", "both")
FUNCTIONS: Final = ("sine", "quad", "cubic", "quart", "expo")


def _sine_in(n: F64) -> F64:
    return np.where(n >= 1.0, 1.0, 1.0 - np.cos(np.pi * n / 2.0))  # cos(π/2) is 6e-17, not 0


def _sine_out(n: F64) -> F64:
    return np.sin(np.pi * n / 2.0)


def _sine_both(n: F64) -> F64:
    return -(np.cos(np.pi * n) - 1.0) / 2.0


def _quad_in(n: F64) -> F64:
    return n * n


def _quad_out(n: F64) -> F64:
    return -n * (n - 2.0)


def _quad_both(n: F64) -> F64:
    m = 2.0 * n - 1.0
    return np.where(n < 0.5, 2.0 * n * n, -(m * (m - 2.0) - 1.0) / 2.0)


def _cubic_in(n: F64) -> F64:
    return n**3


def _cubic_out(n: F64) -> F64:
    return (n - 1.0) ** 3 + 1.0


def _cubic_both(n: F64) -> F64:
    m = 2.0 * n
    return np.where(m < 1.0, m**3 / 2.0, ((m - 2.0) ** 3 + 2.0) / 2.0)


def _quart_in(n: F64) -> F64:
    return n**4


def _quart_out(n: F64) -> F64:
    return 1.0 - (n - 1.0) ** 4


def _quart_both(n: F64) -> F64:
    m = 2.0 * n
    return np.where(m < 1.0, m**4 / 2.0, -((m - 2.0) ** 4 - 2.0) / 2.0)


def _expo_in(n: F64) -> F64:
    return np.where(n == 0.0, 0.0, 2.0 ** (10.0 * (n - 1.0)))


def _expo_out(n: F64) -> F64:
    return np.where(n == 1.0, 1.0, 1.0 - 2.0 ** (-10.0 * n))


def _expo_both(n: F64) -> F64:
    m = 2.0 * n
    inner = np.where(m < 1.0, 2.0 ** (10.0 * (m - 1.0)) / 2.0, (2.0 - 2.0 ** (-10.0 * (m - 1.0))) / 2.0)
    return np.where((n == 0.0) | (n == 1.0), n, inner)


_CURVES: Final[dict[tuple[str, str], Curve]] = {
    ("in", "sine"): _sine_in,
    ("out", "sine"): _sine_out,
    ("both", "sine"): _sine_both,
    ("in", "quad"): _quad_in,
    ("out", "quad"): _quad_out,
    ("both", "quad"): _quad_both,
    ("in", "cubic"): _cubic_in,
    ("out", "cubic"): _cubic_out,
    ("both", "cubic"): _cubic_both,
    ("in", "quart"): _quart_in,
    ("out", "quart"): _quart_out,
    ("both", "quart"): _quart_both,
    ("in", "expo"): _expo_in,
    ("out", "expo"): _expo_out,
    ("both", "expo"): _expo_both,
}


def _scalar(kind: str, function: str) -> Callable[[float], float]:
    """The same curve on one Python float (no numpy call: the per-frame path uses it)."""
    import math

    def sine(n: float) -> float:
        if kind == "in":
            return 1.0 if n >= 1.0 else 1.0 - math.cos(math.pi * n / 2.0)
        if kind == "out":
            return math.sin(math.pi * n / 2.0)
        return -(math.cos(math.pi * n) - 1.0) / 2.0

    def power(p: int) -> Callable[[float], float]:
        def f(n: float) -> float:
            if kind == "in":
                return n**p
            if kind == "out":
                return 1.0 - (1.0 - n) ** p if p % 2 == 0 else (n - 1.0) ** p + 1.0
            m = 2.0 * n
            if m < 1.0:
                return m**p / 2.0
            return ((m - 2.0) ** p + 2.0) / 2.0 if p % 2 else -((m - 2.0) ** p - 2.0) / 2.0

        return f

    def quad(n: float) -> float:
        if kind == "in":
            return n * n
        if kind == "out":
            return -n * (n - 2.0)
        if n < 0.5:
            return 2.0 * n * n
        m = 2.0 * n - 1.0
        return -(m * (m - 2.0) - 1.0) / 2.0

    def expo(n: float) -> float:
        if kind == "in":
            return 0.0 if n == 0.0 else 2.0 ** (10.0 * (n - 1.0))
        if kind == "out":
            return 1.0 if n == 1.0 else 1.0 - 2.0 ** (-10.0 * n)
        if n in (0.0, 1.0):
            return n
        m = 2.0 * n
        return 2.0 ** (10.0 * (m - 1.0)) / 2.0 if m < 1.0 else (2.0 - 2.0 ** (-10.0 * (m - 1.0))) / 2.0

    table: dict[str, Callable[[float], float]] = {
        "sine": sine, "quad": quad, "cubic": power(3), "quart": power(4), "expo": expo,
    }
    return table[function]


_SCALAR: Final[dict[tuple[str, str], Callable[[float], float]]] = {
    (k, f): _scalar(k, f) for k in TYPES for f in FUNCTIONS
}


def easing_scalar(kind: str, function: str) -> Callable[[float], float]:
    """``E`` for one float; agrees with :func:`easing` to the last bit or two."""
    return _SCALAR[(kind, function)]


def easing(kind: str, function: str) -> Curve:
    """The curve ``E`` for ``kind`` in :data:`TYPES` and ``function`` in :data:`FUNCTIONS`."""
    try:
        return _CURVES[(kind, function)]
    except KeyError:
        raise ValueError(f"no easing curve {kind}/{function}; types {TYPES}, functions {FUNCTIONS}") from None


def ease(kind: str, function: str, n: ArrayLike) -> F64:
    """``E(n)`` for an array of ``n`` in ``[0, 1]``."""
    return easing(kind, function)(np.asarray(n, dtype=np.float64))
