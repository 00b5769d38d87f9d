"""Keep generated blocks of the docs in step with the code.

A block sits between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` lines; :func:`replace_block`
rewrites it and :func:`block` reads it back (the tests compare it with a fresh generation).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["block", "replace_block"]


def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- BEGIN {re.escape(name)} -->\n)(.*?)(<!-- END {re.escape(name)} -->)", re.S)


def block(path: Path, name: str) -> str:
    m = _pattern(name).search(path.read_text())
    if m is None:
        raise ValueError(f"{path} has no generated block {name!r}")
    return m.group(2)


def replace_block(path: Path, name: str, content: str) -> None:
    text = path.read_text()
    new, count = _pattern(name).subn(lambda m: m.group(1) + content.rstrip("\n") + "\n" + m.group(3), text)
    if count != 1:
        raise ValueError(f"{path} has no generated block {name!r}")
    path.write_text(new)
