"""Frame-to-model odometry: point-to-plane ICP + photometric error, Gauss-Newton on SE(3), coarse to fine.

Minimises over the pose ``T_prev_cur`` (current camera in the previous camera frame)

    E = sum_geo rho((T v_t - v')·n' / s_geo) + w_photo * sum_photo rho((L_{t-1}(pi(T v_t)) - L_t(p)) / s_photo)

* geometric term (paper Eq. 12): v_t the current vertex map, (v', n') the model rendered at the previous pose,
  looked up by projective association; correspondences farther than ``icp_max_distance`` or with normals more
  than ``icp_max_angle`` apart are rejected;
* photometric term (paper Eq. 13): intensity of the previous left image, bilinear, at the reprojection of v_t;
* rho = Huber; each term is whitened by a robust (MAD) estimate of its residual scale at every iteration, so the
  two terms are unit-free and ``w_photo`` (paper: 1, range 0-10) is their relative weight;
* updates are left-multiplicative, T <- exp(xi) T, with xi = (v, w) solved from the 6x6 normal equations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import exp_se3, rotation_angle
from .config import FusionConfig


@dataclass
class Level:
    """One pyramid level of a frame."""
    K: torch.Tensor            # (3,3) float32
    vertex: torch.Tensor       # (H,W,3) camera frame, NaN invalid
    normal: torch.Tensor       # (H,W,3)
    valid: torch.Tensor        # (H,W) bool
    intensity: torch.Tensor    # (H,W) float32 0..1
    grad: torch.Tensor         # (3,H,W): intensity, d/du, d/dv (for bilinear sampling as the previous frame)


@dataclass
class OdometryResult:
    T_prev_cur: np.ndarray     # 4x4 float64
    inlier_fraction: float     # geometric correspondences / valid current pixels (finest level used)
    residual: float            # m: RMS point-to-plane residual of the geometric inliers
    photo_residual: float      # RMS intensity residual (0..1) of the photometric samples
    iterations: int


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _huber(r_white: torch.Tensor, k: float) -> torch.Tensor:
    a = r_white.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _mad_scale(r: torch.Tensor, floor: float) -> float:
    if r.numel() == 0:
        return floor
    return max(float(1.4826 * r.abs().median()), floor)


def _sample_points(level: Level, stride: int):
    valid = level.valid
    if stride > 1:
        sub = torch.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid = valid & sub
    vv, uu = torch.nonzero(valid, as_tuple=True)
    return level.vertex[vv, uu], level.normal[vv, uu], level.intensity[vv, uu]


def track(cur: list[Level], prev_pred: list[tuple[torch.Tensor, torch.Tensor]], prev: list[Level],
          T_init: np.ndarray, cfg: FusionConfig) -> OdometryResult:
    """Estimate T_prev_cur. ``cur``/``prev`` are frame pyramids (finest first); ``prev_pred`` the model prediction
    (vertex, normal) at the previous pose per level."""
    T = np.asarray(T_init, dtype=np.float64).copy()
    cos_max = float(np.cos(cfg.icp_max_angle))
    dev = cur[0].vertex.device
    stats = (0.0, float("inf"), float("inf"))
    total_iters = 0
    for lvl in reversed(range(cfg.pyramid_levels)):
        c, pv, pl = cur[lvl], prev_pred[lvl], prev[lvl]
        pts, nrm, inten = _sample_points(c, cfg.finest_stride if lvl == 0 else 1)
        m = int(pts.shape[0])
        if m < 6:
            continue
        h, w = pv[0].shape[:2]
        fx, fy, cx, cy = (float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2]))
        ref_v = pv[0].reshape(-1, 3)
        ref_n = pv[1].reshape(-1, 3)
        grad = pl.grad[None]
        gh, gw = pl.grad.shape[1:]
        for it in range(cfg.iterations[lvl]):
            Tt = torch.as_tensor(T, dtype=torch.float32, device=dev)
            R, t = Tt[:3, :3], Tt[:3, 3]
            p = pts @ R.T + t
            z = p[:, 2].clamp_min(1e-6)
            uf = p[:, 0] / z * fx + cx
            vf = p[:, 1] / z * fy + cy
            # --- geometric: projective association with the model prediction ---
            ui, vi = torch.round(uf).long(), torch.round(vf).long()
            inb = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (p[:, 2] > 1e-6)
            flat = (vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1))
            q = ref_v[flat]
            qn = ref_n[flat]
            d = p - q
            ok = inb & torch.isfinite(q[:, 0]) & ((d * d).sum(1) < cfg.icp_max_distance ** 2) \
                & ((qn * (nrm @ R.T)).sum(1) > cos_max)
            gi = torch.nonzero(ok).squeeze(1)
            rg = (d[gi] * qn[gi]).sum(1)
            Jg = torch.cat([qn[gi], _cross(p[gi], qn[gi])], 1)
            sg = _mad_scale(rg, 1e-5)
            wg = _huber(rg / sg, cfg.huber_k) / (sg * sg)
            Hm = (Jg * wg[:, None]).T @ Jg
            bv = (Jg * (wg * rg)[:, None]).sum(0)
            # --- photometric: previous image at the reprojection ---
            rp = torch.zeros(0, device=dev)
            if cfg.w_photo > 0:
                inp = (uf >= 0) & (uf <= gw - 1) & (vf >= 0) & (vf <= gh - 1) & (p[:, 2] > 1e-6)
                pi_ = torch.nonzero(inp).squeeze(1)
                if pi_.numel() >= 6:
                    grid = torch.stack([uf[pi_] * (2.0 / (gw - 1)) - 1.0, vf[pi_] * (2.0 / (gh - 1)) - 1.0], -1)
                    s = F.grid_sample(grad, grid[None, None], mode="bilinear", align_corners=True)[0, :, 0]
                    rp = s[0] - inten[pi_]
                    pp, zz = p[pi_], z[pi_]
                    gx, gy = s[1] * fx / zz, s[2] * fy / zz
                    a = torch.stack([gx, gy, -(gx * pp[:, 0] + gy * pp[:, 1]) / zz], 1)
                    Jp = torch.cat([a, _cross(pp, a)], 1)
                    sp = _mad_scale(rp, 1e-3)
                    wp = cfg.w_photo * _huber(rp / sp, cfg.huber_k) / (sp * sp)
                    Hm = Hm + (Jp * wp[:, None]).T @ Jp
                    bv = bv + (Jp * (wp * rp)[:, None]).sum(0)
            total_iters += 1
            stats = (gi.numel() / m, float(torch.sqrt((rg * rg).mean())) if rg.numel() else float("inf"),
                     float(torch.sqrt((rp * rp).mean())) if rp.numel() else float("nan"))
            if gi.numel() < 6:
                break
            H64 = Hm.double().cpu().numpy()
            b64 = bv.double().cpu().numpy()
            H64 += np.eye(6) * (1e-9 * np.trace(H64) / 6 + 1e-12)
            try:
                xi = -np.linalg.solve(H64, b64)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(xi)):
                break
            T = exp_se3(xi) @ T
            if np.linalg.norm(xi[:3]) < 1e-7 and np.linalg.norm(xi[3:]) < 1e-6:
                break
    return OdometryResult(T, stats[0], stats[1], stats[2], total_iters)


def motion_size(T: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of a relative motion."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle(T[:3, :3])
