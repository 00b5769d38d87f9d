"""Per-joint weights from glob patterns and body-region groups.

A weights table maps patterns to weights in ``[0, 1]``, applied in order (a later match overrides an
earlier one); joints that no entry matches keep weight 1. A pattern is a case-insensitive glob on the
joint name (``"Left*"``, ``"*Hand*"``) or ``"@region"`` for a body region known across the naming schemes
we meet: CMU/MotionBuilder (``LeftUpLeg``, ``LHipJoint``), Unity ``HumanBodyBones`` (``LeftUpperLeg``) and
VRM's lowerCamelCase (``leftUpperLeg``). The same patterns also match curve (blend-shape) names, so a table
can silence ``"Blink*"``.
"""

from __future__ import annotations

import fnmatch
import functools
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Final

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

__all__ = ["REGIONS", "resolve", "region_names", "matches"]


def _globs(*patterns: str) -> Callable[[str], bool]:
    lowered = tuple(p.lower() for p in patterns)
    return lambda name: any(fnmatch.fnmatchcase(name.lower(), p) for p in lowered)


_FINGER = _globs("*thumb*", "*index*", "*middle*", "*ring*", "*little*", "*pinky*", "*fingerbase*", "*finger*")
_LEFT_SHORT = re.compile(r"^L[A-Z]")  # CMU's LHipJoint, LThumb
_RIGHT_SHORT = re.compile(r"^R[A-Z]")


def _arms(name: str) -> bool:
    return _globs("*shoulder*", "*arm*", "*hand*", "*clavicle*", "*elbow*", "*wrist*")(name) and not _FINGER(name)


REGIONS: Final[dict[str, Callable[[str], bool]]] = {
    "torso": _globs("hips", "pelvis", "*lowerback*", "spine*", "*chest*", "*hipjoint*", "root"),
    "head": _globs("neck*", "head*", "*eye*", "jaw"),
    "arms": _arms,
    "hands": lambda n: _globs("*hand*", "*wrist*")(n) or _FINGER(n),
    "fingers": _FINGER,
    "legs": _globs("*upleg*", "*upperleg*", "*lowerleg*", "*leg", "*thigh*", "*knee*", "*foot*", "*toe*", "*ankle*"),
    "feet": _globs("*foot*", "*toe*", "*ankle*"),
    "left": lambda n: n.lower().startswith("left") or bool(_LEFT_SHORT.match(n)),
    "right": lambda n: n.lower().startswith("right") or bool(_RIGHT_SHORT.match(n)),
}


def region_names() -> tuple[str, ...]:
    return tuple(REGIONS)


@functools.lru_cache(maxsize=256)
def _glob(pattern: str) -> re.Pattern[str]:
    """A compiled case-insensitive glob. Our own small cache: ``fnmatch`` keeps up to 32,768 compiled
    patterns process-wide, which a stream of commands with ever-new patterns would fill."""
    return re.compile(fnmatch.translate(pattern.lower()))


def matches(pattern: str, name: str) -> bool:
    """Does ``pattern`` (a glob or ``@region``) select ``name``?"""
    if pattern.startswith("@"):
        region = REGIONS.get(pattern[1:].lower())
        if region is None:
            raise ConfigError(
                "joints", pattern, "a glob or one of " + ", ".join("@" + r for r in REGIONS)
            )
        return region(name)
    return _glob(pattern).match(name.lower()) is not None


def resolve(names: Sequence[str], table: Mapping[str, float]) -> NDArray[np.float64]:
    """Weights ``(len(names),)`` for a validated table (later entries win; default 1)."""
    w = np.ones(len(names))
    for pattern, weight in table.items():
        hit = np.fromiter((matches(pattern, n) for n in names), dtype=bool, count=len(names))
        w[hit] = weight
    return w
