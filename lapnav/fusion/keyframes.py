"""Keyframe selection for localization: the images + poses of mapping frames that moved enough.

A tracked frame becomes a keyframe when it is the first one or when its pose differs from EVERY keyframe's by
more than ``min_translation`` (m) or ``min_rotation`` (rad): a camera that comes back over tissue it has seen (a
loop, an hour-long procedure) adds no keyframes there, so their number (and memory: one image each) grows with
the area covered, not with time. ``max_keyframes`` > 0 bounds memory (oldest first out).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..mapdir import Keyframe


def near_any(poses: np.ndarray, T: np.ndarray, max_translation: float, max_rotation: float) -> bool:
    """Whether some pose of ``poses`` (K,4,4) lies within ``max_translation`` (m) AND ``max_rotation`` (rad) of
    ``T`` (vectorised: one pass over the K poses)."""
    if not len(poses):
        return False
    T = np.asarray(T, float)
    d = np.linalg.norm(poses[:, :3, 3] - T[:3, 3], axis=1)
    tr = np.einsum("kij,ij->k", poses[:, :3, :3], T[:3, :3])  # trace(R_k^T R)
    ang = np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
    return bool(np.any((d <= max_translation) & (ang <= max_rotation)))


def mask_at(mask, shape) -> np.ndarray | None:
    """``mask`` (bool HxW) at ``shape`` (H, W): nearest when enlarging, a pixel masked when any of the pixels it
    covers is when shrinking (an instrument's edge is never dropped); None for None or an empty mask."""
    if mask is None or not np.any(mask):
        return None
    m = np.asarray(mask, bool)
    h, w = int(shape[0]), int(shape[1])
    if m.shape == (h, w):
        return m.copy()
    interp = cv2.INTER_NEAREST if m.shape[0] <= h else cv2.INTER_AREA
    return cv2.resize(m.astype(np.float32), (w, h), interpolation=interp) > 0


class KeyframeSelector:
    def __init__(self, min_translation: float, min_rotation: float, max_keyframes: int = 0):
        self.min_translation = float(min_translation)
        self.min_rotation = float(min_rotation)
        self.max_keyframes = int(max_keyframes)
        self.keyframes: list[Keyframe] = []
        self._poses = np.zeros((0, 4, 4))

    def reset(self) -> None:
        self.keyframes = []
        self._poses = np.zeros((0, 4, 4))

    def restore(self, keyframes: list[Keyframe]) -> None:
        """Start from the keyframes of a saved map (Fusion.load_map), as if they had been offered and kept."""
        self.keyframes = list(keyframes)
        self._poses = np.array([np.asarray(k.T_map_cam, float) for k in self.keyframes]).reshape(-1, 4, 4)

    def offer(self, stamp: float, T_map_cam: np.ndarray, image, mask=None) -> bool:
        """Keep the frame if it is far enough from every keyframe; returns whether it was kept. ``image``: the
        keyframe's image, or a function that makes it (called only when the frame is kept); ``mask``: the frame's
        ignored pixels (bool, any size: brought to the image's, a pixel masked when any grid pixel under it is),
        None = none."""
        if near_any(self._poses, T_map_cam, self.min_translation, self.min_rotation):
            return False
        T = np.array(T_map_cam, dtype=float)
        img = np.array(image() if callable(image) else image, copy=True)
        self.keyframes.append(Keyframe(float(stamp), T, img, mask_at(mask, img.shape[:2])))
        self._poses = np.concatenate([self._poses, T[None]])
        if self.max_keyframes > 0 and len(self.keyframes) > self.max_keyframes:
            del self.keyframes[0]
            self._poses = self._poses[1:]
        return True
