"""Surfel association and fusion (paper Algorithm 1, Eqs. 15-19).

For every pixel p of the new depth map, the model rendered at the current pose is searched in the 3x3
neighbourhood of p. A candidate model surfel v' (camera frame) qualifies when

* d_p / (z ||a||) = |z - z'| / z < gamma_depth   (Eq. 15, RELATIVE depth difference along the ray, unit-free)
* theta = arccos(n . n') < gamma_theta           (Eq. 17 with the dot product, radians)

and of the qualifying candidates the one with the smallest d_a = ||v' x a|| / ||a|| (Eq. 18: distance of the
model point from the viewing ray a = (x/z, y/z, 1) of p, metres) is the match. Matched surfels are updated by
the confidence-weighted averages (16)-(19) (all measurements that picked a surfel in this frame are averaged in
together); unmatched valid pixels become new surfels.
"""
from __future__ import annotations

import math

import torch

from .prediction import Prediction, transform
from .surfel_init import SurfelMaps
from .surfel_map import SurfelMap

OFFSETS = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]


def associate(new: SurfelMaps, pred: Prediction, gamma_depth: float, gamma_theta: float):
    """Returns (vv, uu, match): pixel rows/cols of the valid new surfels and the matched model index (-1 none)."""
    h, w = new.valid.shape
    vv, uu = torch.nonzero(new.valid, as_tuple=True)
    vt = new.vertex[vv, uu]
    nt = new.normal[vv, uu]
    z = vt[:, 2]
    a = vt / z[:, None]
    a_norm = torch.linalg.norm(a, dim=1)
    best = torch.full_like(z, float("inf"))
    match = torch.full(z.shape, -1, dtype=torch.int64, device=z.device)
    cos_max = math.cos(gamma_theta)
    index = pred.index.reshape(-1)
    pv = pred.vertex.reshape(-1, 3)
    pn = pred.normal.reshape(-1, 3)
    for dv, du in OFFSETS:
        r, c = vv + dv, uu + du
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        flat = r.clamp(0, h - 1) * w + c.clamp(0, w - 1)
        cand = torch.where(inside, index[flat], torch.full_like(flat, -1))
        q = pv[flat]
        ok = (cand >= 0) & ((z - q[:, 2]).abs() < gamma_depth * z) & ((nt * pn[flat]).sum(1) > cos_max)
        da = torch.linalg.norm(torch.linalg.cross(q, a, dim=1), dim=1) / a_norm
        better = ok & (da < best)
        best = torch.where(better, da, best)
        match = torch.where(better, cand, match)
    return vv, uu, match


def fuse(surfels: SurfelMap, new: SurfelMaps, colors: torch.Tensor, vv: torch.Tensor, uu: torch.Tensor,
         match: torch.Tensor, T_map_cam: torch.Tensor, frame: int) -> torch.Tensor:
    """Update matched surfels (Eqs. 16-19), append the unmatched pixels as new surfels.
    Returns, per valid pixel, the surfel index it now belongs to (matched or new)."""
    R = T_map_cam[:3, :3]
    pos = transform(T_map_cam, new.vertex[vv, uu])
    nrm = new.normal[vv, uu] @ R.T
    rad = new.radius[vv, uu]
    conf = new.confidence[vv, uu]
    col = colors[vv, uu]
    m = match >= 0
    mi = torch.nonzero(m).squeeze(1)
    if mi.numel():
        j = match[mi]
        ct = conf[mi]
        n = len(surfels)
        dev = surfels.device
        acc_c = torch.zeros(n, device=dev).index_add_(0, j, ct)
        hit = acc_c > 0
        cref = surfels.confidence
        tot = cref + acc_c

        def avg(field: torch.Tensor, meas: torch.Tensor) -> None:
            s = torch.zeros_like(field).index_add_(0, j, meas * (ct[:, None] if meas.ndim == 2 else ct))
            cr = cref[:, None] if field.ndim == 2 else cref
            tt = tot[:, None] if field.ndim == 2 else tot
            field.copy_(torch.where(hit[:, None] if field.ndim == 2 else hit, (cr * field + s) / tt, field))

        avg(surfels.positions, pos[mi])
        avg(surfels.normals, nrm[mi])
        avg(surfels.radius, rad[mi])
        avg(surfels.colors, col[mi])
        nn = surfels.normals
        nn.copy_(nn / torch.linalg.norm(nn, dim=1, keepdim=True).clamp_min(1e-12))
        cref.copy_(tot)
        ts = surfels.timestamp
        ts.copy_(torch.where(hit, torch.full_like(ts, frame), ts))
    owner = match.clone()
    ui = torch.nonzero(~m).squeeze(1)
    if ui.numel():
        k = ui.numel()
        owner[ui] = surfels.append(positions=pos[ui], normals=nrm[ui], colors=col[ui], radius=rad[ui],
                                   confidence=conf[ui],
                                   timestamp=torch.full((k,), frame, dtype=torch.int64, device=pos.device),
                                   created=torch.full((k,), frame, dtype=torch.int64, device=pos.device))
    return owner


def remove_unstable(surfels: SurfelMap, frame: int, confidence_stable: float, window: int) -> torch.Tensor | None:
    """Drop surfels still below ``confidence_stable`` more than ``window`` frames after their creation.
    Returns the old->new index map, or None when nothing was removed."""
    if len(surfels) == 0:
        return None
    drop = (surfels.confidence < confidence_stable) & (frame - surfels.created > window)
    if not bool(drop.any()):
        return None
    return surfels.keep(~drop)
