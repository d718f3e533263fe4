"""Render the surfel model at a camera pose: index, vertex and normal maps (camera frame).

Each surfel is splatted to the pixel its centre projects to; a z-buffer keeps the nearest one. The z-buffer is a
single ``scatter_reduce(amin)`` over 64-bit keys (depth in micrometres << 32 | surfel index), so depth order and
the winning index come out of one vectorised pass (no sort, no Python loop, same code on CPU and GPU).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .surfel_map import SurfelMap

_EMPTY = torch.iinfo(torch.int64).max


@dataclass
class Prediction:
    index: torch.Tensor    # (H,W) int64 surfel index, -1 = no surfel
    vertex: torch.Tensor   # (H,W,3) camera frame, NaN where empty
    normal: torch.Tensor   # (H,W,3) camera frame, 0 where empty

    @property
    def valid(self) -> torch.Tensor:
        return self.index >= 0


def transform(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    return pts @ T[:3, :3].T + T[:3, 3]


def render_index(surfels: SurfelMap, T_cam_map: torch.Tensor, K: torch.Tensor, h: int, w: int,
                 min_depth: float) -> torch.Tensor:
    """(H,W) int64 index of the nearest surfel projecting into each pixel (-1 = none)."""
    dev = surfels.device
    n = len(surfels)
    if n == 0:
        return torch.full((h, w), -1, dtype=torch.int64, device=dev)
    p = transform(T_cam_map, surfels.positions)
    z = p[:, 2]
    zs = z.clamp_min(1e-9)
    u = torch.round(p[:, 0] / zs * K[0, 0] + K[0, 2])
    v = torch.round(p[:, 1] / zs * K[1, 1] + K[1, 2])
    inside = (z > min_depth) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    idx = torch.nonzero(inside).squeeze(1)
    pix = (v[idx].long() * w + u[idx].long())
    key = (z[idx] * 1e6).long() * (1 << 32) + idx
    buf = torch.full((h * w,), _EMPTY, dtype=torch.int64, device=dev)
    buf.scatter_reduce_(0, pix, key, reduce="amin")
    out = torch.where(buf == _EMPTY, torch.full_like(buf, -1), buf & 0xFFFFFFFF)
    return out.view(h, w)


def prediction_from_index(surfels: SurfelMap, index: torch.Tensor, T_cam_map: torch.Tensor) -> Prediction:
    """Vertex/normal maps (camera frame) of the surfels named by ``index``."""
    h, w = index.shape
    ok = index >= 0
    ids = index[ok]
    vert = torch.full((h, w, 3), float("nan"), device=index.device)
    nrm = torch.zeros((h, w, 3), device=index.device)
    vert[ok] = transform(T_cam_map, surfels.positions[ids])
    nrm[ok] = surfels.normals[ids] @ T_cam_map[:3, :3].T
    return Prediction(index, vert, nrm)


def render(surfels: SurfelMap, T_cam_map: torch.Tensor, K: torch.Tensor, h: int, w: int,
           min_depth: float) -> Prediction:
    return prediction_from_index(surfels, render_index(surfels, T_cam_map, K, h, w, min_depth), T_cam_map)


def downsample(pred_vertex: torch.Tensor, pred_normal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Half-resolution vertex/normal maps: per 2x2 block the nearest valid sample (holes of a point splat fill)."""
    h, w, _ = pred_vertex.shape
    h2, w2 = h // 2, w // 2
    v = pred_vertex[:2 * h2, :2 * w2].reshape(h2, 2, w2, 2, 3).permute(0, 2, 1, 3, 4).reshape(h2, w2, 4, 3)
    n = pred_normal[:2 * h2, :2 * w2].reshape(h2, 2, w2, 2, 3).permute(0, 2, 1, 3, 4).reshape(h2, w2, 4, 3)
    z = torch.nan_to_num(v[..., 2], nan=float("inf"))
    k = z.argmin(-1, keepdim=True)
    vv = torch.gather(v, 2, k[..., None].expand(h2, w2, 1, 3)).squeeze(2)
    nn = torch.gather(n, 2, k[..., None].expand(h2, w2, 1, 3)).squeeze(2)
    return vv, nn
