"""stream-filter: the principles of traditional animation applied live to motion capture.

The core (this package, minus ``service`` and ``cli``) is sans-I/O: pose model, look-ahead buffers,
filters, chain, pipeline, configuration and errors. Wire formats live in the ``protocols`` package.
"""

from __future__ import annotations

from .config import ChainConfig, Config, load_config
from .errors import ConfigError, InputError, StreamFilterError
from .pipeline import Pipeline
from .pose import Frame, FrameBlock, Layout, Skeleton

__version__ = "0.1.0"

__all__ = [
    "ChainConfig",
    "Config",
    "ConfigError",
    "Frame",
    "FrameBlock",
    "InputError",
    "Layout",
    "Pipeline",
    "Skeleton",
    "StreamFilterError",
    "load_config",
    "__version__",
]
