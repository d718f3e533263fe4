"""sensor_msgs/CameraInfo <-> lapnav.camera.CameraModel / StereoCamera."""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo

from lapnav.camera import CameraModel, StereoCamera
from lapnav.errors import InputError

from .errors import CameraInfoError
from .stamps import make_header


def camera_info_to_model(msg: CameraInfo) -> CameraModel:
    K = np.asarray(msg.k, dtype=float)
    R = np.asarray(msg.r, dtype=float)
    P = np.asarray(msg.p, dtype=float)
    if K.size != 9 or R.size != 9 or P.size != 12:
        raise CameraInfoError(f"camera_info K/R/P have {K.size}/{R.size}/{P.size} elements (9/9/12 expected)")
    if not np.any(K):
        raise CameraInfoError("camera_info K is all zero (uncalibrated camera)")
    if not np.any(R):
        R = np.eye(3).ravel()  # REP 104: R may be left zero for monocular cameras
    if not np.any(P):
        P = np.hstack([K.reshape(3, 3), np.zeros((3, 1))]).ravel()
    D = np.asarray(msg.d, dtype=float)
    model = msg.distortion_model or "plumb_bob"
    if D.size and model not in ("plumb_bob", "rational_polynomial"):
        raise CameraInfoError(f"camera_info distortion model {model!r} unsupported (plumb_bob, rational_polynomial)")
    try:
        return CameraModel(
            int(msg.width),
            int(msg.height),
            K,
            D if D.size else np.zeros(5),
            R,
            P,
            distortion_model=model,
            frame_id=msg.header.frame_id or "left_camera_optical_frame",
        )
    except InputError as e:
        raise CameraInfoError(f"camera_info: {e}") from None


def stereo_from_infos(left: CameraInfo, right: CameraInfo | None) -> StereoCamera:
    cam = StereoCamera(camera_info_to_model(left), None if right is None else camera_info_to_model(right))
    if cam.right is not None:
        if (cam.right.width, cam.right.height) != (cam.left.width, cam.left.height):
            raise CameraInfoError(
                f"left/right camera_info sizes differ: {cam.left.width}x{cam.left.height} vs "
                f"{cam.right.width}x{cam.right.height}"
            )
        try:
            _ = cam.baseline
        except InputError as e:
            raise CameraInfoError(str(e)) from None
    return cam


def model_to_camera_info(cam: CameraModel, stamp=None, frame_id: str | None = None) -> CameraInfo:
    msg = CameraInfo(
        header=make_header(stamp, frame_id or cam.frame_id),
        height=cam.height,
        width=cam.width,
        distortion_model=cam.distortion_model,
    )
    msg.d = [float(x) for x in cam.D]
    msg.k = cam.K.ravel().astype(float)
    msg.r = cam.R.ravel().astype(float)
    msg.p = cam.P.ravel().astype(float)
    return msg
