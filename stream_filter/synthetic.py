"""A built-in synthetic performer: a procedural walk with a periodic wave, on the 55-bone humanoid.

It lets the demo, the benchmark and tests run with nothing else installed. The motion is a pure
function of the frame index (deterministic, seeded jitter), so any frame can be generated at any time:
walking in place with hip sway, counter-swinging arms, a right-hand wave for three of every seven
seconds, a head that follows, curling fingers, blinks and a talking mouth (``Blink``/``A`` blend shapes),
plus a little capture-like noise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import quat as Q
from .humanoid import HIPS_HEIGHT, humanoid_skeleton
from .pose import FrameBlock, Layout

__all__ = ["SyntheticPerformer", "CURVES"]

F64 = NDArray[np.float64]
CURVES = ("Blink", "A")


def _smoothstep(x: F64) -> F64:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class SyntheticPerformer:
    """Frames of a procedural performance at ``fps``; ``frames(start, n)`` is deterministic."""

    def __init__(self, fps: float = 60.0, seed: int = 7, noise_deg: float = 0.3, with_curves: bool = True,
                 has_positions: bool = False) -> None:
        self.fps = float(fps)
        self.skeleton = humanoid_skeleton(CURVES if with_curves else (), has_positions)
        self.layout = Layout(self.skeleton)
        self.noise = np.radians(noise_deg)
        self.seed = seed
        self._idx = {n: i for i, n in enumerate(self.skeleton.names)}

    def _angles(self, t: F64) -> dict[str, tuple[F64, F64, F64]]:
        """Per-joint (pitch X, yaw Y, roll Z) in radians at times ``t``."""
        z = np.zeros_like(t)
        phase = 2.0 * np.pi * 0.9 * t
        wave_env = _smoothstep((np.mod(t, 7.0) - 3.5) / 0.6) * _smoothstep((7.0 - np.mod(t, 7.0)) / 0.6)
        wave = np.sin(2.0 * np.pi * 2.2 * t)
        d = np.radians
        ang: dict[str, tuple[F64, F64, F64]] = {
            "Hips": (d(2.0) * np.sin(2 * phase), d(6.0) * np.sin(phase), d(3.0) * np.sin(phase)),
            "Spine": (d(3.0) * np.sin(2 * phase), d(-4.0) * np.sin(phase), z),
            "Chest": (z, d(-4.0) * np.sin(phase), d(-2.0) * np.sin(phase)),
            "UpperChest": (z, d(-3.0) * np.sin(phase), z),
            "Neck": (d(4.0) * np.sin(0.5 * phase), d(10.0) * wave_env, z),
            "Head": (d(6.0) * np.sin(0.5 * phase + 1.0), d(8.0) * np.sin(0.23 * phase) + d(10.0) * wave_env, z),
            "Jaw": (d(8.0) * np.maximum(0.0, np.sin(2.0 * np.pi * 3.1 * t)), z, z),
        }
        for side, s in (("Left", 1.0), ("Right", -1.0)):
            swing = s * np.sin(phase)
            knee = np.maximum(0.0, np.sin(phase * 1.0 + s * np.pi / 2))
            ang[f"{side}UpperLeg"] = (d(-25.0) * swing, z, d(-2.0) * s)
            ang[f"{side}LowerLeg"] = (d(8.0) + d(45.0) * knee, z, z)
            ang[f"{side}Foot"] = (d(-10.0) * swing - d(10.0) * knee, z, z)
            ang[f"{side}Toes"] = (d(15.0) * knee, z, z)
            ang[f"{side}Shoulder"] = (z, z, d(4.0) * s * np.sin(phase))
            down = d(72.0) * s  # arms down from the T-pose
            ang[f"{side}UpperArm"] = (d(20.0) * swing, z, down)
            ang[f"{side}LowerArm"] = (z, d(-25.0) * s - d(10.0) * s * np.sin(phase), z)
            ang[f"{side}Hand"] = (d(5.0) * np.sin(phase), z, d(8.0) * s * np.sin(phase + 0.5))
            curl = d(25.0) + d(15.0) * np.sin(2 * np.pi * 0.35 * t + (0.0 if s > 0 else 1.0))
            for finger in ("Index", "Middle", "Ring", "Little"):
                for part in ("Proximal", "Intermediate", "Distal"):
                    ang[f"{side}{finger}{part}"] = (z, z, s * curl)
            for part in ("Proximal", "Intermediate", "Distal"):
                ang[f"{side}Thumb{part}"] = (z, s * 0.5 * curl, z)
        # the wave: right upper arm up and out, forearm swinging
        ua = ang["RightUpperArm"]
        ang["RightUpperArm"] = (ua[0] * (1 - wave_env), ua[1], ua[2] * (1 - wave_env) + d(60.0) * wave_env)
        ang["RightLowerArm"] = (ang["RightLowerArm"][0], ang["RightLowerArm"][1] * (1 - wave_env) - d(80.0) * wave_env,
                                d(30.0) * wave * wave_env)
        ang["RightHand"] = (ang["RightHand"][0], ang["RightHand"][1], ang["RightHand"][2] + d(15.0) * wave * wave_env)
        return ang

    def frames(self, start: int, n: int) -> FrameBlock:
        """Frames ``start .. start + n - 1`` (capture time ``index / fps``)."""
        idx = np.arange(start, start + n)
        t = idx / self.fps
        sk = self.skeleton
        j = sk.n_joints
        euler = np.zeros((n, j, 3))
        for name, (x, y, zr) in self._angles(t).items():
            k = self._idx[name]
            euler[:, k, 0], euler[:, k, 1], euler[:, k, 2] = y, x, zr
        if self.noise:
            # deterministic per-frame jitter: a hash of (frame, joint, axis) through a sine
            h = np.sin(idx[:, None, None] * 12.9898 + np.arange(j)[None, :, None] * 78.233
                       + np.arange(3)[None, None, :] * 37.719) * 43758.5453
            euler += (h - np.floor(h) - 0.5) * 2.0 * self.noise
        rot = Q.from_euler(euler, "YXZ")
        phase = 2.0 * np.pi * 0.9 * t
        root = np.stack([0.03 * np.sin(phase), HIPS_HEIGHT + 0.02 * np.cos(2 * phase), 0.04 * np.sin(0.21 * t)],
                        axis=1)
        curves = None
        if sk.curve_names:
            blink_phase = np.mod(t, 4.3)
            blink = np.clip(1.0 - np.abs(blink_phase - 2.0) / 0.08, 0.0, 1.0)
            mouth = np.clip(0.5 + 0.5 * np.sin(2 * np.pi * 3.1 * t) * np.sin(2 * np.pi * 0.4 * t), 0.0, 1.0)
            curves = np.stack([blink, mouth], axis=1)
        return FrameBlock.from_arrays(self.layout, t, root, rot, None, curves)

    def clip(self, seconds: float) -> FrameBlock:
        return self.frames(0, round(seconds * self.fps))
