"""Working resolution: a stage given frames at least twice as wide as ``working_width`` processes them decimated
by the integer factor k = floor(width / working_width) (1280x1024 with the default 640: k = 2, 640x512).

SCARED and da Vinci streams are 1280x1024; depth and fusion at that size cost ~1 s per frame on two CPU cores.
A decimating stage downsizes its input (image: area averaging over k x k blocks; depth: nearest, so that every
depth it uses is a measured one and no value mixes across a depth edge) and uses the camera of the downsized
image. Frames narrower than twice the working width are processed as they are (a 741-px Middlebury image is not
resampled by 0.86): the factor is an integer so that the blocks are whole pixels. Poses and depths stay in the
input camera's frame and units (metres): only the pixel grid changes.

The camera of a resized image follows OpenCV's resize convention (pixel centres map as
x' = (x + 0.5) * s - 0.5), so the principal point moves by half a pixel's scale, not only by the scale.
"""

from __future__ import annotations

import cv2
import numpy as np

from .camera import StereoCamera


def decimation(width: int, working_width: int) -> int:
    """The integer factor k >= 1 by which a ``width``-px frame is decimated (1 = not; working_width 0 = never)."""
    if not working_width or working_width <= 0:
        return 1
    return max(1, int(width) // int(working_width))


def working_size(width: int, height: int, working_width: int) -> tuple[int, int]:
    """(width, height) a ``width`` x ``height`` frame is processed at."""
    k = decimation(width, working_width)
    return int(width) // k, int(height) // k


def working_camera(camera: StereoCamera, working_width: int) -> StereoCamera:
    """The (rectified) camera of the frames a stage with ``working_width`` processes (itself when k = 1)."""
    w, h = working_size(camera.width, camera.height, working_width)
    return camera if (w, h) == (camera.width, camera.height) else camera.resized(w, h)


def grid_factor(full: tuple[int, int], grid: tuple[int, int]) -> int | None:
    """k when a ``grid`` = (width, height) image is a ``full``-size frame decimated by the integer k
    (``working_size`` of it: (W // k, H // k)), else None. A stage that publishes at its working size (rectify_node
    ``publish_width``) sends such grids; the camera_info stays the camera's (as CameraInfo binning_x/y would)."""
    (W, H), (w, h) = (int(full[0]), int(full[1])), (int(grid[0]), int(grid[1]))
    if w <= 0 or h <= 0:
        return None
    k = W // w
    return k if k >= 1 and (W // k, H // k) == (w, h) else None


def grid_camera(camera: StereoCamera, width: int, height: int) -> StereoCamera | None:
    """The camera of a ``width`` x ``height`` image of ``camera``'s frames decimated by an integer factor (itself
    at its own size), or None when the size is no such decimation."""
    k = grid_factor((camera.width, camera.height), (width, height))
    if k is None:
        return None
    return camera if k == 1 else camera.resized(int(width), int(height))


def resize_frame(depth: np.ndarray | None, image: np.ndarray | None, size: tuple[int, int]):
    """(depth, image) resized to ``size`` = (width, height): depth nearest (NaN stays NaN), image area-averaged."""
    w, h = size
    d = (
        None
        if depth is None or depth.shape[:2] == (h, w)
        else cv2.resize(np.asarray(depth, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    )
    im = (
        None
        if image is None or image.shape[:2] == (h, w)
        else cv2.resize(np.ascontiguousarray(image), (w, h), interpolation=cv2.INTER_AREA)
    )
    return (depth if d is None else d), (image if im is None else im)


def camera_for_size(camera: StereoCamera, width: int, height: int, legacy_grid: bool = False) -> StereoCamera | None:
    """The camera of a ``width`` x ``height`` image of ``camera``'s (rectified) frames: itself at its own size, the
    camera of an integer decimation (``grid_camera``: a stage's working grid, rectify_node's publish grid), or None.
    ``legacy_grid``: ``camera`` may itself be a decimated grid (a map written before maps recorded their input
    camera), so an image an integer k times its size in both directions is accepted too, with the camera of which
    ``camera`` is the k-decimation (the inverse of ``CameraModel.resized``)."""
    cam = grid_camera(camera, width, height)
    if cam is not None or not legacy_grid:
        return cam
    w, h = int(width), int(height)
    if camera.width <= 0 or w % camera.width or h % camera.height or w // camera.width != h // camera.height:
        return None
    return camera.resized(w, h)
