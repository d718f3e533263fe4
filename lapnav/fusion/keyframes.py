"""Keyframe selection for localization: the images + poses of mapping frames that moved enough.

A tracked frame becomes a keyframe when it is the first one or when its pose differs from the last keyframe's by
more than ``min_translation`` (m) or ``min_rotation`` (rad). ``max_keyframes`` > 0 bounds memory (oldest first out).
"""
from __future__ import annotations

import numpy as np

from ..geometry import inv_T, rotation_angle
from ..mapdir import Keyframe


class KeyframeSelector:
    def __init__(self, min_translation: float, min_rotation: float, max_keyframes: int = 0):
        self.min_translation = float(min_translation)
        self.min_rotation = float(min_rotation)
        self.max_keyframes = int(max_keyframes)
        self.keyframes: list[Keyframe] = []

    def reset(self) -> None:
        self.keyframes = []

    def offer(self, stamp: float, T_map_cam: np.ndarray, image: np.ndarray) -> bool:
        """Keep the frame if it moved enough since the last keyframe; returns whether it was kept."""
        if self.keyframes:
            d = inv_T(self.keyframes[-1].T_map_cam) @ T_map_cam
            if np.linalg.norm(d[:3, 3]) <= self.min_translation and rotation_angle(d[:3, :3]) <= self.min_rotation:
                return False
        self.keyframes.append(Keyframe(float(stamp), np.array(T_map_cam, dtype=float), np.array(image, copy=True)))
        if self.max_keyframes > 0 and len(self.keyframes) > self.max_keyframes:
            del self.keyframes[0]
        return True
