"""Keeping the surfel model: fusing a frame at its pose (association, fusion, pruning, the model's view for the next
frame), restoring a saved map's surfels, exporting them, and a keyframe's image."""

from __future__ import annotations

import numpy as np
import torch

from ..frames import as_rgb
from ..mapdir import MapData
from ..working_resolution import grid_factor, resize_frame, working_size
from .surfel_map import COL, CONF, NRM, POS, RAD, SurfelMap


def fuse_frame(kernels, surfels: SurfelMap, new, colors, T_map_cam: np.ndarray, K, frame: int, cfg, render):
    """Associate + fuse the frame's new surfels at ``T_map_cam`` as update ``frame``, prune every
    ``prune_period`` frames; the model's vertex/normal pyramid at the pose (the next frame's reference).
    ``render()`` gives the model's index at this pose (the checks' render, reused)."""
    vert, nrm = kernels.integrate(surfels, new, colors, T_map_cam, K, frame, cfg, render)
    if frame % cfg.association.prune_period == 0:
        kernels.prune(surfels, frame, cfg)
    preds = [(vert, nrm)]
    for _ in range(1, cfg.odometry.pyramid_levels):
        preds.append(kernels.downsample(*preds[-1]))
    return preds


def restore_surfels(surfels: SurfelMap, m: MapData, device) -> int:
    """A saved map's surfels into an empty ``surfels``; the next update's frame index (after the map's last)."""
    n = len(m.positions)
    attrs = torch.zeros((11, n), dtype=torch.float32, device=device)
    attrs[0:3] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.positions, np.float32).T), device=device)
    attrs[3:6] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.normals, np.float32).T), device=device)
    attrs[6:9] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.colors, np.float32).T), device=device)
    attrs[9] = torch.as_tensor(np.ascontiguousarray(m.radius, np.float32), device=device)
    attrs[10] = torch.as_tensor(np.ascontiguousarray(m.confidence, np.float32), device=device)
    ts = np.maximum(np.rint(np.asarray(m.timestamp, np.float64)), 0).astype(np.int64)
    frames = torch.as_tensor(np.stack([ts, ts]), device=device)
    if n:
        surfels.append(attrs, frames)
    return int(ts.max()) + 1 if n else 0


def surfel_arrays(surfels: SurfelMap, min_confidence: float | None = None) -> dict[str, np.ndarray]:
    """Surfels as NumPy arrays (map frame): positions, normals (float32), colors (uint8 RGB), radius,
    confidence, timestamp (float32: index of the frame of the last update, counted from initialisation)."""
    s = surfels
    keep = s.live_mask() if min_confidence is None else s.live_mask() & (s.confidence >= float(min_confidence))
    f, i = s.rows_where(keep)
    return {
        "positions": np.ascontiguousarray(f[:, POS]),
        "normals": np.ascontiguousarray(f[:, NRM]),
        "colors": np.clip(np.rint(f[:, COL]), 0, 255).astype(np.uint8),
        "radius": np.ascontiguousarray(f[:, RAD]),
        "confidence": np.ascontiguousarray(f[:, CONF]),
        "timestamp": i[:, 0].astype(np.float32),
    }


def keyframe_image(received, rgb: np.ndarray, input_size: tuple[int, int], keyframe_width: int) -> np.ndarray:
    """A new keyframe's image (RGB): the frame as ``process`` received it (``received``; else the fused grid's
    ``rgb``), decimated to ``keyframe_width`` (lapnav.working_resolution) when it is at least twice as wide.
    ``input_size``: (H, W) of the camera."""
    src = np.asarray(received)
    if src.dtype != np.uint8 or src.ndim not in (2, 3) or grid_factor(input_size[::-1], src.shape[1::-1]) is None:
        src = rgb
    size = working_size(input_size[1], input_size[0], keyframe_width)
    if size[0] > src.shape[1]:  # the frames came decimated already (rectify_node publish_width): as they came
        size = (src.shape[1], src.shape[0])
    img = rgb if (rgb.shape[1], rgb.shape[0]) == size else resize_frame(None, src, size)[1]
    return as_rgb(img)
