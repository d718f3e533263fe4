"""Stereo calibration from chessboard image pairs (OpenCV): corners -> per-camera intrinsics -> extrinsics.

Steps: ``findChessboardCorners`` + ``cornerSubPix`` on each image of a pair (a pair is used only when the board
is found in both), ``calibrateCamera`` for each camera (plumb_bob k1 k2 p1 p2 k3), then ``stereoCalibrate``
with the intrinsics fixed (R, T: ``x_right = R x_left + T``, T in the unit of ``square``, metres here).
The rectified model is ``StereoCamera.from_calibration`` (cv2.stereoRectify).  ``row_errors`` measures the
result: after rectification corresponding corners must lie on the same image row.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import StereoCamera
from .datasets.calibration_io import StereoCalibration
from .errors import InputError

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass
class CalibrationResult:
    calibration: StereoCalibration  # M1 D1 M2 D2 R T (metres), image_size
    rms_stereo_px: float  # stereoCalibrate RMS reprojection error over both views
    rms_left_px: float  # calibrateCamera RMS of each camera alone
    rms_right_px: float
    pairs_used: list[str] = field(default_factory=list)
    pairs_rejected: list[str] = field(default_factory=list)  # board not found in one of the views

    def camera(self, alpha: float = 0.0) -> StereoCamera:
        return self.calibration.camera(None, alpha)


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners per row and per column."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise InputError(f"board must be COLSxROWS inner corners, e.g. 9x6 (got {text!r})")
    return int(m.group(1)), int(m.group(2))


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """Board corner coordinates (N, 3) float32 in the board plane z=0, row-major as OpenCV orders them."""
    cols, rows = board
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    return np.hstack([g * float(square), np.zeros((len(g), 1))]).astype(np.float32)


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel chessboard corners (N, 2) float32 of an image (gray or RGB/BGR), or None when not found."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(gray, board, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    # the sub-pixel window must stay within one square: a third of the smallest corner spacing
    c = corners.reshape(board[1], board[0], 2)
    spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=2).min(), np.linalg.norm(np.diff(c, axis=1), axis=2).min())
    win = int(np.clip(spacing / 3, 2, 11))
    cv2.cornerSubPix(
        gray, corners, (win, win), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    )
    return corners.reshape(-1, 2).astype(np.float32)


def calibrate_stereo(
    corners_left: list[np.ndarray],
    corners_right: list[np.ndarray],
    image_size: tuple[int, int],
    board: tuple[int, int],
    square: float,
    names: list[str] | None = None,
) -> CalibrationResult:
    """Stereo calibration from matched corner sets (one (N,2) array per view per pair); size = (width, height)."""
    if len(corners_left) != len(corners_right):
        raise InputError("left and right corner lists differ in length")
    if len(corners_left) < 3:
        raise InputError(f"stereo calibration needs the board in at least 3 pairs, got {len(corners_left)}")
    obj = board_points(board, square)
    objs = [obj] * len(corners_left)
    il = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in corners_left]
    ir = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in corners_right]
    for c in il + ir:
        if len(c) != len(obj):
            raise InputError(f"a corner set has {len(c)} corners, the {board[0]}x{board[1]} board has {len(obj)}")
    size = (int(image_size[0]), int(image_size[1]))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)
    rms_l, M1, D1, _r, _t = cv2.calibrateCamera(objs, il, size, None, None, criteria=crit)
    rms_r, M2, D2, _r, _t = cv2.calibrateCamera(objs, ir, size, None, None, criteria=crit)
    rms, M1, D1, M2, D2, R, T, _E, _F = cv2.stereoCalibrate(
        objs, il, ir, M1, D1, M2, D2, size, flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit
    )
    calib = StereoCalibration(M1, D1.reshape(-1), M2, D2.reshape(-1), R, T.reshape(3), size)
    return CalibrationResult(calib, float(rms), float(rms_l), float(rms_r), list(names or []))


def row_errors(camera: StereoCamera, corners_left: np.ndarray, corners_right: np.ndarray) -> np.ndarray:
    """Vertical offset (px) between corresponding raw corners after rectification (right minus left row)."""

    def rect(c, cam):
        return cv2.undistortPoints(np.asarray(c, np.float64).reshape(-1, 1, 2), cam.K, cam.D, R=cam.R, P=cam.P).reshape(
            -1, 2
        )

    return rect(corners_right, camera.right)[:, 1] - rect(corners_left, camera.left)[:, 1]


def find_pairs(folder: str | os.PathLike) -> list[tuple[str, Path, Path]]:
    """(name, left, right) of left*/right* images in a folder, paired by the rest of the file name; or, when
    there are none, of the images in its left/ and right/ sub-folders, paired in sorted-name order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found")
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTS or not p.is_file():
            continue
        low = p.name.lower()
        for side in ("left", "right"):
            if low.startswith(side):
                sides[side][low[len(side) :]] = p
    keys = sorted(set(sides["left"]) & set(sides["right"]))
    if keys:
        return [(Path(k).stem.strip("_-") or k, sides["left"][k], sides["right"][k]) for k in keys]
    if (folder / "left").is_dir() and (folder / "right").is_dir():  # the import-folder layout
        lists = [
            sorted(p for p in (folder / s).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
            for s in ("left", "right")
        ]
        if lists[0] and len(lists[0]) == len(lists[1]):
            return [(lp.stem, lp, rp) for lp, rp in zip(*lists)]
        raise InputError(f"{folder}: left/ has {len(lists[0])} images and right/ {len(lists[1])}: they must pair up")
    raise InputError(f"{folder}: no left*/right* image pairs (e.g. left01.jpg + right01.jpg) and no left/ + right/")


def calibrate_folder(folder: str | os.PathLike, board: tuple[int, int], square: float, progress=None):
    """Detect the board in every left*/right* pair of a folder and calibrate.

    Returns (result, corners_left, corners_right) for the pairs used."""
    cl, cr, used, rejected = [], [], [], []
    size = None
    for name, lp, rp in find_pairs(folder):
        imgs = []
        for p in (lp, rp):
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{p}: not a readable image")
            if size is None:
                size = (img.shape[1], img.shape[0])
            elif (img.shape[1], img.shape[0]) != size:
                raise InputError(
                    f"{p}: size {img.shape[1]}x{img.shape[0]} differs from the first image ({size[0]}x{size[1]})"
                )
            imgs.append(img)
        a, b = find_corners(imgs[0], board), find_corners(imgs[1], board)
        if a is None or b is None:
            rejected.append(name)
        else:
            cl.append(a)
            cr.append(b)
            used.append(name)
        if progress:
            progress(name, a is not None and b is not None)
    if len(used) < 3:
        raise InputError(
            f"{folder}: the {board[0]}x{board[1]} board was found in both views of only {len(used)} "
            f"pair(s); at least 3 are needed"
        )
    res = calibrate_stereo(cl, cr, size, board, square, used)
    res.pairs_rejected = rejected
    return res, cl, cr
