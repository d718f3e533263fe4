"""sensor_msgs/Image <-> ndarray (rgb8, bgr8, mono8, 16UC1, 32FC1; row padding; big-endian flag)."""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image

from .errors import EncodingError, SizeError
from .stamps import make_header

# encoding -> (numpy dtype, channels)
ENCODINGS = {
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "mono8": (np.uint8, 1),
    "8UC1": (np.uint8, 1),
    "8UC3": (np.uint8, 3),
    "mono16": (np.uint16, 1),
    "16UC1": (np.uint16, 1),
    "32FC1": (np.float32, 1),
}


def image_to_array(msg: Image) -> np.ndarray:
    """Pixels as (H, W) or (H, W, C) in the message's own channel order; always a native-endian copy-free
    view when possible (padding removed)."""
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise EncodingError(f"unsupported image encoding {enc!r} (supported: {', '.join(ENCODINGS)})")
    dtype, ch = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row = w * ch * itemsize
    if h <= 0 or w <= 0:
        raise SizeError(f"image has size {w}x{h}")
    if step < row:
        raise SizeError(f"image step {step} < width*channels*itemsize {row}")
    buf = memoryview(msg.data).cast("B") if not isinstance(msg.data, np.ndarray) else msg.data.view(np.uint8)
    if len(buf) != step * h:
        raise SizeError(f"image data length {len(buf)} != step*height {step * h}")
    raw = np.frombuffer(buf, dtype=np.uint8).reshape(h, step)[:, :row]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<") if itemsize > 1 else np.dtype(dtype)
    arr = np.ascontiguousarray(raw).view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    return arr.astype(dtype, copy=False)  # native byte order


def image_to_rgb(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB from rgb8 / bgr8 / mono8."""
    arr = image_to_array(msg)
    if msg.encoding in ("rgb8", "8UC3"):
        return arr
    if msg.encoding == "bgr8":
        return arr[..., ::-1].copy()
    if arr.dtype == np.uint8 and arr.ndim == 2:
        return np.repeat(arr[..., None], 3, axis=2)
    raise EncodingError(f"image encoding {msg.encoding!r} is not a colour or mono8 image")


def image_to_mono(msg: Image) -> np.ndarray:
    """(H, W) uint8 grey from rgb8 / bgr8 / mono8."""
    arr = image_to_array(msg)
    if arr.ndim == 2 and arr.dtype == np.uint8:
        return arr
    rgb = image_to_rgb(msg).astype(np.float32)
    return np.clip(rgb @ np.array([0.299, 0.587, 0.114], np.float32) + 0.5, 0, 255).astype(np.uint8)


def _default_encoding(arr: np.ndarray) -> str:
    if arr.dtype == np.uint8:
        return "rgb8" if arr.ndim == 3 else "mono8"
    if arr.dtype == np.uint16:
        return "16UC1"
    if arr.dtype == np.float32:
        return "32FC1"
    raise EncodingError(f"no image encoding for dtype {arr.dtype}")


def array_to_image(
    arr: np.ndarray,
    encoding: str | None = None,
    stamp=None,
    frame_id: str = "",
    step: int | None = None,
    bigendian: bool = False,
) -> Image:
    """ndarray -> Image. ``step`` larger than the packed row adds padding; ``bigendian`` stores
    multi-byte pixels big-endian (both mainly for tests of readers)."""
    arr = np.asarray(arr)
    encoding = encoding or _default_encoding(arr)
    if encoding not in ENCODINGS:
        raise EncodingError(f"unsupported image encoding {encoding!r}")
    dtype, ch = ENCODINGS[encoding]
    if arr.ndim not in (2, 3) or (arr.shape[2] if arr.ndim == 3 else 1) != ch:
        raise SizeError(f"array of shape {arr.shape} does not fit encoding {encoding} ({ch} channel(s))")
    h, w = arr.shape[:2]
    dt = np.dtype(dtype).newbyteorder(">" if bigendian else "<")
    packed = np.ascontiguousarray(arr.astype(dt, copy=False)).view(np.uint8).reshape(h, -1)
    row = packed.shape[1]
    step = row if step is None else int(step)
    if step < row:
        raise SizeError(f"step {step} < packed row {row}")
    if step > row:
        padded = np.zeros((h, step), np.uint8)
        padded[:, :row] = packed
        packed = padded
    msg = Image(
        header=make_header(stamp, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bigendian and np.dtype(dtype).itemsize > 1),
        step=step,
    )
    msg.data = packed.tobytes()
    return msg


def image_to_pixels(msg: Image) -> np.ndarray:
    """What the pipeline consumes: (H, W) uint8 for mono8, (H, W, 3) uint8 RGB for colour encodings."""
    return image_to_mono(msg) if msg.encoding in ("mono8", "8UC1") else image_to_rgb(msg)
