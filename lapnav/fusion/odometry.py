"""Frame-to-model odometry: point-to-plane ICP + photometric error, Gauss-Newton on SE(3), coarse to fine.

Minimises over the pose ``T_prev_cur`` (current camera in the previous camera frame; the paper's Delta_T^-1)

    E = sum_geo rho((T v_t - v')·n' / s_geo) + w_photo * sum_photo rho((L_{t-1}(pi(T v_t)) - L_t(p)) / s_photo)

* geometric term (paper Eq. 12): v_t the current vertex map, (v', n') the model rendered at the previous pose,
  found by projective association; pairs farther apart than ``icp_max_distance`` or with normals more than
  ``icp_max_angle`` apart are rejected;
* photometric term (paper Eq. 13): intensity of the previous left image, bilinear, at the reprojection of v_t;
* rho = Huber; each term is whitened by a robust (MAD) estimate of its residual scale (at the first iteration of
  each level), so both are unit-free and ``w_photo`` (paper: 1, range 0-10) is their relative weight;
* updates are left-multiplicative, T <- exp(xi) T, xi = (v, w) from the 6x6 normal equations (in float64).

All per-point work is on (3,M)/(6,M) tensors with validity as zero weights (no compaction inside the loop); on
CPU the same per-point work runs as one compiled loop per iteration (lapnav.fusion.odometry_numba).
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
    """One pyramid level of a frame (channel-first maps)."""
    K: torch.Tensor            # (3,3) float32
    vertex: torch.Tensor       # (3,H,W) camera frame
    normal: torch.Tensor       # (3,H,W)
    valid: torch.Tensor        # (H,W) bool
    grad: torch.Tensor         # (3,H,W): intensity 0..1, d/du, d/dv (sampled when this frame is the previous one)


@dataclass
class OdometryResult:
    T_prev_cur: np.ndarray     # 4x4 float64
    inlier_fraction: float     # geometric correspondences / valid current pixels (finest level used)
    residual: float            # m: robust std (1.4826 MAD) of the point-to-plane residuals of the inliers
    photo_residual: float      # RMS intensity residual (0..1) of the photometric samples
    iterations: int


def cross_rows(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise cross product of (3,M) tensors."""
    return torch.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _huber(r_white: torch.Tensor, k: float) -> torch.Tensor:
    a = r_white.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _mad_scale(r: torch.Tensor, ok: torch.Tensor, floor: float, step: int = 4) -> float:
    """1.4826 * median |r| over ``ok`` (from every ``step``-th sample: the scale needs no more)."""
    med = torch.nanmedian(torch.where(ok[::step], r[::step].abs(), float("nan")))
    s = float(1.4826 * med)
    return s if s > floor else floor


def _sample_index(valid: torch.Tensor, stride: int) -> torch.Tensor:
    if stride > 1:
        sub = torch.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid = valid & sub
    return torch.nonzero(valid.view(-1)).squeeze(1)


def _mad_scale_np(r: np.ndarray, ok: np.ndarray, floor: float, step: int = 4) -> float:
    """``_mad_scale`` on NumPy arrays (the lower median, as torch.nanmedian)."""
    a = np.abs(r[::step][ok[::step]])
    if a.size == 0:
        return floor
    k = (a.size - 1) // 2
    s = float(1.4826 * np.partition(a, k)[k])
    return s if s > floor else floor


def _solve(Hm: np.ndarray, bv: np.ndarray) -> np.ndarray | None:
    """xi from the 6x6 normal equations (float64, lightly damped); None when singular or not finite."""
    H64 = np.array(Hm, dtype=np.float64)
    H64 += np.eye(6) * (1e-9 * np.trace(H64) / 6 + 1e-12)
    try:
        xi = -np.linalg.solve(H64, np.asarray(bv, dtype=np.float64))
    except np.linalg.LinAlgError:
        return None
    return xi if np.all(np.isfinite(xi)) else None


def track(cur: list[Level], prev_pred: list[tuple[torch.Tensor, torch.Tensor]], prev: list[Level],
          T_init: np.ndarray, cfg: FusionConfig) -> OdometryResult:
    """Estimate T_prev_cur. ``cur``/``prev`` are frame pyramids (finest first); ``prev_pred`` the model prediction
    (vertex, normal) at the previous pose per level. On CPU with ``cfg.compiled`` the per-point work runs as one
    compiled loop (lapnav.fusion.odometry_numba), else as torch ops."""
    if cfg.compiled and cur[0].vertex.device.type == "cpu":
        return _track_compiled(cur, prev_pred, prev, T_init, cfg)
    return _track_torch(cur, prev_pred, prev, T_init, cfg)


def _track_compiled(cur, prev_pred, prev, T_init, cfg: FusionConfig) -> OdometryResult:
    from .odometry_numba import linearise
    T = np.asarray(T_init, dtype=np.float64).copy()
    cos_max = float(np.cos(cfg.icp_max_angle))
    dmax2 = cfg.icp_max_distance ** 2
    stats = (0.0, float("inf"), float("nan"))
    total_iters = 0
    for lvl in reversed(range(cfg.pyramid_levels)):
        c, (pv, pn), pl = cur[lvl], prev_pred[lvl], prev[lvl]
        st = cfg.strides[lvl]
        valid = c.valid.numpy()
        if st > 1:
            sub = np.zeros_like(valid)
            sub[::st, ::st] = True
            valid = valid & sub
        sel = np.flatnonzero(valid)
        m = int(sel.size)
        if m < 6:
            continue
        pts = c.vertex.numpy().reshape(3, -1)[:, sel]
        nrm = c.normal.numpy().reshape(3, -1)[:, sel]
        inten = c.grad.numpy()[0].reshape(-1)[sel]
        ref_v, ref_n, grad = pv.numpy(), pn.numpy(), pl.grad.numpy()
        fx, fy, cx, cy = (float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2]))
        rg, rp = np.empty(m, np.float64), np.empty(m, np.float64)
        ok, inp = np.empty(m, np.bool_), np.empty(m, np.bool_)
        sg = sp = -1.0                  # robust scales, estimated at the first iteration of each level
        args = (ref_v, ref_n, grad, fx, fy, cx, cy, dmax2, cos_max, float(cfg.w_photo), float(cfg.huber_k))
        for _ in range(cfg.iterations[lvl]):
            if sg < 0:
                linearise(pts, nrm, inten, T, *args, -1.0, -1.0, rg, ok, rp, inp)
                sg = _mad_scale_np(rg, ok, 1e-5)
                sp = _mad_scale_np(rp, inp, 1e-3) if cfg.w_photo > 0 else 1.0
            Hm, bv, n_ok, n_p, sum_rp2 = linearise(pts, nrm, inten, T, *args, sg, sp, rg, ok, rp, inp)
            rp_rms = float(np.sqrt(sum_rp2 / max(n_p, 1))) if cfg.w_photo > 0 else float("nan")
            total_iters += 1
            stats = (n_ok / m, (rg.copy(), ok.copy()) if n_ok else float("inf"), rp_rms)
            if n_ok < 6:
                break
            xi = _solve(Hm, bv)
            if xi is None:
                break
            T = exp_se3(xi) @ T
            if np.linalg.norm(xi[:3]) < cfg.stop_translation and np.linalg.norm(xi[3:]) < cfg.stop_rotation:
                break
    res = stats[1] if isinstance(stats[1], float) else _mad_scale_np(*stats[1], 0.0)
    return OdometryResult(T, stats[0], res, stats[2], total_iters)


def _track_torch(cur, prev_pred, prev, T_init, cfg: FusionConfig) -> OdometryResult:
    T = np.asarray(T_init, dtype=np.float64).copy()
    cos_max = float(np.cos(cfg.icp_max_angle))
    dmax2 = cfg.icp_max_distance ** 2
    dev = cur[0].vertex.device
    stats = (0.0, float("inf"), float("nan"))
    total_iters = 0
    for lvl in reversed(range(cfg.pyramid_levels)):
        c, (pv, pn), pl = cur[lvl], prev_pred[lvl], prev[lvl]
        sel = _sample_index(c.valid, cfg.strides[lvl])
        m = int(sel.numel())
        if m < 6:
            continue
        pts = c.vertex.reshape(3, -1).index_select(1, sel)
        nrm = c.normal.reshape(3, -1).index_select(1, sel)
        inten = c.grad[0].reshape(-1).index_select(0, sel)
        h, w = pv.shape[1:]
        gh, gw = pl.grad.shape[1:]
        fx, fy, cx, cy = (float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2]))
        ref = torch.cat([pv.reshape(3, -1), pn.reshape(3, -1)])                      # (6, h*w)
        grad = pl.grad[None]
        sg = sp = None                  # robust scales, estimated at the first iteration of each level
        for _ in range(cfg.iterations[lvl]):
            Tt = torch.as_tensor(T, dtype=torch.float32, device=dev)
            R, t = Tt[:3, :3], Tt[:3, 3:4]
            p = R @ pts + t
            iz = 1.0 / p[2].clamp_min(1e-6)
            uf = p[0] * iz * fx + cx
            vf = p[1] * iz * fy + cy
            front = p[2] > 1e-6
            # --- geometric: projective association with the model prediction ---
            ui, vi = torch.round(uf), torch.round(vf)
            inb = front & (ui >= 0) & (ui <= w - 1) & (vi >= 0) & (vi <= h - 1)
            flat = torch.where(inb, vi * w + ui, torch.zeros_like(ui)).long()
            g = ref.index_select(1, flat)
            q, qn = g[:3], g[3:]
            d = p - q
            ok = inb & (q[2] > 0) & ((d * d).sum(0) < dmax2) & ((qn * (R @ nrm)).sum(0) > cos_max)
            rg = torch.where(ok, (d * qn).sum(0), 0.0)
            Jg = torch.cat([qn, cross_rows(p, qn)])
            sg = _mad_scale(rg, ok, 1e-5) if sg is None else sg
            wg = torch.where(ok, _huber(rg / sg, cfg.huber_k), 0.0) / (sg * sg)
            Hm = (Jg * wg) @ Jg.T
            bv = Jg @ (wg * rg)
            n_ok = int(ok.sum())
            # --- photometric: previous image at the reprojection ---
            rp_rms = float("nan")
            if cfg.w_photo > 0:
                inp = front & (uf >= 0) & (uf <= gw - 1) & (vf >= 0) & (vf <= gh - 1)
                grid = torch.stack([uf * (2.0 / (gw - 1)) - 1.0, vf * (2.0 / (gh - 1)) - 1.0], -1)
                s = F.grid_sample(grad, grid[None, None], mode="bilinear", padding_mode="border",
                                  align_corners=True)[0, :, 0]
                rp = torch.where(inp, s[0] - inten, 0.0)
                gx, gy = s[1] * (fx * iz), s[2] * (fy * iz)
                a = torch.stack([gx, gy, -(gx * p[0] + gy * p[1]) * iz])
                Jp = torch.cat([a, cross_rows(p, a)])
                sp = _mad_scale(rp, inp, 1e-3) if sp is None else sp
                wp = torch.where(inp, _huber(rp / sp, cfg.huber_k), 0.0) * (cfg.w_photo / (sp * sp))
                Hm = Hm + (Jp * wp) @ Jp.T
                bv = bv + Jp @ (wp * rp)
                n_p = int(inp.sum())
                rp_rms = float(torch.sqrt((rp * rp).sum() / max(n_p, 1)))
            total_iters += 1
            stats = (n_ok / m, (rg, ok) if n_ok else float("inf"), rp_rms)    # residual scale: after the loop
            if n_ok < 6:
                break
            xi = _solve(Hm.double().cpu().numpy(), bv.double().cpu().numpy())
            if xi is None:
                break
            T = exp_se3(xi) @ T
            if np.linalg.norm(xi[:3]) < cfg.stop_translation and np.linalg.norm(xi[3:]) < cfg.stop_rotation:
                break
    res = stats[1] if isinstance(stats[1], float) else _mad_scale(*stats[1], 0.0)
    return OdometryResult(T, stats[0], res, stats[2], total_iters)


def motion_size(T: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of a relative motion."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle(T[:3, :3])
