"""The ``sgbm_refine`` depth backend: tuned SGBM (lapnav.stereo.sgbm) followed by a small learned refinement.

The classical path answers 80-85 % of the pixels well; its errors sit in the filled holes, at depth edges and
in the sub-pixel staircase.  A small residual CNN (``RefineNet``, ~30 k parameters) looks at

* the left grey image and its horizontal gradient, both normalised by the local contrast,
* SGBM's disparity as a local relief (disparity minus its 9x9 mean: the network never sees the absolute
  disparity, so it is the same for any rig and search range), SGBM's confidence and which pixels SGBM answered
  (the others are the edge-aware fill),
* a local matching cost around SGBM's answer: the 3x3-averaged absolute grey difference between the left image
  and the right image sampled at x - d - k for k in ``COST_OFFSETS`` px, as its shape (each over their mean)
  and its level (log of the mean),

and predicts a disparity residual (added to SGBM's disparity; at most ``answered_bound`` px where SGBM answered,
free in the filled holes) and a refined confidence (the probability that
the refined disparity is within 1 px of the truth).  Features are computed at full resolution; the network works
at full, 1/2 and 1/4 resolution (a small U-Net, dilated convolutions at 1/4 for the context holes need).

Weights: ``refine_weights`` ("" = lapnav/weights/sgbm_refine.pt, trained on procedural scenes with exact
disparity only: ``lapnav.stereo.training.refine_train``).  ``lapnav train-depth --model sgbm_refine --mode
unsupervised`` fine-tunes it without labels on one's own frames (the paper's L_photo + a1 L_dis + a2 L_s).
A checkpoint says which SGBM answers it refines (``RefineArch.sgbm_field``: the de-biasing's residual field of its
input; the shipped model predates the field, 0) and the backend runs SGBM so, whatever ``debias_field`` says.
With ``conf_residual`` (new models) the confidence is a learned change of SGBM's own, so a new network (zero head)
is exactly tuned sgbm: ``--init identity`` fine-tunes from there.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import InputError
from ..torch_device import torch_device
from .backends import register_backend
from .config import DepthConfig

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED = "sgbm_refine.pt"
FORMAT = "lapnav-sgbm-refine"
COST_OFFSETS = (-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0)  # px around SGBM's disparity of the cost features
IN_CHANNELS = 5 + len(COST_OFFSETS) + 1


@dataclass
class RefineArch:
    c_full: int = 8  # channels at full resolution
    c_half: int = 16  # at 1/2
    c_quarter: int = 32  # at 1/4
    dilations: tuple = (1, 2, 4, 8, 1)  # residual 3x3 convolutions at 1/4
    answered_bound: float = 1.5  # px: largest correction of a pixel SGBM answered (tanh-bounded)
    # the input the weights expect: tuned SGBM with this residual field (DepthConfig.debias_field, sample steps);
    # a checkpoint saved before the field existed carries none and is read as 0 (the curve only)
    sgbm_field: float = 1.0
    # confidence output: True = a learned change of SGBM's own confidence c (c + c(1 - c) tanh(head)), so that the
    # untrained network (zero head) is exactly tuned SGBM, answers and confidence; False = an absolute P(|error|
    # < 1 px) (the first shipped model; checkpoints without the key)
    conf_residual: bool = True


def warp(img: torch.Tensor, x_src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(img (B,C,H,Wr) sampled bilinearly at columns x_src (B,H,W) of the same rows, in-bounds mask (B,H,W))."""
    b, _, h, wr = img.shape
    ys = torch.arange(h, device=img.device, dtype=img.dtype).view(1, h, 1).expand_as(x_src)
    gx = 2.0 * x_src / max(wr - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    out = F.grid_sample(img, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border", align_corners=True)
    inside = (x_src >= 0) & (x_src <= wr - 1)
    return out, inside


def source_columns(disp: torch.Tensor, shift: torch.Tensor | None = None) -> torch.Tensor:
    """Columns x + shift - d (B,H,W) of the right image that left pixels x with disparity d match (``shift``:
    per-sample offset of the right image's first column, for training crops whose right view extends left)."""
    b, h, w = disp.shape
    x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, w)
    s = 0.0 if shift is None else shift.to(disp.dtype).view(-1, 1, 1)
    return x + s - disp


def _grey(rgb: torch.Tensor) -> torch.Tensor:
    return (0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2]).unsqueeze(1)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    return F.avg_pool2d(F.pad(x, (k // 2,) * 4, mode="replicate"), k, stride=1)


def features(left, right, disp, conf, answered, shift=None) -> torch.Tensor:
    """The network's input (B, IN_CHANNELS, H, W) from left (B,3,H,W) and right (B,3,H,Wr) in [0, 1], SGBM's
    finite disparity, confidence and answered mask (B,H,W).  Everything photometric is normalised by the local
    contrast (the network sees the shape of the texture and of the cost curve, not their magnitude: procedural
    training scenes are low-contrast, real ones often are not), the disparity only as a local relief."""
    gl, gr = _grey(left), _grey(right)
    mean = _box(gl, 9)
    std = (_box((gl - mean) ** 2, 9)).clamp_min(0).sqrt()
    texture = (gl - mean) / (std + 0.02)
    gx = F.pad(gl[..., :, 2:] - gl[..., :, :-2], (1, 1, 0, 0), mode="replicate")
    gx = gx / (_box(gx.abs(), 9) + 0.01)
    relief = disp.unsqueeze(1) - _box(disp.unsqueeze(1), 9)
    x0 = source_columns(disp, shift)
    costs = []
    for k in COST_OFFSETS:
        wr, inside = warp(gr, x0 - k)
        costs.append(_box((gl - wr).abs() * inside.unsqueeze(1), 3))
    costs = torch.cat(costs, 1)
    level = costs.mean(1, keepdim=True)
    return torch.cat(
        [
            texture,
            gx,
            relief / 4.0,
            conf.unsqueeze(1),
            answered.unsqueeze(1),
            costs / (level + 0.005),
            torch.log(level + 0.005) + 3.0,
        ],
        1,
    )


def _conv(cin, cout, stride=1, dilation=1):
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation)


class RefineNet(nn.Module):
    """Residual U-Net at full / half / quarter resolution: features -> (disparity residual px, confidence logit)."""

    def __init__(self, arch: RefineArch | None = None):
        super().__init__()
        a = self.arch = arch or RefineArch()
        self.stem = nn.Sequential(_conv(IN_CHANNELS, a.c_full), nn.ReLU(True), _conv(a.c_full, a.c_full), nn.ReLU(True))
        self.down1 = nn.Sequential(
            _conv(a.c_full, a.c_half, 2), nn.ReLU(True), _conv(a.c_half, a.c_half), nn.ReLU(True)
        )
        self.down2 = nn.Sequential(_conv(a.c_half, a.c_quarter, 2), nn.ReLU(True))
        self.context = nn.ModuleList([_conv(a.c_quarter, a.c_quarter, dilation=d) for d in a.dilations])
        self.up1 = nn.Sequential(_conv(a.c_quarter + a.c_half, a.c_half), nn.ReLU(True))
        self.up0 = nn.Sequential(_conv(a.c_half + a.c_full, a.c_full), nn.ReLU(True))
        self.head = nn.Conv2d(a.c_full, 3, 1)  # answered-pixel correction, filled-pixel correction, confidence
        nn.init.zeros_(self.head.weight)  # starts as the identity: SGBM's disparity (and confidence, conf_residual)
        nn.init.zeros_(self.head.bias)

    def arch_dict(self) -> dict:
        return asdict(self.arch)

    def forward(self, left, right, disp, conf, answered, shift=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(refined disparity (B,H,W) px, confidence (B,H,W) in [0, 1])."""
        x = features(left, right, disp, conf, answered, shift)
        f0 = self.stem(x)
        f1 = self.down1(f0)
        f2 = self.down2(f1)
        for c in self.context:
            f2 = F.relu(f2 + c(f2))
        u1 = self.up1(torch.cat([F.interpolate(f2, size=f1.shape[-2:], mode="bilinear", align_corners=False), f1], 1))
        u0 = self.up0(torch.cat([F.interpolate(u1, size=f0.shape[-2:], mode="bilinear", align_corners=False), f0], 1))
        out = self.head(u0)
        # an answered pixel moves by at most answered_bound (sub-pixel and small corrections: SGBM's answers are
        # mostly right and a refinement must not trade them for its hole filling); a filled one freely
        # a filled pixel whose match lies left of the right image (x - d < 0: the left band, where the training
        # loss has no say) keeps the classical fill
        w = disp.shape[-1]
        x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, w)
        s = 0.0 if shift is None else shift.to(disp.dtype).view(-1, 1, 1)
        in_view = (x + s - disp >= 0).to(disp.dtype)
        corr = answered * self.arch.answered_bound * torch.tanh(out[:, 0])
        corr = corr + (1 - answered) * in_view * 4.0 * out[:, 1]
        if self.arch.conf_residual:  # c + c(1 - c) tanh(h): in [c^2, 2c - c^2] within [0, 1], exactly c at h = 0
            return disp + corr, conf + conf * (1 - conf) * torch.tanh(out[:, 2])
        return disp + corr, torch.sigmoid(out[:, 2])


# ----------------------------------------------------------------------------------------------------------------
# weights
# ----------------------------------------------------------------------------------------------------------------
def shipped_weights() -> Path:
    p = WEIGHTS_DIR / SHIPPED
    if not p.is_file():
        raise InputError(f"{p}: the shipped sgbm_refine model is missing (set refine_weights to a checkpoint)")
    return p


def save_refine(path, model: RefineNet, extra: dict | None = None, optimizer=None, step: int = 0) -> Path:
    """Atomic write (temp file + rename) of the weights, architecture and (optionally) the optimiser state."""
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"format": FORMAT, "version": 1, "arch": model.arch_dict(), "model": model.state_dict(), "step": step}
    state["extra"] = extra or {}
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_refine_state(path) -> dict:
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise InputError(
            f"{path}: cannot read sgbm_refine weights ({str(e).splitlines()[0] if str(e) else e})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or "model" not in state:
        raise InputError(f"{path}: not a lapnav sgbm_refine checkpoint")
    return state


def load_refine(path="", device: str = "cpu") -> RefineNet:
    """A RefineNet in eval mode ("" = the shipped weights)."""
    path = Path(path) if path else shipped_weights()
    if not path.is_file():
        raise InputError(f"{path}: sgbm_refine weights not found")
    state = load_refine_state(path)
    a = state["arch"]
    a = {"sgbm_field": 0.0, "conf_residual": False, **a, "dilations": tuple(a.get("dilations", RefineArch.dilations))}
    model = RefineNet(RefineArch(**a))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        raise InputError(f"{path}: weights do not match their architecture ({str(e).splitlines()[0]})") from None
    return model.to(torch_device(device)).eval()


# ----------------------------------------------------------------------------------------------------------------
# the backend
# ----------------------------------------------------------------------------------------------------------------
def tuned_sgbm_config(cfg: DepthConfig, field: float) -> DepthConfig:
    """``cfg`` as an ``sgbm`` configuration (the tuned classical path the refinement starts from), with the
    de-biasing's residual field ``field`` of the weights' input (``RefineArch.sgbm_field``): a refinement corrects
    what it was trained on, and weights trained on SGBM's answers without the field (the first shipped model)
    lose accuracy on answers with it, and the reverse."""
    import dataclasses

    return dataclasses.replace(cfg, backend="sgbm", debias_field=field)


def sgbm_inputs(sgbm, left: np.ndarray, right: np.ndarray, d_min: float, d_max: float):
    """(filled disparity, confidence, answered mask, holes) of the tuned SGBM backend ``sgbm`` (SgbmBackend):
    exactly what its ``disparity`` returns, plus which pixels the matcher answered before the fill.  Pixels still
    without a disparity (``holes``: a fill limit) carry the median disparity, confidence 0 and answered 0."""
    c = sgbm.cfg
    d = sgbm.matched_disparity(left, right, d_min, d_max)
    if c.sgbm_debias:
        d = sgbm.debiased((left, right), d)
    answered = np.isfinite(d)
    disp, conf = sgbm.refine(d)
    disp = np.asarray(disp, np.float32)
    holes = ~np.isfinite(disp)
    if holes.any():
        fill = float(np.nanmedian(disp)) if not holes.all() else 0.5 * (d_min + d_max)
        disp = np.where(holes, np.float32(fill), disp)
        conf = np.where(holes, np.float32(0.0), conf)
    return disp, np.asarray(conf, np.float32), answered.astype(np.float32), holes


def _image_tensor(img: np.ndarray, device) -> torch.Tensor:
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(img[..., :3].transpose(2, 0, 1)).astype(np.float32) / 255.0)[None].to(
        device
    )


class SgbmRefineBackend:
    """DisparityBackend: tuned SGBM + RefineNet (see module doc)."""

    name = "sgbm_refine"

    def __init__(self, cfg: DepthConfig, model: RefineNet | None = None):
        from .sgbm import SgbmBackend

        self.cfg = cfg
        self.model = model if model is not None else load_refine(cfg.refine_weights, cfg.device)
        self.sgbm = SgbmBackend(tuned_sgbm_config(cfg, self.model.arch.sgbm_field))
        self.device = next(self.model.parameters()).device

    def searched_interval(self, d_min: float, d_max: float, width: int) -> tuple[float, float]:
        return self.sgbm.searched_interval(d_min, d_max, width)

    @torch.no_grad()
    def refine_arrays(self, left, right, disp, conf, answered) -> tuple[np.ndarray, np.ndarray]:
        dev = self.device
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))[None].to(dev)  # noqa: E731
        self.model.eval()
        d, c = self.model(_image_tensor(left, dev), _image_tensor(right, dev), t(disp), t(conf), t(answered))
        return d[0].cpu().numpy(), c[0].cpu().numpy()

    def disparity(self, left_rect: np.ndarray, right_rect: np.ndarray, d_min: float, d_max: float):
        disp, conf, answered, holes = sgbm_inputs(self.sgbm, left_rect, right_rect, d_min, d_max)
        d, c = self.refine_arrays(left_rect, right_rect, disp, conf, answered)
        w = d.shape[1]
        x = np.arange(w, dtype=np.float32)[None, :]
        # where SGBM's match lies left of the right image (the left band) the photometry says nothing: its
        # answer and confidence stay, as tuned sgbm publishes them; elsewhere a refined match must stay in view,
        # and a refinement must not move an answer further out of the searched range than SGBM's own
        band = x - disp < 0
        d, c = np.where(band, disp, d), np.where(band, conf, c)
        out_low, out_high = (d < d_min - 1.0) & (d < disp), (d > d_max + 1.0) & (d > disp)
        bad = holes | ~np.isfinite(d) | (~band & (x - d < 0)) | out_low | out_high
        d = np.where(bad, np.float32(np.nan), d).astype(np.float32)
        c = np.where(bad, np.float32(0.0), c).astype(np.float32)
        return d, c


register_backend("sgbm_refine", SgbmRefineBackend)


def parameter_count(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def refine_flops(width: int, height: int, arch: RefineArch | None = None) -> float:
    """Multiply-adds of one forward pass at ``width`` x ``height`` (convolutions only)."""
    a = arch or RefineArch()
    full, half, quarter = (
        width * height,
        math.ceil(width / 2) * math.ceil(height / 2),
        math.ceil(width / 4) * math.ceil(height / 4),
    )
    k = 9
    macs = (
        full * k * (IN_CHANNELS * a.c_full + a.c_full * a.c_full + (a.c_half + a.c_full) * a.c_full)
        + full * 3 * a.c_full
    )
    macs += half * k * (a.c_full * a.c_half + a.c_half * a.c_half + (a.c_quarter + a.c_half) * a.c_half)
    macs += quarter * k * (a.c_half * a.c_quarter + len(a.dilations) * a.c_quarter * a.c_quarter)
    return float(macs)


__all__ = ["RefineArch", "RefineNet", "SgbmRefineBackend", "load_refine", "save_refine", "sgbm_inputs"]
