"""New surfels from one depth map (paper Eqs. 9-12), as per-pixel maps in the camera frame.

* vertex  v = D(p) K^-1 (p, 1)
* normal  n = cross product of neighbour differences, normalised, oriented towards the camera. Central
  differences (p+1 - p-1 along rows and columns) are used: the same construction as the paper's forward
  differences, centred on the pixel, so that the normal belongs to the point and not to a half-pixel offset.
  Pixels whose neighbours are missing or lie across a depth step (|dz|/z > max_depth_jump) get no normal.
* radius  r = D(p) sqrt(2) / (f |n_z|), |n_z| floored at ``min_normal_z``
* confidence c = exp(-gamma^2 / (2 sigma^2)), gamma = |p - c| / |c| the distance from the principal point
  normalised by the distance of the image corner (ElasticFusion's definition, sigma = 0.6).
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import torch


@dataclass
class SurfelMaps:
    """Per-pixel maps of one frame at one resolution (camera frame). Invalid pixels: ``valid`` False."""
    vertex: torch.Tensor       # (H,W,3) metres, NaN where depth invalid
    normal: torch.Tensor       # (H,W,3) unit, towards the camera; 0 where unknown
    radius: torch.Tensor       # (H,W)
    confidence: torch.Tensor   # (H,W)
    valid: torch.Tensor        # (H,W) bool: depth valid AND normal known


def pixel_rays(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(H,W,3) rays K^-1 (u, v, 1) of pixel centres (integer coordinates)."""
    dev = K.device
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)


def vertex_map(depth: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    return depth[..., None] * rays


def normal_map(vertex: torch.Tensor, max_depth_jump: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals (H,W,3) from central differences and the mask of pixels where they are defined."""
    h, w, _ = vertex.shape
    n = torch.zeros_like(vertex)
    ok = torch.zeros((h, w), dtype=torch.bool, device=vertex.device)
    if h < 3 or w < 3:
        return n, ok
    c = vertex[1:-1, 1:-1]
    dx = vertex[1:-1, 2:] - vertex[1:-1, :-2]     # along columns (u)
    dy = vertex[2:, 1:-1] - vertex[:-2, 1:-1]     # along rows (v)
    cr = torch.linalg.cross(dy, dx, dim=-1)       # points towards the camera for a fronto-parallel surface
    norm = torch.linalg.norm(cr, dim=-1)
    z = c[..., 2]
    jump = torch.maximum(torch.maximum((vertex[1:-1, 2:, 2] - z).abs(), (vertex[1:-1, :-2, 2] - z).abs()),
                         torch.maximum((vertex[2:, 1:-1, 2] - z).abs(), (vertex[:-2, 1:-1, 2] - z).abs()))
    good = torch.isfinite(norm) & (norm > 0) & (jump < max_depth_jump * z)
    nn = cr / norm.clamp_min(1e-20)[..., None]
    # orient towards the camera (n . v < 0)
    flip = (nn * c).sum(-1) > 0
    nn = torch.where(flip[..., None], -nn, nn)
    n[1:-1, 1:-1] = torch.where(good[..., None], nn, torch.zeros_like(nn))
    ok[1:-1, 1:-1] = good
    return n, ok


def confidence_map(K: torch.Tensor, h: int, w: int, sigma: float) -> torch.Tensor:
    dev = K.device
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    cx, cy = float(K[0, 2]), float(K[1, 2])
    gamma2 = ((u - cx) ** 2 + (v - cy) ** 2) / (cx * cx + cy * cy)
    return torch.exp(-gamma2 / (2.0 * sigma * sigma))


def surfels_from_depth(depth: torch.Tensor, K: torch.Tensor, rays: torch.Tensor, conf0: torch.Tensor,
                       max_depth_jump: float = 0.05, min_normal_z: float = 0.2) -> SurfelMaps:
    """Per-pixel new surfels of a depth map (H,W float32 metres, NaN invalid) with intrinsics K at that size."""
    vert = vertex_map(depth, rays)
    normal, ok = normal_map(vert, max_depth_jump)
    valid = ok & torch.isfinite(depth)
    f = 0.5 * (K[0, 0] + K[1, 1])
    radius = depth * math.sqrt(2.0) / (f * normal[..., 2].abs().clamp_min(min_normal_z))
    return SurfelMaps(vert, normal, torch.where(valid, radius, torch.zeros_like(radius)), conf0, valid)
