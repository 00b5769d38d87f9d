"""Motion quality of every preset on every CMU clip: the table in ``docs/QUALITY.md``.

``python -m stream_filter.quality --write docs/QUALITY.md`` rewrites the table (``make docs``); the test
suite recomputes it and checks the document still says the same, so the numbers in the docs are always
the code's.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from .bvh import read_bvh
from .config import load_config
from .docgen import replace_block
from .metrics import bone_length_error, foot_skate, forward_kinematics, jitter
from .offline import apply_clip

__all__ = ["QualityRow", "quality_rows", "markdown_table", "PRESETS"]

PRESETS = ("neutral", "subtle", "cartoony", "anime-on-twos")


@dataclass(frozen=True)
class QualityRow:
    clip: str
    preset: str
    bone_error: float
    skate_in: float
    skate_out: float
    jitter_ratio: float


def quality_rows(paths: Iterable[Path], presets: Iterable[str] = PRESETS) -> list[QualityRow]:
    rows = []
    presets = tuple(presets)
    for path in paths:
        clip = read_bvh(path)
        sk = clip.skeleton
        frames_in = clip.frames[1:]  # measured without the synthetic T-pose frame (data README)
        pos_in = forward_kinematics(frames_in)[0]
        skate_in = foot_skate(pos_in, sk, clip.fps)
        jit_in = jitter(pos_in, clip.fps, sk.unit_m)
        for preset in presets:
            out, _ = apply_clip(clip, load_config(preset=preset).chain)
            frames_out = out.frames[1:]
            pos_out = forward_kinematics(frames_out)[0]
            rows.append(QualityRow(
                clip=path.stem,
                preset=preset,
                bone_error=bone_length_error(frames_out, pos_out),
                skate_in=skate_in,
                skate_out=foot_skate(pos_out, sk, clip.fps),
                jitter_ratio=jitter(pos_out, clip.fps, sk.unit_m) / jit_in,
            ))
    return rows


def markdown_table(rows: list[QualityRow]) -> str:
    lines = [
        "| clip | preset | bone-length error | foot skate in | foot skate out | jitter out/in |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r.clip} | {r.preset} | {r.bone_error:.1e} | {r.skate_in:.3f} | {r.skate_out:.3f} | "
                     f"{r.jitter_ratio:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m stream_filter.quality [--write DOC] [MOCAP_DIR]``: print the table, or rewrite the
    generated block of ``DOC`` (docs/QUALITY.md) with it."""
    args = list(sys.argv[1:] if argv is None else argv)
    write = None
    if args[:1] == ["--write"]:
        write, args = Path(args[1]), args[2:]
    if args:
        root = Path(args[0])
    else:
        from bench.data import mocap_dir  # the checkout's helper that finds the shared clips

        root = mocap_dir()
    table = markdown_table(quality_rows(sorted(root.glob("*.bvh"))))
    if write is not None:
        replace_block(write, "quality-table", table)
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
