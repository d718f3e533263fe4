"""stereo_msgs/DisparityImage <-> disparity array (REP: image 32FC1, f focal px, T baseline m)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from stereo_msgs.msg import DisparityImage

from .errors import AdapterError
from .image import array_to_image, image_to_array
from .stamps import make_header


@dataclass
class Disparity:
    disparity: np.ndarray  # (H,W) float32 px; invalid = below min_disparity (conventionally -1 / NaN)
    f: float  # focal length px
    T: float  # baseline m
    min_disparity: float
    max_disparity: float
    delta_d: float


def array_to_disparity(
    disp: np.ndarray,
    f: float,
    T: float,
    min_disparity: float,
    max_disparity: float,
    stamp=None,
    frame_id: str = "left_camera_optical_frame",
    delta_d: float = 1 / 16,
) -> DisparityImage:
    """Invalid pixels (NaN or <= 0) are written as -1 (below min_disparity, per stereo_msgs)."""
    d = np.asarray(disp, dtype=np.float32).copy()
    d[~np.isfinite(d) | (d <= 0)] = -1.0
    hdr = make_header(stamp, frame_id)
    msg = DisparityImage(
        header=hdr,
        image=array_to_image(d, "32FC1", hdr.stamp, frame_id),
        f=float(f),
        t=float(T),
        min_disparity=float(min_disparity),
        max_disparity=float(max_disparity),
        delta_d=float(delta_d),
    )
    msg.valid_window.x_offset = 0
    msg.valid_window.y_offset = 0
    msg.valid_window.width = d.shape[1]
    msg.valid_window.height = d.shape[0]
    return msg


def disparity_to_array(msg: DisparityImage) -> Disparity:
    if msg.image.encoding != "32FC1":
        raise AdapterError(f"DisparityImage.image must be 32FC1, got {msg.image.encoding!r}")
    if not (msg.f > 0 and msg.t > 0):
        raise AdapterError(f"DisparityImage f={msg.f} T={msg.t}: focal length and baseline must be positive")
    d = image_to_array(msg.image).astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < msg.min_disparity) | (d <= 0)] = np.nan
    return Disparity(
        d, float(msg.f), float(msg.t), float(msg.min_disparity), float(msg.max_disparity), float(msg.delta_d)
    )
