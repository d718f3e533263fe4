"""Stereo camera model in ROS CameraInfo terms (K, D, R, P per camera; baseline from the right P).

All lengths in metres. ``P`` of the left camera holds the rectified intrinsics used by every later stage;
``right.P[0, 3] = -fx * B``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .errors import InputError


def _check_intrinsics(name: str, M: np.ndarray) -> None:
    """Name what is wrong with a K (3x3) or P (3x4): focal length, principal point or another entry."""
    fx, fy, cx, cy = M[0, 0], M[1, 1], M[0, 2], M[1, 2]
    if not (np.isfinite(fx) and np.isfinite(fy)) or fx <= 0 or fy <= 0:
        raise InputError(f"camera {name} has a zero or invalid focal length (fx {fx}, fy {fy})")
    if not (np.isfinite(cx) and np.isfinite(cy)):
        raise InputError(f"camera {name} has an invalid principal point (cx {cx}, cy {cy})")
    if not np.all(np.isfinite(M)):
        raise InputError(f"camera {name} has a non-finite entry")


@dataclass
class CameraModel:
    width: int
    height: int
    K: np.ndarray  # 3x3 raw intrinsics
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))  # plumb_bob (k1 k2 t1 t2 k3)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))  # rectification rotation
    P: np.ndarray | None = None  # 3x4 rectified projection; defaults to [K | 0]
    distortion_model: str = "plumb_bob"
    frame_id: str = "left_camera_optical_frame"

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.D = np.asarray(self.D, dtype=float).reshape(-1)
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.P = (
            np.hstack([self.K, np.zeros((3, 1))]) if self.P is None else np.asarray(self.P, dtype=float).reshape(3, 4)
        )
        self.width, self.height = int(self.width), int(self.height)
        self.validate()

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera size must be positive, got {self.width}x{self.height}")
        for name, M in (("K", self.K), ("P", self.P)):
            _check_intrinsics(name, M)

    @property
    def is_rectified(self) -> bool:
        """True when images are already rectified: no distortion, R = I and P's intrinsics = K."""
        return bool(
            np.allclose(self.D, 0)
            and np.allclose(self.R, np.eye(3))
            and np.allclose(self.P[:3, :3], self.K, rtol=1e-6, atol=1e-6)
        )

    @property
    def K_rect(self) -> np.ndarray:
        return self.P[:3, :3].copy()

    def scaled(self, sx: float, sy: float | None = None) -> CameraModel:
        """The same camera for images resized by (sx, sy)."""
        sy = sx if sy is None else sy
        S = np.diag([sx, sy, 1.0])
        return replace(
            self,
            width=int(round(self.width * sx)),
            height=int(round(self.height * sy)),
            K=S @ self.K,
            P=S @ self.P,
            D=self.D.copy(),
            R=self.R.copy(),
        )

    def resized(self, width: int, height: int) -> CameraModel:
        """The camera of its images resized to ``width`` x ``height`` with OpenCV's convention (pixel centres map
        as x' = (x + 0.5) * s - 0.5, so the principal point moves by half a pixel's scale too; ``scaled``
        scales it only). The right camera's P[0, 3] = -fx*B scales with fx."""
        sx, sy = width / self.width, height / self.height
        S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        P = self.P.copy()
        P[:3, :3] = S @ self.P[:3, :3]
        P[:2, 3] = P[:2, 3] * np.array([sx, sy])
        return replace(self, width=int(width), height=int(height), K=S @ self.K, P=P, D=self.D.copy(), R=self.R.copy())

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "D": self.D.tolist(),
            "R": self.R.tolist(),
            "P": self.P.tolist(),
            "distortion_model": self.distortion_model,
            "frame_id": self.frame_id,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        return cls(
            width=d["width"],
            height=d["height"],
            K=d["K"],
            D=d.get("D", np.zeros(5)),
            R=d.get("R", np.eye(3)),
            P=d.get("P"),
            distortion_model=d.get("distortion_model", "plumb_bob"),
            frame_id=d.get("frame_id", "left_camera_optical_frame"),
        )


@dataclass
class StereoCamera:
    left: CameraModel
    right: CameraModel | None = None

    # --- rectified geometry (what depth, fusion and localization use) ---
    @property
    def width(self) -> int:
        return self.left.width

    @property
    def height(self) -> int:
        return self.left.height

    @property
    def K(self) -> np.ndarray:
        """Rectified left intrinsics (3x3, from the left P)."""
        return self.left.K_rect

    @property
    def fx(self) -> float:
        return float(self.left.P[0, 0])

    @property
    def fy(self) -> float:
        return float(self.left.P[1, 1])

    @property
    def cx(self) -> float:
        return float(self.left.P[0, 2])

    @property
    def cy(self) -> float:
        return float(self.left.P[1, 2])

    @property
    def baseline(self) -> float:
        """Baseline B in metres from the right P (P[0,3] = -fx*B); raises when there is no right camera."""
        if self.right is None:
            raise InputError("no right camera_info: the stereo baseline is unknown")
        b = -float(self.right.P[0, 3]) / float(self.right.P[0, 0])
        if not b > 0:
            raise InputError(f"right camera_info P[0,3] gives a non-positive baseline ({b})")
        return b

    @property
    def is_rectified(self) -> bool:
        return self.left.is_rectified and (self.right is None or self.right.is_rectified)

    def disparity_range(self, z_min: float, z_max: float) -> tuple[float, float]:
        """Disparity interval (px) of depths [z_min, z_max] (metres)."""
        fb = self.fx * self.baseline
        return fb / z_max, fb / z_min

    def disparity_to_depth(self, disparity: np.ndarray) -> np.ndarray:
        """Depth (metres, float32, NaN where disparity <= 0 or not finite)."""
        d = np.asarray(disparity, dtype=np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(self.fx * self.baseline) / d
        z[~(d > 0) | ~np.isfinite(d)] = np.nan
        return z

    def depth_to_disparity(self, depth: np.ndarray) -> np.ndarray:
        z = np.asarray(depth, dtype=np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.float32(self.fx * self.baseline) / z
        d[~np.isfinite(d) | ~(z > 0)] = 0.0
        return d

    def rectified_view(self) -> StereoCamera:
        """The camera of the rectified images: D=0, R=I, K=P[:3,:3], same P (what depth/fusion use)."""

        def rect(c: CameraModel | None):
            if c is None:
                return None
            return CameraModel(c.width, c.height, c.P[:3, :3], np.zeros(5), np.eye(3), c.P.copy(), frame_id=c.frame_id)

        return StereoCamera(rect(self.left), rect(self.right))

    def scaled(self, sx: float, sy: float | None = None) -> StereoCamera:
        return StereoCamera(self.left.scaled(sx, sy), None if self.right is None else self.right.scaled(sx, sy))

    def resized(self, width: int, height: int) -> StereoCamera:
        """The rig of its images resized to ``width`` x ``height`` (CameraModel.resized)."""
        return StereoCamera(
            self.left.resized(width, height), None if self.right is None else self.right.resized(width, height)
        )

    def rectify_maps(self):
        """cv2.remap tables ((map1x, map1y), (map2x, map2y)) from raw to rectified images."""
        if self.right is None:
            raise InputError("rectification needs both camera_infos")
        out = []
        for cam in (self.left, self.right):
            out.append(cv2.initUndistortRectifyMap(cam.K, cam.D, cam.R, cam.P, (cam.width, cam.height), cv2.CV_32FC1))
        return tuple(out)

    @classmethod
    def from_calibration(cls, M1, D1, M2, D2, R, T, size: tuple[int, int], alpha: float = 0.0) -> StereoCamera:
        """Stereo calibration (OpenCV convention: x_right = R x_left + T, T in metres) -> rectified model
        with cv2.stereoRectify's R1, R2, P1, P2 (CALIB_ZERO_DISPARITY)."""
        M1, M2 = np.asarray(M1, float).reshape(3, 3), np.asarray(M2, float).reshape(3, 3)
        D1, D2 = np.asarray(D1, float).reshape(-1), np.asarray(D2, float).reshape(-1)
        R, T = np.asarray(R, float).reshape(3, 3), np.asarray(T, float).reshape(3)
        w, h = int(size[0]), int(size[1])
        R1, R2, P1, P2, _Q, _r1, _r2 = cv2.stereoRectify(
            M1, D1, M2, D2, (w, h), R, T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
        )
        left = CameraModel(w, h, M1, D1, R1, P1, frame_id="left_camera_optical_frame")
        right = CameraModel(w, h, M2, D2, R2, P2, frame_id="right_camera_optical_frame")
        return cls(left, right)

    @classmethod
    def rectified(
        cls, width: int, height: int, fx: float, fy: float, cx: float, cy: float, baseline: float
    ) -> StereoCamera:
        """An ideal, already rectified rig (D=0, R=I)."""
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        P2 = np.hstack([K, np.array([[-fx * baseline], [0], [0]])])
        return cls(
            CameraModel(width, height, K), CameraModel(width, height, K, P=P2, frame_id="right_camera_optical_frame")
        )

    def to_dict(self) -> dict:
        return {"left": self.left.to_dict(), "right": None if self.right is None else self.right.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> StereoCamera:
        return cls(
            CameraModel.from_dict(d["left"]), None if d.get("right") is None else CameraModel.from_dict(d["right"])
        )
