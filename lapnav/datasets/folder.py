"""Ex-vivo style stereo folders (calibrated laparoscope on a robot, structured-light ground truth).

Layout of DIR (only left/, right/ and a calibration are required)::

    left/, right/        the RAW stereo images, png/jpg/jpeg/bmp/tif, paired in sorted-name order (equal counts)
    calibration          endoscope_calibration.yaml (or calibration.yaml): SCARED-style OpenCV YAML, M1 D1 M2 D2
                         R T with T in mm (what `lapnav calibrate` writes); or left.yaml + right.yaml: ROS
                         camera_info YAML (camera_calibration format: K, D, rectification R, projection P; right
                         P[0,3] = -fx*B, B in metres).  --calibration FILE [FILE] overrides the search.
    timestamps.txt       optional: one stamp per frame (seconds; first number of each line; '#' comments)
    poses.txt            optional: TUM lines "stamp tx ty tz qx qy qz qw" = T_world_cam of the RAW left camera
                         (metres; --pose-units mm for millimetres)
    depth/               optional: per-frame GT depth aligned with the RAW left image: 32-bit float TIFF in metres
                         or 16-bit PNG in millimetres; 0 / NaN / inf = unknown.  Matched to left/ by file stem,
                         else in sorted order when the counts are equal
    cloud.ply | cloud.xyz   optional: GT points in world (PLY vertex x y z, or text "x y z ..." per line;
                         metres, --cloud-units mm for millimetres)

What is written (the same conventions as import-scared):

* images raw; camera_info with D and rectified R, P (a SCARED YAML is rectified with cv2.stereoRectify here);
* stamps from timestamps.txt, else from poses.txt when it has one pose per frame, else ``index / fps``;
* poses: one per frame in order when poses.txt has exactly one line per frame and there is no timestamps.txt,
  otherwise the pose with the nearest stamp within ``max_dt`` (frames with none get no GT pose); written as the
  RECTIFIED left optical frame ``T_world_rect = T_world_raw · [R1ᵀ 0; 0 1]``;
* depth re-projected into the rectified left view (``gt_depth.xyz_map_to_rectified_depth``), metres, NaN unknown.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import StereoCamera
from ..errors import InputError
from ..frames import StereoFrame
from ..geometry import make_T, pose_to_T
from .calibration_io import find_calibration, load_stereo_camera
from .gt_depth import raw_depth_to_points, xyz_map_to_rectified_depth
from .images import read_rgb

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEPTH_EXTS = (".tif", ".tiff", ".png")
UNITS = {"m": 1.0, "mm": 1e-3}


@dataclass
class FolderConfig:
    pose_units: str = "m"  # unit of poses.txt translations: "m" or "mm"
    cloud_units: str = "m"  # unit of cloud.ply / cloud.xyz: "m" or "mm"
    fps: float = 30.0  # frame rate (Hz) for stamps when neither timestamps.txt nor poses give them
    max_dt: float | None = None  # s; pose-to-frame stamp tolerance (default: half the median frame interval)
    alpha: float = 0.0  # cv2.stereoRectify alpha for a SCARED-style YAML


@dataclass
class StereoFolder:
    root: Path
    camera: StereoCamera
    left: list[Path]
    right: list[Path]
    stamps: np.ndarray  # (N,) seconds
    poses: list[np.ndarray | None]  # T_world_rect per frame (4x4, metres) or None
    depth: list[Path | None]
    cloud: np.ndarray | None  # (M,3) float32 metres, world

    @property
    def num_frames(self) -> int:
        return len(self.left)

    def frames(self) -> Iterator[StereoFrame]:
        """StereoFrames (raw RGB images, GT attached) read one at a time."""
        size = (self.camera.width, self.camera.height)
        for i in range(self.num_frames):
            left, right = (read_rgb(p, size, "the calibration") for p in (self.left[i], self.right[i]))
            depth = None
            if self.depth[i] is not None:
                z = read_depth_image(self.depth[i], size)
                depth = xyz_map_to_rectified_depth(raw_depth_to_points(z, self.camera.left), self.camera.left)
            yield StereoFrame(float(self.stamps[i]), left, right, self.poses[i], depth, i)


def open_folder(
    root: str | os.PathLike, cfg: FolderConfig | None = None, calibration: list[str | os.PathLike] | None = None
) -> StereoFolder:
    """Check and index a stereo folder (reads calibration, stamps, poses and the cloud; not the images)."""
    cfg = cfg or FolderConfig()
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: folder not found")
    for key in ("pose_units", "cloud_units"):
        if getattr(cfg, key) not in UNITS:
            raise InputError(f"{key.replace('_', '-')} must be m or mm, got {getattr(cfg, key)!r}")
    left, right = list_images(root / "left"), list_images(root / "right")
    if len(left) != len(right):
        raise InputError(f"{root}: left/ has {len(left)} images, right/ has {len(right)}: they must pair up")
    first = cv2.imread(str(left[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise InputError(f"{left[0]}: not a readable image")
    size = (first.shape[1], first.shape[0])
    calib_files = [Path(p) for p in calibration] if calibration else find_calibration(root)
    if not calib_files:
        raise InputError(f"{root}: no calibration (endoscope_calibration.yaml, or left.yaml + right.yaml)")
    camera = load_stereo_camera(calib_files, size, cfg.alpha)
    n = len(left)

    stamps = None
    if (root / "timestamps.txt").is_file():
        stamps = read_timestamps(root / "timestamps.txt")
        if len(stamps) != n:
            raise InputError(f"{root / 'timestamps.txt'}: {len(stamps)} stamps for {n} frames")
    poses: list[np.ndarray | None] = [None] * n
    if (root / "poses.txt").is_file():
        pst, T = read_tum(root / "poses.txt", UNITS[cfg.pose_units])
        if stamps is None and len(pst) == n:
            stamps, idx = pst, np.arange(n)
        else:
            if stamps is None:
                stamps = np.arange(n) / cfg.fps
            idx = associate(stamps, pst, cfg.max_dt)
        T_raw_rect = make_T(camera.left.R.T)
        poses = [None if j < 0 else T[j] @ T_raw_rect for j in idx]
        if all(p is None for p in poses):
            raise InputError(f"{root / 'poses.txt'}: no pose stamp is near any frame stamp")
    if stamps is None:
        stamps = np.arange(n) / cfg.fps
    if np.any(np.diff(stamps) <= 0):
        raise InputError(f"{root}: frame stamps are not strictly increasing")
    depth = match_depth(root / "depth", left) if (root / "depth").is_dir() else [None] * n
    first_depth = next((d for d in depth if d is not None), None)
    if first_depth is not None:
        read_depth_image(first_depth, size)  # fail before writing anything on a wrong format
    cloud = None
    for name in ("cloud.ply", "cloud.xyz"):
        if (root / name).is_file():
            cloud = read_cloud(root / name) * np.float32(UNITS[cfg.cloud_units])
            break
    return StereoFolder(root, camera, left, right, np.asarray(stamps, float), poses, depth, cloud)


def list_images(folder: Path, exts=IMAGE_EXTS) -> list[Path]:
    if not folder.is_dir():
        raise InputError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts)
    if not files:
        raise InputError(f"{folder}: no images ({', '.join(exts)})")
    return files


def match_depth(folder: Path, left: list[Path]) -> list[Path | None]:
    files = list_images(folder, DEPTH_EXTS)
    by_stem = {p.stem: p for p in files}
    if any(p.stem in by_stem for p in left):
        return [by_stem.get(p.stem) for p in left]
    if len(files) != len(left):
        raise InputError(f"{folder}: {len(files)} depth files for {len(left)} frames and no file stem matches left/")
    return list(files)


def read_timestamps(path: Path) -> np.ndarray:
    out = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").split()
        if not s:
            continue
        try:
            out.append(float(s[0]))
        except ValueError:
            raise InputError(f"{path}:{k}: not a number: {s[0]!r}") from None
    return np.asarray(out, float)


def read_tum(path: Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory -> (stamps (N,), T (N,4,4)) with translations multiplied by ``scale`` (to metres)."""
    stamps, Ts = [], []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").split()
        if not s:
            continue
        try:
            v = [float(x) for x in s]
        except ValueError:
            raise InputError(f"{path}:{k}: not numbers: {line.strip()!r}") from None
        if len(v) != 8:
            raise InputError(f"{path}:{k}: TUM lines are 'stamp tx ty tz qx qy qz qw' (8 numbers), got {len(v)}")
        q = np.asarray(v[4:8])
        if not np.all(np.isfinite(v)) or not 0.5 < np.linalg.norm(q) < 1.5:
            raise InputError(f"{path}:{k}: invalid pose (non-finite or quaternion far from unit length)")
        stamps.append(v[0])
        Ts.append(pose_to_T(np.asarray(v[1:4]) * scale, q / np.linalg.norm(q)))
    if not Ts:
        raise InputError(f"{path}: no poses")
    return np.asarray(stamps), np.asarray(Ts)


def associate(frame_stamps: np.ndarray, pose_stamps: np.ndarray, max_dt: float | None = None) -> np.ndarray:
    """Index of the pose nearest in time to each frame (-1 where none is within max_dt)."""
    fs, ps = np.asarray(frame_stamps, float), np.asarray(pose_stamps, float)
    if max_dt is None:
        max_dt = 0.5 * float(np.median(np.diff(fs))) if len(fs) > 1 else np.inf
    order = np.argsort(ps)
    sp = ps[order]
    j = np.clip(np.searchsorted(sp, fs), 1, max(len(sp) - 1, 1))
    cand = np.stack([j - 1, np.minimum(j, len(sp) - 1)], axis=1)
    dt = np.abs(sp[cand] - fs[:, None])
    best = cand[np.arange(len(fs)), np.argmin(dt, axis=1)]
    ok = np.min(dt, axis=1) <= max_dt
    return np.where(ok, order[best], -1)


def read_depth_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Depth (H, W) float32 metres, NaN unknown: float TIFF (metres) or 16-bit PNG (millimetres)."""
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        try:
            z = np.asarray(tifffile.imread(str(path)))
        except Exception as e:  # noqa: BLE001 - tifffile raises many types for a corrupt file
            raise InputError(f"{path}: not a readable TIFF ({type(e).__name__})") from None
        z = np.squeeze(z)
        if z.dtype.kind != "f":
            raise InputError(f"{path}: depth TIFF must be 32-bit float metres, got {z.dtype}")
        z = z.astype(np.float32)
    else:
        z = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if z is None:
            raise InputError(f"{path}: not a readable image")
        if z.dtype != np.uint16 or z.ndim != 2:
            raise InputError(
                f"{path}: depth PNG must be 16-bit single-channel millimetres, got {z.dtype} with shape {z.shape}"
            )
        z = z.astype(np.float32) * np.float32(1e-3)
    if z.shape != (size[1], size[0]):
        raise InputError(f"{path}: depth is {z.shape[1]}x{z.shape[0]}, the images are {size[0]}x{size[1]}")
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    return z


def read_cloud(path: Path) -> np.ndarray:
    """cloud.ply (vertex x y z) or cloud.xyz (text, x y z first columns) -> (N,3) float32."""
    try:
        if path.suffix.lower() == ".ply":
            from plyfile import PlyData

            v = PlyData.read(str(path))["vertex"]
            pts = np.column_stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])])
        else:
            pts = np.loadtxt(str(path), comments="#", ndmin=2, usecols=(0, 1, 2))
    except Exception as e:  # noqa: BLE001 - plyfile/numpy raise many types for a corrupt file
        raise InputError(
            f"{path}: not a readable point cloud ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from None
    pts = np.asarray(pts, np.float32).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        raise InputError(f"{path}: no finite points")
    return pts
