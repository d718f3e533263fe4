"""Keyframe selection for localization: the images + poses of mapping frames that moved enough.

A tracked frame becomes a keyframe when it is the first one or when its pose differs from EVERY keyframe's by
more than ``min_translation`` (m) or ``min_rotation`` (rad): a camera that comes back over tissue it has seen (a
loop, an hour-long procedure) adds no keyframes there, so their number (and memory: one image each) grows with
the area covered, not with time. A camera that comes back does not come back to the same poses: its pose has
drifted, or was found again by relocalization, by a millimetre or two, and at a 1 mm spacing each pass over the
same tissue laid a new set of keyframes beside the old ones (a 120-frame loop replayed for 30 minutes: 43 -> 168
keyframes, ~0.8 MB each with the database's features). So keyframes older than ``revisit_after`` seconds (stamp
time) count as near within ``revisit_scale`` times the spacing: the first pass keeps the fine spacing, a revisit
adds keyframes only where it is that much further from what was mapped. Merging a map segment (``absorb``) adds
only its keyframes that are not near one of the map's by the same wider rule. ``max_keyframes`` > 0 bounds
memory (oldest first out).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..mapdir import Keyframe


def near_any(poses: np.ndarray, T: np.ndarray, max_translation, max_rotation) -> bool:
    """Whether some pose of ``poses`` (K,4,4) lies within ``max_translation`` (m) AND ``max_rotation`` (rad) of
    ``T`` (vectorised: one pass over the K poses; the bounds are scalars or one per pose)."""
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
    def __init__(
        self,
        min_translation: float,
        min_rotation: float,
        max_keyframes: int = 0,
        revisit_after: float = 0.0,
        revisit_scale: float = 1.0,
    ):
        self.min_translation = float(min_translation)
        self.min_rotation = float(min_rotation)
        self.max_keyframes = int(max_keyframes)
        self.revisit_after = float(revisit_after)  # s; 0 = every keyframe at the fine spacing
        self.revisit_scale = float(revisit_scale)
        self.keyframes: list[Keyframe] = []
        self._poses = np.zeros((0, 4, 4))
        self._stamps = np.zeros(0)

    def reset(self) -> None:
        self.keyframes = []
        self._poses = np.zeros((0, 4, 4))
        self._stamps = np.zeros(0)

    def restore(self, keyframes: list[Keyframe]) -> None:
        """Start from the keyframes of a saved map (Fusion.load_map), as if they had been offered and kept."""
        self.keyframes = list(keyframes)
        self._poses = np.array([np.asarray(k.T_map_cam, float) for k in self.keyframes]).reshape(-1, 4, 4)
        self._stamps = np.array([float(k.stamp) for k in self.keyframes], float)

    def _scale(self, stamp: float) -> np.ndarray:
        """Each keyframe's spacing factor for a frame at ``stamp``: ``revisit_scale`` when it is older than
        ``revisit_after``, else 1."""
        if self.revisit_after <= 0 or self.revisit_scale == 1.0:
            return np.ones(len(self._stamps))
        return np.where(float(stamp) - self._stamps > self.revisit_after, self.revisit_scale, 1.0)

    def near(self, stamp: float, T_map_cam: np.ndarray) -> bool:
        """Whether a frame at ``stamp`` and this pose is near a keyframe (no keyframe then)."""
        k = self._scale(stamp)
        return near_any(self._poses, T_map_cam, self.min_translation * k, self.min_rotation * k)

    def offer(self, stamp: float, T_map_cam: np.ndarray, image, mask=None) -> bool:
        """Keep the frame if it is far enough from every keyframe; returns whether it was kept. ``image``: the
        keyframe's image, or a function that makes it (called only when the frame is kept); ``mask``: the frame's
        ignored pixels (bool, any size: brought to the image's, a pixel masked when any grid pixel under it is),
        None = none."""
        if self.near(stamp, T_map_cam):
            return False
        T = np.array(T_map_cam, dtype=float)
        img = np.array(image() if callable(image) else image, copy=True)
        self._append(Keyframe(float(stamp), T, img, mask_at(mask, img.shape[:2])))
        return True

    def _append(self, kf: Keyframe) -> None:
        self.keyframes.append(kf)
        self._poses = np.concatenate([self._poses, np.asarray(kf.T_map_cam, float)[None]])
        self._stamps = np.append(self._stamps, float(kf.stamp))
        if self.max_keyframes > 0 and len(self.keyframes) > self.max_keyframes:
            del self.keyframes[0]
            self._poses, self._stamps = self._poses[1:], self._stamps[1:]

    def absorb(self, keyframes: list[Keyframe]) -> int:
        """A merged map segment's keyframes (already in this map's frame): each is added unless it is near one of
        this map's by the revisit spacing (``revisit_scale`` times the spacing: the same tissue seen at another
        time); then all are in stamp order. Returns how many were added."""
        k = self.revisit_scale if self.revisit_after > 0 else 1.0
        added = []
        for kf in keyframes:
            if not near_any(self._poses, kf.T_map_cam, self.min_translation * k, self.min_rotation * k):
                added.append(kf)
        if added:
            merged = sorted(self.keyframes + added, key=lambda kf: kf.stamp)
            self.restore(merged[-self.max_keyframes :] if self.max_keyframes > 0 else merged)
        return len(added)
