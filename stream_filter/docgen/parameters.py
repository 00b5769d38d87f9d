"""The parameter reference in ``docs/FILTERS.md``, generated from the filters' own specs.

``python -m stream_filter.docgen.parameters --write docs/FILTERS.md`` rewrites it (``make docs``); a test checks
the document carries it verbatim, so the reference cannot drift from the code.
"""

from __future__ import annotations

import sys
from pathlib import Path

from stream_filter.filters import DEFAULT_ORDER, FILTERS

from .blocks import replace_block

__all__ = ["parameter_tables"]


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, dict):
        return "{}" if not v else str(v)
    if isinstance(v, tuple):
        return "[]" if not v else str(list(v))
    return f"{v:g}" if isinstance(v, float) else str(v)


def parameter_tables() -> str:
    out = []
    for name in DEFAULT_ORDER:
        cls = FILTERS[name]
        out.append(f"### `{name}`\n")
        out.append("| parameter | default | allowed | live | meaning |")
        out.append("|---|---|---|---|---|")
        for p in cls.PARAMS:
            live = "offline only" if p.offline_only else ("yes" if p.live else "rebuild")
            out.append(f"| `{p.name}` | `{_value(p.default)}` | {p.allowed()} | {live} | {p.doc} |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """``python -m stream_filter.docgen.parameters [--write docs/FILTERS.md]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["--write"]:
        replace_block(Path(args[1]), "parameters", parameter_tables())
    else:
        sys.stdout.write(parameter_tables())
    return 0


if __name__ == "__main__":
    sys.exit(main())
