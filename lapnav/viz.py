"""Rerun recording of a run (.rrd file, no viewer, no network): camera images and depth, the camera path, the
surfel map, ground truth and localization queries. Open it later with the Rerun viewer of version 0.41.

Entity tree (``map`` = the reconstruction frame, camera axes right-down-forward)::

    map/camera                Transform3D T_map_cam per frame
    map/camera/left           Pinhole (rectified K), image (JPEG), depth (uint16 mm)
    map/trajectory            estimated camera path (line strip)
    map/surfels               the map's points (+ map/surfels/normals, a subsample of arrows)
    map/gt                    Transform3D T_map_world (once ``set_alignment`` is called; identity before)
    map/gt/points, map/gt/trajectory, map/gt/camera, map/gt/queries
    map/queries               localized query positions (green ok, red failed)

Each recorder owns its RecordingStream (never the global one), so several can write different files at once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from .camera import StereoCamera
from .geometry import inv_T

_OK, _FAIL, _EST, _GT = (40, 200, 60), (220, 40, 40), (40, 120, 230), (230, 60, 60)


def _pos(T) -> np.ndarray | None:
    if T is None:
        return None
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return T[:3, 3].copy() if np.all(np.isfinite(T)) else None


def _transform(T) -> rr.Transform3D:
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


class RerunRecorder:
    """Writes ``path_rrd``. ``jpeg_quality`` (1-100, None = raw RGB) keeps images small; ``max_map_points`` and
    ``max_normals`` cap what ``log_map`` writes (random subsets); ``normal_length`` in metres."""

    def __init__(
        self,
        path_rrd,
        app_id: str = "lapnav",
        jpeg_quality: int | None = 85,
        max_map_points: int = 1_000_000,
        max_normals: int = 3000,
        normal_length: float = 0.002,
    ):
        self.path = Path(path_rrd)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = jpeg_quality
        self.max_map_points, self.max_normals, self.normal_length = max_map_points, max_normals, normal_length
        self._rec = rr.RecordingStream(app_id)
        self._rec.save(str(self.path))
        self._rec.log("map", rr.ViewCoordinates.RDF, static=True)
        self._path: list[np.ndarray] = []
        self._gt_path: list[np.ndarray] = []
        self._q_est: list[np.ndarray] = []
        self._q_ok: list[bool] = []
        self._q_gt: list[np.ndarray] = []
        self._stamp_kind: str | None = None
        self._rng = np.random.default_rng(0)
        self._closed = False

    # --- set-up
    def log_camera(self, camera: StereoCamera) -> None:
        """Pinhole of the rectified left camera (static)."""
        pinhole = rr.Pinhole(
            image_from_camera=camera.K,
            resolution=[camera.width, camera.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.01,
        )
        self._rec.log("map/camera/left", pinhole, static=True)

    def set_alignment(self, T_world_map) -> None:
        """Places the ground truth (world frame) in the map frame with T_map_world (static)."""
        self._rec.log("map/gt", _transform(inv_T(np.asarray(T_world_map, dtype=np.float64))), static=True)

    # --- per frame
    def _set_time(self, index: int, stamp: float | None) -> None:
        self._rec.set_time("frame", sequence=int(index))
        if stamp is not None:
            if self._stamp_kind is None:
                self._stamp_kind = "timestamp" if stamp > 1e8 else "duration"  # ROS epoch time vs. relative
            self._rec.set_time("stamp", **{self._stamp_kind: float(stamp)})

    def log_frame(self, index: int, stamp: float | None, left_rgb, depth=None, T_map_cam=None, gt_T=None) -> None:
        """One frame: the rectified left image, the depth (metres, NaN = none), the estimated pose
        T_map_cam (None = not tracked) and the ground-truth pose T_world_cam."""
        self._set_time(index, stamp)
        img = rr.Image(np.ascontiguousarray(left_rgb))
        self._rec.log("map/camera/left/image", img.compress(self.jpeg_quality) if self.jpeg_quality else img)
        if depth is not None:
            d = np.asarray(depth, dtype=np.float32)
            mm = np.where(np.isfinite(d) & (d > 0), np.clip(d * 1000.0, 0, 65535), 0).astype(np.uint16)
            self._rec.log("map/camera/left/depth", rr.DepthImage(mm, meter=1000.0))
        p = _pos(T_map_cam)
        if p is not None:
            self._rec.log("map/camera", _transform(T_map_cam))
            self._path.append(p)
            self._rec.log("map/trajectory", rr.LineStrips3D([np.array(self._path)], colors=[_EST], radii=[0.0002]))
        elif T_map_cam is not None or index > 0:
            self._rec.log("map/log", rr.TextLog(f"frame {index}: no pose (tracking lost)", level="WARN"))
        g = _pos(gt_T)
        if g is not None:
            self._gt_path.append(g)
            self._rec.log("map/gt/camera", rr.Points3D([g], colors=[_GT], radii=[0.0008]))
            self._rec.log("map/gt/trajectory", rr.LineStrips3D([np.array(self._gt_path)], colors=[_GT], radii=[0.0002]))

    # --- clouds
    def _subset(self, n: int, cap: int) -> np.ndarray | slice:
        return slice(None) if n <= cap else np.sort(self._rng.choice(n, cap, replace=False))

    def log_map(self, points, colors=None, normals=None) -> None:
        """The surfel map (map frame, metres); colors (N,3) uint8 RGB; normals (N,3) unit vectors."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        sel = self._subset(len(pts), self.max_map_points)
        col = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)[sel]
        self._rec.log("map/surfels", rr.Points3D(pts[sel], colors=col, radii=[0.0003]))
        if normals is not None and len(pts):
            nrm = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
            s = self._subset(len(pts), self.max_normals)
            self._rec.log(
                "map/surfels/normals",
                rr.Arrows3D(origins=pts[s], vectors=nrm[s] * self.normal_length, colors=[(200, 200, 60)]),
            )

    def log_gt_points(self, points) -> None:
        """The ground-truth cloud (world frame, metres), static."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        sel = self._subset(len(pts), self.max_map_points)
        self._rec.log("map/gt/points", rr.Points3D(pts[sel], colors=[(180, 180, 180)], radii=[0.0002]), static=True)

    # --- localization
    def log_query(self, index: int, T_est=None, T_gt=None, ok: bool | None = None) -> None:
        """One localization query: estimate T_map_cam (None = failed), truth T_world_cam, success flag."""
        self._rec.reset_time()  # queries live on their own timeline only
        self._rec.set_time("query", sequence=int(index))
        p = _pos(T_est)
        ok = bool(p is not None) if ok is None else bool(ok)
        if p is not None:
            self._q_est.append(p)
            self._q_ok.append(ok)
            self._rec.log(
                "map/queries",
                rr.Points3D(np.array(self._q_est), radii=[0.0008], colors=[_OK if k else _FAIL for k in self._q_ok]),
            )
            self._rec.log("map/queries/current", _transform(T_est))
        g = _pos(T_gt)
        if g is not None:
            self._q_gt.append(g)
            self._rec.log("map/gt/queries", rr.Points3D(np.array(self._q_gt), colors=[_GT], radii=[0.0006]))
        if not ok:
            self._rec.log("map/log", rr.TextLog(f"query {index}: localization failed", level="WARN"))

    # --- end
    def close(self) -> None:
        """Flushes and closes the file (idempotent)."""
        if not self._closed:
            self._closed = True
            self._rec.flush()
            self._rec.disconnect()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
