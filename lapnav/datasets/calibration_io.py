"""Calibration files <-> arrays / ``lapnav.camera.StereoCamera``.

Two formats are read and written:

* **SCARED-style stereo YAML** (``endoscope_calibration.yaml``, OpenCV FileStorage, ``%YAML:1.0``): matrices
  ``M1 D1 M2 D2 R T`` (``!!opencv-matrix``) in OpenCV's stereo convention ``x_right = R x_left + T`` with ``T``
  in **millimetres** (as SCARED ships it).  Optional integer keys ``image_width``/``image_height`` (written by
  ``lapnav calibrate``; SCARED's own files lack them, the size then comes from the images).  Other keys are
  ignored.  The rectified model is ``StereoCamera.from_calibration`` (cv2.stereoRectify, T in metres).
* **ROS camera_info YAML** (``left.yaml`` / ``right.yaml``, the ``camera_calibration`` package format):
  ``image_width image_height camera_name camera_matrix distortion_model distortion_coefficients
  rectification_matrix projection_matrix`` (each matrix ``{rows, cols, data}``); the right ``P[0,3] = -fx*B``
  with ``B`` in metres (REP 104).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..camera import CameraModel, StereoCamera
from ..errors import InputError

SCARED_YAML = "endoscope_calibration.yaml"
MM = 1e-3


@dataclass
class StereoCalibration:
    """A raw (unrectified) stereo calibration, OpenCV convention ``x_right = R x_left + T``, T in metres."""

    M1: np.ndarray
    D1: np.ndarray
    M2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int] | None = None  # (width, height) when the file records it

    def camera(self, image_size: tuple[int, int] | None = None, alpha: float = 0.0) -> StereoCamera:
        """Rectified stereo model (cv2.stereoRectify, CALIB_ZERO_DISPARITY) for images of ``image_size``."""
        size = image_size or self.image_size
        if size is None:
            raise InputError("the calibration does not record the image size and none was given")
        if self.image_size is not None and tuple(self.image_size) != tuple(size):
            raise InputError(
                f"calibration is for {self.image_size[0]}x{self.image_size[1]} images, "
                f"the images are {size[0]}x{size[1]}"
            )
        return StereoCamera.from_calibration(self.M1, self.D1, self.M2, self.D2, self.R, self.T, size, alpha)


# ---------------------------------------------------------------- SCARED-style OpenCV FileStorage YAML
def read_scared_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read an OpenCV FileStorage stereo YAML (M1 D1 M2 D2 R T, T in mm); raises InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # a parse error surfaces as SystemError wrapping cv2.error
        raise InputError(f"{path}: not a readable OpenCV FileStorage YAML ({_cv_msg(e)})") from None
    try:
        if not fs.isOpened():
            raise InputError(f"{path}: not a readable OpenCV FileStorage YAML")
        mats = {}
        for key, shape in (("M1", (3, 3)), ("D1", None), ("M2", (3, 3)), ("D2", None), ("R", (3, 3)), ("T", (3,))):
            node = fs.getNode(key)
            m = None if node.empty() else node.mat()
            if m is None:
                raise InputError(f"{path}: calibration key {key} missing or not a matrix")
            m = np.asarray(m, dtype=float)
            if shape is not None and m.size != int(np.prod(shape)):
                raise InputError(f"{path}: calibration {key} has {m.size} elements ({int(np.prod(shape))} expected)")
            if shape is None and m.size not in (4, 5, 8, 12, 14):
                raise InputError(f"{path}: distortion {key} has {m.size} coefficients (4, 5, 8, 12 or 14 expected)")
            if not np.all(np.isfinite(m)):
                raise InputError(f"{path}: calibration {key} has non-finite values")
            mats[key] = m.reshape(shape) if shape is not None else m.reshape(-1)
        size = None
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        if not w.empty() and not h.empty():
            size = (int(w.real()), int(h.real()))
    finally:
        fs.release()
    R = mats["R"]
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
        raise InputError(f"{path}: calibration R is not a rotation matrix")
    if not np.linalg.norm(mats["T"]) > 0:
        raise InputError(f"{path}: calibration T is zero (no stereo baseline)")
    return StereoCalibration(mats["M1"], mats["D1"], mats["M2"], mats["D2"], R, mats["T"] * MM, size)


def write_scared_calibration(path: str | os.PathLike, calib: StereoCalibration) -> Path:
    """Write the SCARED-style YAML (T in mm) that ``read_scared_calibration`` and SCARED tools read."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.yaml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("R", np.asarray(calib.R, float).reshape(3, 3))
        fs.write("T", np.asarray(calib.T, float).reshape(3, 1) / MM)
        fs.write("M1", np.asarray(calib.M1, float).reshape(3, 3))
        fs.write("D1", np.asarray(calib.D1, float).reshape(1, -1))
        fs.write("M2", np.asarray(calib.M2, float).reshape(3, 3))
        fs.write("D2", np.asarray(calib.D2, float).reshape(1, -1))
        if calib.image_size is not None:
            fs.write("image_width", int(calib.image_size[0]))
            fs.write("image_height", int(calib.image_size[1]))
    finally:
        fs.release()
    # OpenCV 5 writes "%YAML 1.2"; the classic "%YAML:1.0" header (SCARED's) is read by OpenCV 3, 4 and 5
    text = tmp.read_text()
    if text.startswith("%YAML 1.2"):
        tmp.write_text("%YAML:1.0" + text[len("%YAML 1.2") :])
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------- ROS camera_info YAML
def _yaml_matrix(doc: dict, key: str, rows: int | None, cols: int | None, path: Path) -> np.ndarray:
    node = doc.get(key)
    if not isinstance(node, dict) or "data" not in node:
        raise InputError(f"{path}: camera_info key {key} missing (expected {{rows, cols, data}})")
    try:
        data = np.asarray(node["data"], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{path}: camera_info {key} data is not a list of numbers") from None
    r, c = int(node.get("rows", rows or 1)), int(node.get("cols", cols or data.size))
    if data.size != r * c or (rows is not None and r != rows) or (cols is not None and c != cols):
        raise InputError(f"{path}: camera_info {key} is {r}x{c} with {data.size} values")
    return data.reshape(r, c)


def read_camera_info_yaml(path: str | os.PathLike, frame_id: str = "left_camera_optical_frame") -> CameraModel:
    """Read a ROS camera_calibration YAML (camera_info) file into a CameraModel."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: camera_info YAML not found") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(f"{path}: not a readable YAML file ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a camera_info YAML (no mapping at the top level)")
    try:
        w, h = int(doc["image_width"]), int(doc["image_height"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: camera_info image_width/image_height missing or not integers") from None
    K = _yaml_matrix(doc, "camera_matrix", 3, 3, path)
    D = (
        _yaml_matrix(doc, "distortion_coefficients", None, None, path).reshape(-1)
        if "distortion_coefficients" in doc
        else np.zeros(5)
    )
    R = _yaml_matrix(doc, "rectification_matrix", 3, 3, path) if "rectification_matrix" in doc else np.eye(3)
    P = _yaml_matrix(doc, "projection_matrix", 3, 4, path) if "projection_matrix" in doc else None
    model = str(doc.get("distortion_model") or "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise InputError(f"{path}: distortion model {model!r} unsupported (plumb_bob, rational_polynomial)")
    try:
        return CameraModel(w, h, K, D if D.size else np.zeros(5), R, P, distortion_model=model, frame_id=frame_id)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def write_camera_info_yaml(path: str | os.PathLike, cam: CameraModel, camera_name: str) -> Path:
    """Write a CameraModel as a ROS camera_calibration YAML (what camera_info_manager loads)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def mat(a: np.ndarray) -> dict:
        a = np.atleast_2d(np.asarray(a, float))
        return {"rows": int(a.shape[0]), "cols": int(a.shape[1]), "data": [float(x) for x in a.ravel()]}

    doc = {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": camera_name,
        "camera_matrix": mat(cam.K),
        "distortion_model": cam.distortion_model,
        "distortion_coefficients": mat(cam.D.reshape(1, -1)),
        "rectification_matrix": mat(cam.R),
        "projection_matrix": mat(cam.P),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    os.replace(tmp, path)
    return path


def read_camera_info_pair(left: str | os.PathLike, right: str | os.PathLike) -> StereoCamera:
    """left.yaml + right.yaml -> StereoCamera (checks equal sizes and a positive baseline)."""
    cam = StereoCamera(
        read_camera_info_yaml(left, "left_camera_optical_frame"),
        read_camera_info_yaml(right, "right_camera_optical_frame"),
    )
    if (cam.left.width, cam.left.height) != (cam.right.width, cam.right.height):
        raise InputError(
            f"{right}: size {cam.right.width}x{cam.right.height} differs from {left} "
            f"({cam.left.width}x{cam.left.height})"
        )
    try:
        _ = cam.baseline
    except InputError as e:
        raise InputError(f"{right}: {e}") from None
    return cam


# ---------------------------------------------------------------- either, from a folder
def find_calibration(folder: str | os.PathLike) -> list[Path]:
    """The calibration files of a folder: [endoscope_calibration.yaml] or [left.yaml, right.yaml] or []."""
    folder = Path(folder)
    for name in (SCARED_YAML, "calibration.yaml", "stereo_calibration.yaml"):
        if (folder / name).is_file():
            return [folder / name]
    if (folder / "left.yaml").is_file() and (folder / "right.yaml").is_file():
        return [folder / "left.yaml", folder / "right.yaml"]
    return []


def load_stereo_camera(
    paths: list[Path] | Path, image_size: tuple[int, int] | None = None, alpha: float = 0.0
) -> StereoCamera:
    """A SCARED-style YAML (rectified here with stereoRectify) or a [left.yaml, right.yaml] pair -> StereoCamera.

    ``image_size`` (width, height) is needed for a SCARED YAML that does not record it, and checked otherwise."""
    paths = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
    if len(paths) == 1:
        calib = read_scared_calibration(paths[0])
        try:
            return calib.camera(image_size, alpha)
        except InputError as e:
            raise InputError(f"{paths[0]}: {e}") from None
    if len(paths) == 2:
        cam = read_camera_info_pair(*paths)
        if image_size is not None and (cam.width, cam.height) != tuple(image_size):
            raise InputError(
                f"{paths[0]}: camera_info is for {cam.width}x{cam.height} images, the images are "
                f"{image_size[0]}x{image_size[1]}"
            )
        return cam
    raise InputError("no calibration: expected endoscope_calibration.yaml or left.yaml + right.yaml")


def _cv_msg(e: Exception) -> str:
    e = e.__cause__ or e.__context__ or e if isinstance(e, SystemError) else e
    s = " ".join(str(e).split())
    return s.split(" error: ", 1)[-1] if s else type(e).__name__
