"""SCARED-like keyframe folders for the import tests: calibration yaml, frame_data tarball, XYZ depth tiff,
the stacked video; fixtures ``scared_pair`` and ``keyframe_dir`` (registered in conftest.py)."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from lapnav.geometry import exp_se3

F, B_MM = 520.0, 4.2  # plausible focal (px, at 590x512) and baseline (mm) of the ideal test rig


def write_calib_yaml(path: Path, M1, D1, M2, D2, R, T_mm) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in (
        ("R", R),
        ("T", np.reshape(T_mm, (3, 1))),
        ("M1", M1),
        ("D1", np.reshape(D1, (1, -1))),
        ("M2", M2),
        ("D2", np.reshape(D2, (1, -1))),
    ):
        fs.write(k, np.asarray(v, float))
    fs.release()


def write_frame_data(path: Path, poses_mm: list[np.ndarray]) -> None:
    with tarfile.open(path, "w:gz") as tar:
        for i, C in enumerate(poses_mm):
            data = json.dumps({"camera-calibration": {}, "camera-pose": np.asarray(C).tolist()}).encode()
            info = tarfile.TarInfo(f"frame_data/frame_data{i:06d}.json")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


@pytest.fixture(scope="module")
def scared_pair(shared_data):
    d = shared_data / "scared_d1k2"
    left, right = cv2.imread(str(d / "left.png")), cv2.imread(str(d / "right.png"))
    disp = np.squeeze(tifffile.imread(str(d / "disparity.tiff"))).astype(np.float64)
    return left, right, disp


def ideal_K(w, h):
    return np.array([[F, 0, (w - 1) / 2], [0, F, (h - 1) / 2], [0, 0, 1.0]])


def xyz_from_disparity(disp, K):
    h, w = disp.shape
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(disp > 0, K[0, 0] * B_MM / disp, 0.0)
    return np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=2).astype(np.float32)


def motion_mm(i):
    T = exp_se3(np.array([0.4, -0.2, 1.0, 0.01, -0.02, 0.005]) * i)  # metres-scale twist, mm below
    return T


@pytest.fixture(scope="module")
def keyframe_dir(tmp_path_factory, scared_pair):
    left, right, disp = scared_pair
    h, w = disp.shape
    root = tmp_path_factory.mktemp("scared") / "keyframe_2"
    (root / "data").mkdir(parents=True)
    K = ideal_K(w, h)
    write_calib_yaml(root / "endoscope_calibration.yaml", K, np.zeros(5), K, np.zeros(5), np.eye(3), [-B_MM, 0, 0])
    tifffile.imwrite(str(root / "left_depth_map.tiff"), xyz_from_disparity(disp, K), photometric="minisblack")
    cv2.imwrite(str(root / "Left_Image.png"), left)
    cv2.imwrite(str(root / "Right_Image.png"), right)
    vw = cv2.VideoWriter(str(root / "data" / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, (w, 2 * h))
    assert vw.isOpened()
    for _ in range(4):
        vw.write(np.vstack([left, right]))
    vw.release()
    poses = [np.eye(4)] + [motion_mm(i) for i in (1, 2, 3)]  # C_i: keyframe -> frame i, translation in mm
    write_frame_data(root / "data" / "frame_data.tar.gz", poses)
    return root, poses
