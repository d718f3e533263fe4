"""A still camera reports a still pose: the pose hold.

Frame-to-model tracking of a camera that does not move still gives a pose that moves: depth noise, and tissue that
breathes or beats under a still camera, move each frame's estimate by a few to tens of micrometres, and summed
over a clip that is a camera path of millimetres for a camera that stood still. The hold tells the two apart by
what the estimates do over a window, not frame by frame:

* **still**: every tracked pose of the last ``hold_window`` seconds (at least ``MIN_POSES`` of them) lies within
  ``hold_radius`` (position) and ``hold_angle`` (orientation) of their mean. The reported pose is then the
  *anchor*, that mean, and stays it while the estimates stay within the same bounds of it;
* **drifting**: an estimate farther from the anchor than the bounds drags the anchor along, just enough that the
  estimate is on the bounds again (slow drift is followed without a jump, the wobble on it is not);
* **moving**: an estimate farther from the anchor than the bounds, when the estimates moved more than twice the
  bounds within the window, releases the hold; from it on the estimate is reported as it is, until a new window
  is still.

So a reported pose is never farther than ``hold_radius`` / ``hold_angle`` from the tracker's own estimate (the
offset is in every result: ``TrackResult.hold_offset``), a moving camera (at more than ``2 x hold_radius /
hold_window``, 0.5 mm/s by default) is released within a window of starting to move, and a still one reports
no motion at all. Only the reported
pose is held: the tracker, the map and its keyframes keep the estimates. A discontinuity (a relocalization, a
new map or segment, a lost frame) starts the window again.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import rotation_angle

MIN_POSES = 5  # a window must hold this many tracked poses before it can be still


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """The chordal mean of a few nearby poses: mean position, mean rotation projected back onto SO(3)."""
    T = np.eye(4)
    T[:3, 3] = np.mean([t[:3, 3] for t in Ts], axis=0)
    U, _, Vt = np.linalg.svd(np.sum([t[:3, :3] for t in Ts], axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    return T


class PoseHold:
    """The hold of one tracker's reported poses, by ``cfg`` (a StillnessConfig, read at every pose: a running
    node's parameter changes apply at once): ``hold_window`` s (0 disables it: every estimate reported as it is),
    ``hold_radius`` m, ``hold_angle`` degrees."""

    def __init__(self, cfg):
        self.cfg = cfg
        self._poses: deque[tuple[float, np.ndarray]] = deque()
        self.anchor: np.ndarray | None = None
        self._last_stamp: float | None = None

    @property
    def window(self) -> float:
        return float(self.cfg.hold_window)

    @property
    def enabled(self) -> bool:
        return self.window > 0

    @property
    def held(self) -> bool:
        return self.anchor is not None

    def reset(self) -> None:
        """A discontinuity: the next poses start a new window."""
        self._poses.clear()
        self.anchor = None
        self._last_stamp = None

    def _near(self, a: np.ndarray, b: np.ndarray) -> bool:
        return (
            np.linalg.norm(a[:3, 3] - b[:3, 3]) <= self.cfg.hold_radius
            and np.degrees(rotation_angle(a[:3, :3].T @ b[:3, :3])) <= self.cfg.hold_angle
        )

    def _still(self) -> np.ndarray | None:
        """The window's mean when the window is long and every pose in it is near the mean, else None."""
        if len(self._poses) < MIN_POSES or self._poses[-1][0] - self._poses[0][0] < self.window * 0.999:
            return None
        mean = _mean_pose([T for _, T in self._poses])
        return mean if all(self._near(T, mean) for _, T in self._poses) else None

    def _moved(self) -> bool:
        """The estimates moved more than twice the bounds within the window: a camera that moves."""
        c = self.cfg
        first, last = self._poses[0][1], self._poses[-1][1]
        dist = np.linalg.norm(last[:3, 3] - first[:3, 3])
        return dist > 2 * c.hold_radius or np.degrees(rotation_angle(first[:3, :3].T @ last[:3, :3])) > 2 * c.hold_angle

    def _follow(self, T: np.ndarray) -> None:
        """Move the anchor just enough towards ``T`` that ``T`` lies on the bounds again (the anchor is dragged,
        it does not jump: slow drift such as a breathing leak is followed, its wobble within the bounds not)."""
        c, A = self.cfg, self.anchor
        d = T[:3, 3] - A[:3, 3]
        n = np.linalg.norm(d)
        if n > c.hold_radius:
            A[:3, 3] += d * (1.0 - c.hold_radius / n)
        w = Rotation.from_matrix(A[:3, :3].T @ T[:3, :3]).as_rotvec()
        th = np.degrees(np.linalg.norm(w))
        if th > c.hold_angle:
            A[:3, :3] = A[:3, :3] @ Rotation.from_rotvec(w * (1.0 - c.hold_angle / th)).as_matrix()

    def report(self, stamp: float, T: np.ndarray) -> np.ndarray:
        """The pose to report for the estimate ``T`` (4x4) of ``stamp`` (s). Estimates come in stamp order; one
        older than the last one is reported against the hold as it stands, without entering the window."""
        T = np.asarray(T, dtype=float)
        if not self.enabled:
            self.reset()
            return T
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return self.anchor.copy() if self.anchor is not None and self._near(T, self.anchor) else T
        self._last_stamp = float(stamp)
        self._poses.append((float(stamp), T.copy()))
        while self._poses and self._poses[0][0] < stamp - self.window:
            self._poses.popleft()
        if self.anchor is None:
            self.anchor = self._still()
        elif not self._near(T, self.anchor):
            if self._moved():
                self.anchor = None  # the camera moves: released, the estimate from now on
            else:
                self._follow(T)
        return T if self.anchor is None else self.anchor.copy()
