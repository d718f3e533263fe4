"""Training losses of the paper's Section II-B (all on (B,H,W) disparity tensors in pixels).

Supervised:   L_sup = sum_m w_m * SmoothL1(P^m - P_gt)            (w = 0.75, 0.19, 0.05, 0.01; finest first)
Unsupervised: L_unsup = L_photo + a1 * L_dis + a2 * L_s            (a1 = 0.025, a2 = 0.05)
  L_photo = 1/K sum O * |L - R^w|             R^w: right image bilinearly sampled at x - P (occluded: O = 0)
  L_dis   = 1/K sum (1 - O + a3) * |P - P_sup|   distillation to the frozen supervised model   (a3 = 0.1)
  L_s     = 1/K sum |grad P - grad P_sup|        gradient matching smoothness
O = 1 where a left pixel is visible in the right view (computed from the frozen model's disparity when no ground
truth occlusion is known).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from lapnav.stereo.hsm.model import warp_right_to_left
from lapnav.stereo.training.config import SCALE_WEIGHTS


def valid_disparity(gt: torch.Tensor, max_disp: float | None = None) -> torch.Tensor:
    v = torch.isfinite(gt) & (gt >= 0)
    if max_disp is not None:
        v &= gt <= max_disp
    return v


def multiscale_smooth_l1(
    preds: Sequence[torch.Tensor],
    gt: torch.Tensor,
    weights: Sequence[float] = SCALE_WEIGHTS,
    max_disp: float | None = None,
    return_terms: bool = False,
):
    """Sum over scales of w_m * mean SmoothL1 over the pixels with ground truth (finite, >= 0, <= max_disp)."""
    valid = valid_disparity(gt, max_disp)
    if not valid.any():
        zero = sum(p.sum() * 0 for p in preds)
        return (zero, [0.0] * len(preds)) if return_terms else zero
    target = gt[valid]
    terms = [F.smooth_l1_loss(p[valid], target, reduction="mean") for p in preds]
    total = sum(w * t for w, t in zip(weights, terms))
    return (total, [float(t.detach()) for t in terms]) if return_terms else total


def occlusion_mask(disp: torch.Tensor, tol: float = 0.5, offset: torch.Tensor | float = 0.0) -> torch.Tensor:
    """O (B,H,W) float: 1 where the left pixel is visible in the right view, 0 where it is occluded (a pixel
    further right lands more than ``tol`` px left of it in the right image) or falls outside it (x - d < 0).
    ``offset`` is added to ``disp`` for the outside test (the d0 shift of the training windows)."""
    b, h, w = disp.shape
    x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, w)
    off = torch.as_tensor(offset, device=disp.device, dtype=disp.dtype).reshape(-1, 1, 1)
    f = x - disp
    suffix_min = torch.flip(torch.cummin(torch.flip(f, [-1]), dim=-1).values, [-1])
    nxt = torch.cat([suffix_min[..., 1:], torch.full_like(f[..., :1], float("inf"))], -1)
    visible = (f < nxt + tol) & (f - off >= 0)
    return visible.to(disp.dtype)


def photometric_loss(left: torch.Tensor, right: torch.Tensor, disp: torch.Tensor, occ: torch.Tensor) -> torch.Tensor:
    """1/K sum O |L - R^w| (mean over pixels and channels; images (B,C,H,W), O (B,H,W))."""
    warped = warp_right_to_left(right, disp)
    return (occ.unsqueeze(1) * (left - warped).abs()).mean()


def distillation_loss(disp: torch.Tensor, disp_sup: torch.Tensor, occ: torch.Tensor, alpha3: float = 0.1):
    """1/K sum (1 - O + a3) |P - P_sup|: strongest where photometry cannot help (occlusions)."""
    return ((1.0 - occ + alpha3) * (disp - disp_sup).abs()).mean()


def gradient_matching_loss(disp: torch.Tensor, disp_sup: torch.Tensor) -> torch.Tensor:
    """1/K sum |grad P - grad P_sup| (x and y forward differences)."""
    gx = (disp[..., :, 1:] - disp[..., :, :-1]) - (disp_sup[..., :, 1:] - disp_sup[..., :, :-1])
    gy = (disp[..., 1:, :] - disp[..., :-1, :]) - (disp_sup[..., 1:, :] - disp_sup[..., :-1, :])
    k = disp.numel()
    return (gx.abs().sum() + gy.abs().sum()) / k


def unsupervised_loss(
    left, right, disp, disp_sup, occ, alpha1: float = 0.025, alpha2: float = 0.05, alpha3: float = 0.1
) -> tuple[torch.Tensor, dict]:
    """L_photo + a1 L_dis + a2 L_s; returns (loss, {term: value})."""
    lp = photometric_loss(left, right, disp, occ)
    ld = distillation_loss(disp, disp_sup, occ, alpha3)
    ls = gradient_matching_loss(disp, disp_sup)
    total = lp + alpha1 * ld + alpha2 * ls
    return total, {"photo": float(lp.detach()), "dis": float(ld.detach()), "smooth": float(ls.detach())}
