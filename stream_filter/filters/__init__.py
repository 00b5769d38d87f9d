"""The animation-principle filters (SPEC §3), each a block operator over all joints of a performer."""

from __future__ import annotations

from typing import Final

from .base import Filter, FilterContext
from .cartoon import Cartoon
from .exaggerate import Exaggerate
from .overlap import Overlap
from .safety import Safety
from .slow_in_out import SlowInOut
from .smooth import Smooth
from .timing import Timing

__all__ = ["FILTERS", "DEFAULT_ORDER", "Filter", "FilterContext"]

#: every filter by its configuration name
FILTERS: Final[dict[str, type[Filter]]] = {
    cls.name: cls for cls in (Smooth, Exaggerate, SlowInOut, Timing, Cartoon, Overlap, Safety)
}

#: SPEC §3: smoothing first so noise is not amplified, then the principles, then the body-safety pass
DEFAULT_ORDER: Final = ("smooth", "exaggerate", "slow_in_out", "timing", "cartoon", "overlap", "safety")
