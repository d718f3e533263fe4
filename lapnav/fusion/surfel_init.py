"""New surfels from one depth map (paper Eqs. 9-12), as per-pixel maps in the camera frame.

Maps are channel-first: (3,H,W) for vectors, (H,W) for scalars.

* vertex  v = D(p) K^-1 (p, 1)
* normal  n = cross product of neighbour differences, normalised, oriented towards the camera. Central
  differences (p+1 - p-1 along rows and columns) are used: the paper's construction centred on the pixel, so
  the normal belongs to the point rather than to a half-pixel offset. Pixels whose neighbours are missing or lie
  across a depth step (|dz|/z > max_depth_jump) get no normal and are not used.
* radius  r = D(p) sqrt(2) / (f |n_z|), |n_z| floored at ``min_normal_z`` (f = mean of fx, fy)
* confidence c = exp(-gamma^2 / (2 sigma^2)), gamma = |p - c| / |c|: the distance of the pixel from the principal
  point normalised by the principal point's distance from the image corner (ElasticFusion's definition; the
  paper's formula names the point's X, Y but means this), sigma = 0.6.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class SurfelMaps:
    """Per-pixel new surfels of one frame (camera frame). Invalid pixels: ``valid`` False."""
    vertex: torch.Tensor       # (3,H,W) metres (NaN where depth invalid)
    normal: torch.Tensor       # (3,H,W) unit, towards the camera; 0 where unknown
    radius: torch.Tensor       # (H,W) metres
    confidence: torch.Tensor   # (H,W)
    valid: torch.Tensor        # (H,W) bool: depth valid AND normal known


def pixel_grid(h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                          torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return u, v


def pixel_rays(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(3,H,W) rays K^-1 (u, v, 1) of the pixel centres (integer coordinates)."""
    u, v = pixel_grid(h, w, K.device)
    return torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])


def vertex_map(depth: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    return depth[None] * rays


def normal_map(vertex: torch.Tensor, max_depth_jump: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals (3,H,W) from central differences, and the mask of pixels where they are defined."""
    _, h, w = vertex.shape
    n = torch.zeros_like(vertex)
    ok = torch.zeros((h, w), dtype=torch.bool, device=vertex.device)
    if h < 3 or w < 3:
        return n, ok
    dx = vertex[:, 1:-1, 2:] - vertex[:, 1:-1, :-2]     # along columns (u)
    dy = vertex[:, 2:, 1:-1] - vertex[:, :-2, 1:-1]     # along rows (v)
    # dy x dx points towards the camera for a fronto-parallel surface
    cx = dy[1] * dx[2] - dy[2] * dx[1]
    cy = dy[2] * dx[0] - dy[0] * dx[2]
    cz = dy[0] * dx[1] - dy[1] * dx[0]
    norm = torch.sqrt(cx * cx + cy * cy + cz * cz)
    z = vertex[2, 1:-1, 1:-1]
    jump = torch.maximum(torch.maximum((vertex[2, 1:-1, 2:] - z).abs(), (vertex[2, 1:-1, :-2] - z).abs()),
                         torch.maximum((vertex[2, 2:, 1:-1] - z).abs(), (vertex[2, :-2, 1:-1] - z).abs()))
    good = (norm > 0) & (jump < max_depth_jump * z)      # False where anything is NaN
    inv = torch.where(good, 1.0 / norm, torch.zeros_like(norm))
    # orient towards the camera (n . v < 0)
    c = vertex[:, 1:-1, 1:-1]
    s = torch.where(cx * c[0] + cy * c[1] + cz * c[2] > 0, -inv, inv)
    n[0, 1:-1, 1:-1] = cx * s
    n[1, 1:-1, 1:-1] = cy * s
    n[2, 1:-1, 1:-1] = cz * s
    ok[1:-1, 1:-1] = good
    return n, ok


def confidence_map(K: torch.Tensor, h: int, w: int, sigma: float) -> torch.Tensor:
    u, v = pixel_grid(h, w, K.device)
    cx, cy = float(K[0, 2]), float(K[1, 2])
    gamma2 = ((u - cx) ** 2 + (v - cy) ** 2) / (cx * cx + cy * cy)
    return torch.exp(-gamma2 / (2.0 * sigma * sigma))


def surfels_from_depth(depth: torch.Tensor, K: torch.Tensor, rays: torch.Tensor, conf0: torch.Tensor,
                       max_depth_jump: float = 0.05, min_normal_z: float = 0.2) -> SurfelMaps:
    """Per-pixel new surfels of a depth map (H,W float32 metres, NaN invalid) with intrinsics K at that size."""
    vert = vertex_map(depth, rays)
    normal, valid = normal_map(vert, max_depth_jump)
    f = float(0.5 * (K[0, 0] + K[1, 1]))
    radius = depth * (math.sqrt(2.0) / f) / normal[2].abs().clamp_min(min_normal_z)
    return SurfelMaps(vert, normal, torch.where(valid, radius, torch.zeros_like(radius)), conf0, valid)
