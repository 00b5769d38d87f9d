"""Where the shared CMU clips live (tests and the benchmark read them; the repository never holds them).

``$STREAM_FILTER_MOCAP`` wins; else ``../shared/data/mocap`` beside the checkout, looking upwards; else
beside the repository this one was cloned from (a fresh clone in a temporary directory still finds the
shared data of the original checkout).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

__all__ = ["mocap_dir"]

ROOT = Path(__file__).resolve().parent.parent
SUB = Path("shared") / "data" / "mocap"


def _origin() -> Path | None:
    try:
        url = subprocess.run(["git", "-C", str(ROOT), "config", "--get", "remote.origin.url"],
                             capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return Path(url) if url and Path(url).is_dir() else None


def mocap_dir() -> Path:
    env = os.environ.get("STREAM_FILTER_MOCAP")
    if env:
        return Path(env)
    for base in (ROOT, *ROOT.parents):
        if (base.parent / SUB).is_dir():
            return base.parent / SUB
    origin = _origin()
    if origin is not None:
        for base in (origin, *origin.parents):
            if (base.parent / SUB).is_dir():
                return base.parent / SUB
    return ROOT.parent / SUB
