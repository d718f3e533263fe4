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
CPU the same per-point work runs as one compiled loop per iteration (lapnav.fusion.kernels.odometry_numba).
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

    K: torch.Tensor  # (3,3) float32
    vertex: torch.Tensor  # (3,H,W) camera frame
    normal: torch.Tensor  # (3,H,W)
    valid: torch.Tensor  # (H,W) bool
    grad: torch.Tensor  # (3,H,W): intensity 0..1, d/du, d/dv (sampled when this frame is the previous one)


@dataclass
class OdometryResult:
    T_prev_cur: np.ndarray  # 4x4 float64
    inlier_fraction: float  # geometric correspondences / valid current pixels (finest level used)
    residual: float  # m: robust std (1.4826 MAD) of the point-to-plane residuals of the inliers
    photo_residual: float  # RMS intensity residual (0..1) of the photometric samples
    iterations: int
    information: np.ndarray | None = None  # (6,6) the normal equations of the last linearisation (conditioning)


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


def depth_scaled_condition(H: np.ndarray, median_z: float) -> float:
    """Smallest / largest eigenvalue of a 6x6 system with the rotation block scaled by the median depth (both
    blocks in metres); nan when not finite."""
    if not np.all(np.isfinite(H)):
        return float("nan")
    S = np.diag([1.0, 1.0, 1.0, 1.0 / median_z, 1.0 / median_z, 1.0 / median_z])
    ev = np.linalg.eigvalsh(S @ H @ S)
    return float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0


@dataclass
class LinearSystem:
    """One Gauss-Newton linearisation of a level at a pose."""

    H: np.ndarray  # (6,6) normal equations
    b: np.ndarray  # (6,)
    n_ok: int  # geometric correspondences (inliers)
    m: int  # sampled points of the level
    photo_rms: float  # RMS photometric residual (nan without the photometric term)
    residual: object  # () -> float: robust std of the inliers' point-to-plane residuals


def track(
    cur: list[Level],
    prev_pred: list[tuple[torch.Tensor, torch.Tensor]],
    prev: list[Level],
    T_init: np.ndarray,
    cfg: FusionConfig,
    linearisation=None,
) -> OdometryResult:
    """Estimate T_prev_cur. ``cur``/``prev`` are frame pyramids (finest first); ``prev_pred`` the model prediction
    (vertex, normal) at the previous pose per level. ``linearisation``: one level's per-point work,
    ``torch_level`` (torch ops, any device; the default) or ``compiled_level`` (one numba loop per iteration,
    CPU; the fusion's kernels pick it); the Gauss-Newton loop is the same."""
    linearisation = torch_level if linearisation is None else linearisation
    T = np.asarray(T_init, dtype=np.float64).copy()
    last = None
    total_iters = 0
    for lvl in reversed(range(cfg.odometry.pyramid_levels)):
        linearise = linearisation(cur[lvl], prev_pred[lvl], prev[lvl], cfg.odometry.strides[lvl], cfg)
        if linearise is None:
            continue
        for _ in range(cfg.odometry.iterations[lvl]):
            last = linearise(T)
            total_iters += 1
            if last.n_ok < 6:
                break
            xi = _solve(last.H, last.b)
            if xi is None:
                break
            T = exp_se3(xi) @ T
            if (
                np.linalg.norm(xi[:3]) < cfg.odometry.stop_translation
                and np.linalg.norm(xi[3:]) < cfg.odometry.stop_rotation
            ):
                break
    if last is None:
        return OdometryResult(T, 0.0, float("inf"), float("nan"), total_iters)
    res = last.residual() if last.n_ok else float("inf")
    return OdometryResult(T, last.n_ok / last.m, res, last.photo_rms, total_iters, np.asarray(last.H, np.float64))


def compiled_level(c: Level, pred, pl: Level, stride: int, cfg: FusionConfig):
    """The level's linearisation T -> LinearSystem as a compiled loop (None with fewer than 6 points). The robust
    scales are estimated at the first call (the level's first iteration) and kept."""
    from .kernels.odometry_numba import linearise

    valid = c.valid.numpy()
    if stride > 1:
        sub = np.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid = valid & sub
    sel = np.flatnonzero(valid)
    m = int(sel.size)
    if m < 6:
        return None
    pv, pn = pred
    pts = c.vertex.numpy().reshape(3, -1)[:, sel]
    nrm = c.normal.numpy().reshape(3, -1)[:, sel]
    inten = c.grad.numpy()[0].reshape(-1)[sel]
    fx, fy, cx, cy = (float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2]))
    args = (
        pv.numpy(),
        pn.numpy(),
        pl.grad.numpy(),
        fx,
        fy,
        cx,
        cy,
        cfg.odometry.icp_max_distance**2,
        float(np.cos(cfg.odometry.icp_max_angle)),
        float(cfg.odometry.w_photo),
        float(cfg.odometry.huber_k),
    )
    rg, rp = np.empty(m, np.float64), np.empty(m, np.float64)
    ok, inp = np.empty(m, np.bool_), np.empty(m, np.bool_)
    scales = []

    def step(T: np.ndarray) -> LinearSystem:
        if not scales:
            linearise(pts, nrm, inten, T, *args, -1.0, -1.0, rg, ok, rp, inp)
            scales.extend(
                [_mad_scale_np(rg, ok, 1e-5), _mad_scale_np(rp, inp, 1e-3) if cfg.odometry.w_photo > 0 else 1.0]
            )
        H, b, n_ok, n_p, sum_rp2 = linearise(pts, nrm, inten, T, *args, scales[0], scales[1], rg, ok, rp, inp)
        rp_rms = float(np.sqrt(sum_rp2 / max(n_p, 1))) if cfg.odometry.w_photo > 0 else float("nan")
        r, o = rg.copy(), ok.copy()
        return LinearSystem(H, b, n_ok, m, rp_rms, lambda: _mad_scale_np(r, o, 0.0))

    return step


def torch_level(c: Level, pred, pl: Level, stride: int, cfg: FusionConfig):
    """The level's linearisation T -> LinearSystem as torch ops (any device; None with fewer than 6 points). The
    robust scales are estimated at the first call (the level's first iteration) and kept."""
    sel = _sample_index(c.valid, stride)
    m = int(sel.numel())
    if m < 6:
        return None
    pv, pn = pred
    cos_max = float(np.cos(cfg.odometry.icp_max_angle))
    dmax2 = cfg.odometry.icp_max_distance**2
    dev = c.vertex.device
    pts = c.vertex.reshape(3, -1).index_select(1, sel)
    nrm = c.normal.reshape(3, -1).index_select(1, sel)
    inten = c.grad[0].reshape(-1).index_select(0, sel)
    h, w = pv.shape[1:]
    gh, gw = pl.grad.shape[1:]
    fx, fy, cx, cy = (float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2]))
    ref = torch.cat([pv.reshape(3, -1), pn.reshape(3, -1)])  # (6, h*w)
    grad = pl.grad[None]
    scales = {}

    def step(T: np.ndarray) -> LinearSystem:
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
        if "geo" not in scales:
            scales["geo"] = _mad_scale(rg, ok, 1e-5)
        sg = scales["geo"]
        wg = torch.where(ok, _huber(rg / sg, cfg.odometry.huber_k), 0.0) / (sg * sg)
        Hm = (Jg * wg) @ Jg.T
        bv = Jg @ (wg * rg)
        n_ok = int(ok.sum())
        # --- photometric: previous image at the reprojection ---
        rp_rms = float("nan")
        if cfg.odometry.w_photo > 0:
            inp = front & (uf >= 0) & (uf <= gw - 1) & (vf >= 0) & (vf <= gh - 1)
            grid = torch.stack([uf * (2.0 / (gw - 1)) - 1.0, vf * (2.0 / (gh - 1)) - 1.0], -1)
            s = F.grid_sample(grad, grid[None, None], mode="bilinear", padding_mode="border", align_corners=True)[
                0, :, 0
            ]
            inp = inp & torch.isfinite(s).all(0) & torch.isfinite(inten)  # NaN: a masked pixel (instrument)
            s = torch.where(inp, s, 0.0)
            rp = torch.where(inp, s[0] - inten, 0.0)
            gx, gy = s[1] * (fx * iz), s[2] * (fy * iz)
            a = torch.stack([gx, gy, -(gx * p[0] + gy * p[1]) * iz])
            Jp = torch.cat([a, cross_rows(p, a)])
            if "photo" not in scales:
                scales["photo"] = _mad_scale(rp, inp, 1e-3)
            sp = scales["photo"]
            wp = torch.where(inp, _huber(rp / sp, cfg.odometry.huber_k), 0.0) * (cfg.odometry.w_photo / (sp * sp))
            Hm = Hm + (Jp * wp) @ Jp.T
            bv = bv + Jp @ (wp * rp)
            n_p = int(inp.sum())
            rp_rms = float(torch.sqrt((rp * rp).sum() / max(n_p, 1)))
        return LinearSystem(
            Hm.double().cpu().numpy(), bv.double().cpu().numpy(), n_ok, m, rp_rms, lambda: _mad_scale(rg, ok, 0.0)
        )

    return step


def motion_size(T: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of a relative motion."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle(T[:3, :3])


def median_depth(levels, default: float = 0.05) -> float:
    """The frame's median depth (m) over the valid pixels of its coarsest level; ``default`` without any."""
    z = levels[-1].vertex[2][levels[-1].valid]
    return float(z.median()) if z.numel() else default


def apparent_motion(T: np.ndarray, median_z: float) -> float:
    """The image motion a relative pose implies: translation over the scene's depth + rotation (rad)."""
    t, r = motion_size(T)
    return t / median_z + r
