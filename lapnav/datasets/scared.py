"""SCARED keyframe folders (MICCAI EndoVis 2019 "Stereo Correspondence And Reconstruction of Endoscopic Data").

Layout read (one keyframe, ``dataset_X/keyframe_Y/``)::

    endoscope_calibration.yaml   OpenCV FileStorage: M1 D1 M2 D2 R T (x_right = R x_left + T, T in mm)
    left_depth_map.tiff          optional: H x W x 3 float XYZ (mm) of the keyframe in its RAW left camera;
                                 pixel (u, v) holds the point seen at raw pixel (u, v); 0 or NaN = unknown
    Left_Image.png, Right_Image.png   the keyframe's raw stereo pair (used when there is no data/rgb.mp4)
    data/rgb.mp4                 optional: the raw stereo video, each frame left stacked over right (2H x W)
    data/frame_data.tar.gz       optional: frame_dataNNNNNN.json per video frame with "camera-pose" (4x4, mm)

Conventions (what the importer assumes and writes):

* Images go to the bag RAW (unrectified), with camera_info carrying D, and cv2.stereoRectify's R and P
  (``StereoCamera.from_calibration``, alpha configurable, T converted to metres): the rectify node rectifies.
* ``camera-pose`` C_i of frame i is read as the rigid transform that maps a point from the keyframe's raw left
  camera frame into frame i's raw left camera frame, ``x_i = C_i · x_kf`` (translation in mm).  This is how
  the SCARED organisers generated the per-frame ground truth (scene_points) from the keyframe cloud, and how
  public SCARED loaders use it (e.g. scared_toolkit's generate_sequence_dataset transforms the keyframe cloud
  by the pose; EndoSurf inverts it into a camera-to-world pose).  Frame 0 is the keyframe (C_0 ≈ I).
* ``world`` = the raw left camera frame of the first video frame (frame 0).  Then
  ``T_world_raw_i = C_0 · C_i⁻¹`` and, because everything downstream works in rectified coordinates, the GT
  pose written is that of the RECTIFIED left optical frame: ``T_world_rect_i = T_world_raw_i · [R1ᵀ 0; 0 1]``.
* ``/ground_truth/points`` = the keyframe's XYZ points in ``world`` (``C_0 · X_kf``, metres).
* ``/ground_truth/depth`` only on frame 0: the keyframe points rotated by R1, projected with P1, z-buffered to
  the nearest point per pixel (holes from the rectification's magnification filled from the organised map),
  metres, NaN unknown.  Later frames carry no GT depth (SCARED's interpolated per-frame maps are only as good
  as the kinematics; they are not imported).
* Stamps: ``index / fps`` with the video's frame rate (or ``fps`` given).
* A keyframe folder without data/rgb.mp4 gives one frame from Left_Image.png / Right_Image.png, pose
  ``[R1ᵀ 0; 0 1]`` (world = its raw left camera), GT depth and points from the TIFF when present.

Every problem with the input raises ``lapnav.errors.InputError`` with one line naming the file.
"""

from __future__ import annotations

import io
import json
import os
import re
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import StereoCamera
from ..errors import InputError
from ..frames import StereoFrame
from ..geometry import inv_T, make_T
from .calibration_io import SCARED_YAML, StereoCalibration, read_scared_calibration
from .gt_depth import xyz_map_to_rectified_depth
from .images import read_rgb

MM = 1e-3
DEPTH_TIFF = "left_depth_map.tiff"
VIDEO = Path("data") / "rgb.mp4"
FRAME_DATA = Path("data") / "frame_data.tar.gz"


@dataclass
class ScaredKeyframe:
    """An opened SCARED keyframe folder: calibration, rectified camera, GT, and where the frames come from."""

    root: Path
    calibration: StereoCalibration
    camera: StereoCamera
    image_size: tuple[int, int]  # (width, height) of one view
    poses_mm: dict[int, np.ndarray] = field(default_factory=dict)  # frame id -> camera-pose C_i (4x4, mm)
    xyz_m: np.ndarray | None = None  # keyframe point map (H, W, 3), metres, NaN unknown
    video: Path | None = None
    num_video_frames: int = 0
    fps: float = 25.0

    @property
    def T_kf0(self) -> np.ndarray:
        """C_0 in metres: keyframe raw left camera -> world (frame 0's raw left camera)."""
        return _pose_m(self.poses_mm[0]) if 0 in self.poses_mm else np.eye(4)

    @property
    def T_raw_rect(self) -> np.ndarray:
        """[R1ᵀ 0; 0 1]: rectified left optical frame -> raw left camera frame."""
        return make_T(self.camera.left.R.T)

    def gt_points_world(self) -> np.ndarray | None:
        """The keyframe's valid XYZ points in ``world`` (N, 3) float32, metres."""
        if self.xyz_m is None:
            return None
        p = self.xyz_m.reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        T = self.T_kf0
        return (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

    def gt_depth0(self) -> np.ndarray | None:
        """Rectified-view GT depth of frame 0 (H, W) float32 metres, NaN unknown."""
        if self.xyz_m is None:
            return None
        return xyz_map_to_rectified_depth(self.xyz_m, self.camera.left, T_raw=self.T_kf0)

    def gt_pose(self, frame_id: int) -> np.ndarray | None:
        """T_world_rect of frame ``frame_id`` (4x4, metres) or None when frame_data has no pose for it."""
        if self.video is None:  # single keyframe: world = its raw left camera
            return self.T_raw_rect
        C = self.poses_mm.get(frame_id)
        if C is None:
            return None
        return self.T_kf0 @ inv_T(_pose_m(C)) @ self.T_raw_rect

    @property
    def num_frames(self) -> int:
        return self.num_video_frames if self.video is not None else 1

    def frames(self, max_frames: int | None = None, stride: int = 1) -> Iterator[StereoFrame]:
        """StereoFrames (RGB, raw) lazily: every ``stride``-th video frame from frame 0, at most ``max_frames``."""
        if stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise InputError(f"max-frames must be >= 1, got {max_frames}")
        if self.video is None:
            left, right = (
                read_rgb(self.root / n, self.image_size, "the left image")
                for n in ("Left_Image.png", "Right_Image.png")
            )
            yield StereoFrame(0.0, left, right, self.gt_pose(0), self.gt_depth0(), 0)
            return
        cap = cv2.VideoCapture(str(self.video))
        if not cap.isOpened():
            raise InputError(f"{self.video}: cannot open the video")
        n_out = 0
        try:
            i = 0
            while max_frames is None or n_out < max_frames:
                ok, bgr = cap.read() if i % stride == 0 else (cap.grab(), None)
                if not ok:
                    break
                if bgr is not None:
                    left, right = split_stacked(bgr, self.video)
                    yield StereoFrame(
                        i / self.fps, left, right, self.gt_pose(i), self.gt_depth0() if i == 0 else None, n_out
                    )
                    n_out += 1
                i += 1
        finally:
            cap.release()
        if n_out == 0:
            raise InputError(f"{self.video}: no frame could be decoded")


def open_keyframe(root: str | os.PathLike, alpha: float = 0.0, fps: float | None = None) -> ScaredKeyframe:
    """Check and open a SCARED keyframe folder (reads calibration, poses and the GT TIFF; not the video)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: keyframe folder not found")
    calib = read_scared_calibration(root / SCARED_YAML) if (root / SCARED_YAML).is_file() else None
    if calib is None:
        raise InputError(f"{root / SCARED_YAML}: calibration file not found")
    video = root / VIDEO if (root / VIDEO).is_file() else None
    n_video, video_fps = 0, 25.0
    if video is not None:
        cap = cv2.VideoCapture(str(video))
        try:
            if not cap.isOpened():
                raise InputError(f"{video}: cannot open the video")
            w, h2 = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            n_video = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            video_fps = float(cap.get(cv2.CAP_PROP_FPS)) or 25.0
        finally:
            cap.release()
        if w <= 0 or h2 <= 0 or h2 % 2:
            raise InputError(f"{video}: frame size {w}x{h2} is not two stacked views (even height expected)")
        size = (w, h2 // 2)
    else:
        missing = [n for n in ("Left_Image.png", "Right_Image.png") if not (root / n).is_file()]
        if missing:
            raise InputError(f"{root / missing[0]}: not found (and no {VIDEO}): nothing to import")
        img = cv2.imread(str(root / "Left_Image.png"), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{root / 'Left_Image.png'}: not a readable image")
        size = (img.shape[1], img.shape[0])
    try:
        camera = calib.camera(size, alpha)
    except InputError as e:
        raise InputError(f"{root / SCARED_YAML}: {e}") from None
    poses = read_frame_data(root / FRAME_DATA) if (root / FRAME_DATA).is_file() else {}
    xyz = read_xyz_tiff(root / DEPTH_TIFF, size) if (root / DEPTH_TIFF).is_file() else None
    return ScaredKeyframe(root, calib, camera, size, poses, xyz, video, n_video, float(fps or video_fps))


def read_frame_data(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """frame_data.tar.gz -> {frame id: camera-pose 4x4 (mm)}; the id is the number in the member's name."""
    path = Path(path)
    poses: dict[int, np.ndarray] = {}
    try:
        with tarfile.open(path, "r:*") as tar:
            for m in tar:
                if not m.isfile() or not m.name.lower().endswith(".json"):
                    continue
                digits = re.findall(r"\d+", Path(m.name).stem)
                if not digits:
                    raise InputError(f"{path}: member {m.name} has no frame number in its name")
                f = tar.extractfile(m)
                try:
                    doc = json.load(io.TextIOWrapper(f, "utf-8"))
                    C = np.asarray(doc["camera-pose"], dtype=float)
                except (ValueError, KeyError, TypeError) as e:
                    raise InputError(f'{path}: {m.name}: no readable 4x4 "camera-pose" ({e})') from None
                if C.shape == (3, 4):
                    C = np.vstack([C, [0, 0, 0, 1]])
                if C.shape != (4, 4) or not np.all(np.isfinite(C)):
                    raise InputError(f"{path}: {m.name}: camera-pose is not a finite 4x4 matrix")
                R = C[:3, :3]
                if not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
                    raise InputError(f"{path}: {m.name}: camera-pose rotation is not orthonormal")
                poses[int(digits[-1])] = C
    except (tarfile.TarError, OSError, EOFError) as e:
        raise InputError(f"{path}: not a readable tar archive ({e})") from None
    if not poses:
        raise InputError(f"{path}: holds no frame_data*.json")
    return poses


def read_xyz_tiff(path: str | os.PathLike, size: tuple[int, int]) -> np.ndarray:
    """left_depth_map.tiff -> (H, W, 3) float64 metres, NaN unknown (zero vectors and non-finite = unknown)."""
    import tifffile

    path = Path(path)
    try:
        xyz = np.asarray(tifffile.imread(str(path)), dtype=np.float64)
    except Exception as e:  # noqa: BLE001 - tifffile raises many types for a corrupt file
        raise InputError(
            f"{path}: not a readable TIFF ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from None
    w, h = size
    if xyz.ndim == 3 and xyz.shape[0] == 3 and xyz.shape[1:] == (h, w):
        xyz = np.moveaxis(xyz, 0, -1)  # planar storage
    if xyz.shape != (h, w, 3):
        raise InputError(
            f"{path}: expected an {h}x{w}x3 XYZ point map matching the {w}x{h} left image, got shape {xyz.shape}"
        )
    bad = ~np.all(np.isfinite(xyz), axis=2) | np.all(xyz == 0, axis=2) | ~(xyz[..., 2] > 0)
    xyz = xyz * MM
    xyz[bad] = np.nan
    return xyz


def split_stacked(bgr: np.ndarray, where: Path | str = "video") -> tuple[np.ndarray, np.ndarray]:
    """A left-over-right stacked BGR frame -> (left RGB, right RGB)."""
    h = bgr.shape[0]
    if h % 2:
        raise InputError(f"{where}: frame height {h} is odd: not two stacked views")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    return np.ascontiguousarray(rgb[: h // 2]), np.ascontiguousarray(rgb[h // 2 :])


def _pose_m(C_mm: np.ndarray) -> np.ndarray:
    T = np.array(C_mm, dtype=float)
    T[:3, 3] *= MM
    return T
