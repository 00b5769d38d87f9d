"""The 55-bone Unity ``HumanBodyBones`` skeleton (VMC's bone names) with a plausible adult rest pose.

Rest offsets are in metres, Unity coordinates (left-handed, Y up, Z forward; the character faces +Z, so
its left is −X), T-pose, identity local rotations — the VRM normalised pose VMC assumes.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from .pose import Skeleton

__all__ = ["HUMAN_BONES", "humanoid_skeleton", "HIPS_HEIGHT"]

HIPS_HEIGHT: Final = 0.95

_FINGERS: Final = {
    # name: (proximal offset from the hand, phalanx direction lengths)
    "Thumb": ((0.020, -0.012, 0.030), (0.035, 0.030)),
    "Index": ((0.080, 0.000, 0.030), (0.038, 0.026)),
    "Middle": ((0.085, 0.000, 0.010), (0.042, 0.028)),
    "Ring": ((0.080, 0.000, -0.010), (0.038, 0.026)),
    "Little": ((0.070, 0.000, -0.030), (0.030, 0.022)),
}


def _bones() -> list[tuple[str, str | None, tuple[float, float, float]]]:
    out: list[tuple[str, str | None, tuple[float, float, float]]] = [
        ("Hips", None, (0.0, 0.0, 0.0)),
        ("Spine", "Hips", (0.0, 0.10, 0.0)),
        ("Chest", "Spine", (0.0, 0.12, 0.0)),
        ("UpperChest", "Chest", (0.0, 0.12, 0.0)),
        ("Neck", "UpperChest", (0.0, 0.13, 0.0)),
        ("Head", "Neck", (0.0, 0.10, 0.0)),
        ("LeftEye", "Head", (-0.032, 0.07, 0.085)),
        ("RightEye", "Head", (0.032, 0.07, 0.085)),
        ("Jaw", "Head", (0.0, 0.01, 0.035)),
    ]
    for side, sx in (("Left", -1.0), ("Right", 1.0)):
        out += [
            (f"{side}UpperLeg", "Hips", (sx * 0.09, -0.05, 0.0)),
            (f"{side}LowerLeg", f"{side}UpperLeg", (0.0, -0.42, 0.0)),
            (f"{side}Foot", f"{side}LowerLeg", (0.0, -0.42, 0.0)),
            (f"{side}Toes", f"{side}Foot", (0.0, -0.06, 0.13)),
        ]
    for side, sx in (("Left", -1.0), ("Right", 1.0)):
        out += [
            (f"{side}Shoulder", "UpperChest", (sx * 0.03, 0.09, 0.0)),
            (f"{side}UpperArm", f"{side}Shoulder", (sx * 0.12, 0.0, 0.0)),
            (f"{side}LowerArm", f"{side}UpperArm", (sx * 0.27, 0.0, 0.0)),
            (f"{side}Hand", f"{side}LowerArm", (sx * 0.25, 0.0, 0.0)),
        ]
        for finger, ((px, py, pz), (l1, l2)) in _FINGERS.items():
            out += [
                (f"{side}{finger}Proximal", f"{side}Hand", (sx * px, py, pz)),
                (f"{side}{finger}Intermediate", f"{side}{finger}Proximal", (sx * l1, 0.0, 0.0)),
                (f"{side}{finger}Distal", f"{side}{finger}Intermediate", (sx * l2, 0.0, 0.0)),
            ]
    return out


_BONES = _bones()
HUMAN_BONES: Final = tuple(name for name, _, _ in _BONES)
assert len(HUMAN_BONES) == 55


def humanoid_skeleton(curves: tuple[str, ...] = (), has_positions: bool = False) -> Skeleton:
    """The 55-bone humanoid; ``curves`` names its blend shapes."""
    index = {name: i for i, name in enumerate(HUMAN_BONES)}
    parents = tuple(-1 if parent is None else index[parent] for _, parent, _ in _BONES)
    offsets = np.array([off for _, _, off in _BONES], dtype=np.float64)
    return Skeleton(HUMAN_BONES, parents, offsets, curves, has_positions, 1.0, 1, "unity")
