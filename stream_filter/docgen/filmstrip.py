"""Filmstrips: the input against every preset, front and side, a few frames of a take, as PNG.

The last row is cartoony as it was before issue 10 (``BEFORE``): the look the markers were made for.

``python -m stream_filter.docgen.filmstrip --write docs/filmstrips`` (``make docs``, with the ``docs`` extra:
matplotlib) renders one image per take — the walk, the run and the wave — with a row per preset and a
column per moment, each skeleton drawn pelvis-centred in the input's heading frame (so the figure stays
in place while the performer travels), the input's pose faint behind every preset's. People judge a look
by looking.

A red marker is drawn where, in that frame, a measure of QUALITY-MEASURES.md fails against the input's
same frame: **T** a forearm or hand point inside the torso radius (0.12·s) where the input's arm is not,
**H**/**F** a knee or elbow hyperextended (< −10°) or folded past its range where the input's is not,
**X** the ankles crossed where the input's are not, **L** a foot the input plants lifted out of contact.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from stream_filter.config import load_config
from stream_filter.offline.apply import apply_clip
from stream_filter.offline.bvh import read_bvh
from stream_filter.offline.measures import (
    FOLD_DEG,
    FOLD_MARGIN_DEG,
    FOOT_CONTACT_M,
    HINGES,
    HYPER_DEG,
    TORSO_CONTACT_M,
    BodyReference,
    Kinematics,
    _arm_points,
    _flexion,
    _point_segment_distance,
    body_reference,
)

__all__ = ["CLIPS", "PRESETS", "render", "frame_flags"]

F64 = NDArray[np.float64]
CLIPS: Final = ("cmu_07_01_walk", "cmu_09_01_run", "cmu_13_26_direct_traffic_wave")
PRESETS: Final = ("subtle", "cartoony", "anime-on-twos", "live")
MOMENTS: Final = 8
#: the last row: cartoony as it was before issue 10 (about the T-pose rest, no safety pass), to show what the
#: markers mark
BEFORE: Final = ("before", [
    "exaggerate.amount=1.3", "exaggerate.base='rest'", "exaggerate.max_angle_deg=170", "exaggerate.root_yaw=1",
    "exaggerate.joints={'@legs'=0.5}", "slow_in_out.amount=0.6", "slow_in_out.max_segment_ms=200",
    "cartoon.strength=0.8", "cartoon.sigma_ms=40", "cartoon.anticipation_ms=100", "cartoon.joints={'@legs'=0.3}",
    "overlap.delay_ms=10", "overlap.falloff=0.8", "overlap.joints={'@legs'=0.0}",
])


def frame_flags(ref: BodyReference, k: Kinematics) -> dict[str, NDArray[np.bool_]]:
    """Per frame, which measures the output ``k`` fails where the input ``ref`` does not (see the module
    docstring): ``{"T": (T,), "H": ..., "F": ..., "X": ..., "L": ...}``."""
    n = min(len(k), len(ref.k))
    ki = ref.k
    r = TORSO_CONTACT_M * ref.s

    def torso(kk: Kinematics) -> NDArray[np.bool_]:
        poly = np.stack([kk.pos[:n, j] for j in ref.rig.spine], axis=1)
        pts = np.concatenate([_arm_points(kk, s)[:n] for s in ("left", "right")], axis=1)
        d = _point_segment_distance(pts, poly[:, :-1], poly[:, 1:]).min(axis=(1, 2))
        return np.asarray(d < r)

    flags: dict[str, NDArray[np.bool_]] = {"T": torso(k) & ~torso(ki)}
    hyper = np.zeros(n, dtype=bool)
    fold = np.zeros(n, dtype=bool)
    for name, side, roles in HINGES:
        a_in = np.degrees(ref.flex_in[name][:n])
        a_out = np.degrees(_flexion(k, roles, side, ref.axes[name])[0][:n])
        limit = max(float(a_in.max()), FOLD_DEG) + FOLD_MARGIN_DEG
        hyper |= (a_out < HYPER_DEG) & ~(a_in < HYPER_DEG)
        fold |= (a_out > limit) & ~(a_in > limit)
    flags["H"], flags["F"] = hyper, fold

    def crossed(kk: Kinematics) -> NDArray[np.bool_]:
        v = kk.heading_frame(kk.at("left_foot")[:n] - kk.at("right_foot")[:n])
        return np.asarray(v @ ref.rig.left < 0.0)

    flags["X"] = crossed(k) & ~crossed(ki)
    h_out = np.stack([k.at(role)[:n] for role in ref.foot_roles], axis=1) @ k.up
    c_out = ref._per_foot(h_out < ref.floor + FOOT_CONTACT_M * ref.s)
    flags["L"] = np.asarray((ref.foot_contact_in[:n] & ~c_out).any(axis=1))
    return flags


def _bones(k: Kinematics, f: int, yaw: F64, pel: F64) -> F64:
    """Segments ``(B, 2, 3)`` of frame ``f``: pelvis-centred and in the input's heading frame."""
    sk = k.frames.layout.skeleton
    p = k.pos[f] - pel
    q = np.broadcast_to(yaw, (len(p), 4))
    from stream_filter import quat as Q

    p = Q.rotate(Q.conj(q), p)
    segs = [(p[sk.parents[j]], p[j]) for j in range(sk.n_joints) if sk.parents[j] >= 0]
    return np.array(segs)


def render(path: Path, out_png: Path, presets: Sequence[str] = PRESETS, moments: int = MOMENTS) -> list[str]:
    """Render one take's filmstrip; returns the failure markers drawn (``"preset frame letter"``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clip = read_bvh(path)
    ref = body_reference(clip.frames, clip.fps)
    outs: dict[str, Kinematics] = {"input": ref.k}
    chains = [(name, load_config(preset=name).chain) for name in presets]
    chains.append((BEFORE[0], load_config(preset="neutral", sets=BEFORE[1]).chain))
    for name, chain in chains:
        out, _ = apply_clip(clip, chain)
        start = 1 if ref.drop_first else 0
        outs[name] = Kinematics(out.frames[start:], ref.rig)
    n = len(ref.k)
    frames = np.linspace(n * 0.1, n * 0.9, moments).astype(int)
    rig = ref.rig
    up = int(np.argmax(np.abs(rig.up)))
    lat = int(np.argmax(np.abs(rig.left)))
    fwd = int(np.argmax(np.abs(rig.forward)))
    rows = list(outs)
    fig, axes = plt.subplots(2 * len(rows), moments, figsize=(1.3 * moments, 1.3 * 2 * len(rows)), dpi=72)
    drawn: list[str] = []
    flags = {name: frame_flags(ref, k) for name, k in outs.items() if name != "input"}
    pel_role = rig["pelvis"]
    for c_i, f in enumerate(frames):
        yaw = ref.k.yaw_q[f]
        pel = ref.k.pos[f, pel_role]
        base = _bones(ref.k, f, yaw, pel)
        for r_i, name in enumerate(rows):
            segs = _bones(outs[name], f, yaw, pel)
            for view, axis_h in (("front", lat), ("side", fwd)):
                ax: Any = axes[2 * r_i + (0 if view == "front" else 1), c_i]
                ax.set_xlim(-1.0, 1.0)
                ax.set_ylim(-1.1, 0.9)
                ax.set_aspect("equal")
                ax.set_xticks([])
                ax.set_yticks([])
                for spine in ax.spines.values():
                    spine.set_visible(False)
                if name != "input":
                    for a, b in base:
                        ax.plot([a[axis_h], b[axis_h]], [a[up], b[up]], color="0.8", lw=1.0)
                colour = "0.15" if name == "input" else "tab:blue"
                for a, b in segs:
                    ax.plot([a[axis_h], b[axis_h]], [a[up], b[up]], color=colour, lw=1.4)
                if c_i == 0:
                    ax.set_ylabel(f"{name}\n{view}", fontsize=7)
                if r_i == 0 and view == "front":
                    ax.set_title(f"{f / clip.fps:.2f} s", fontsize=7)
                if name != "input":
                    bad = [letter for letter, v in flags[name].items() if f < len(v) and v[f]]
                    if bad:
                        ax.text(0.95, 0.8, "".join(bad), color="red", fontsize=8, ha="right", weight="bold")
                        ax.plot([0.85], [0.72], "o", color="red", ms=4)
                        if view == "front":
                            drawn.append(f"{name} {f} {''.join(bad)}")
    fig.suptitle(f"{path.stem}: the input (dark) against every preset (blue, the input faint behind) and, last, "
                 "cartoony before issue 10\nred: a measure fails in that frame where the input's does not (T arm in "
                 "the torso, H/F knee or elbow hyperextended/folded, X ankles crossed, L a planted foot lifted)",
                 fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.98), pad=0.2)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=72)
    plt.close(fig)
    return drawn


def main(argv: list[str] | None = None) -> int:
    """``python -m stream_filter.docgen.filmstrip --write DIR [MOCAP_DIR]``: render the three filmstrips."""
    args = list(sys.argv[1:] if argv is None else argv)
    out_dir = Path("docs/filmstrips")
    if args[:1] == ["--write"]:
        out_dir, args = Path(args[1]), args[2:]
    if args:
        root = Path(args[0])
    else:
        from bench.data import mocap_dir

        root = mocap_dir()
    for stem in CLIPS:
        drawn = render(root / f"{stem}.bvh", out_dir / f"{stem}.png")
        print(f"{out_dir / (stem + '.png')}: {len(drawn)} frames marked" + (": " + "; ".join(drawn) if drawn else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
