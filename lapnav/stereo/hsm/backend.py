"""The ``hsm`` depth backend: HSM disparity on rectified pairs, searched over [d_min, d_max].

The search window is handled exactly: the right image is shifted by d0 = floor(d_min) px, the network searches
[0, d_max - d0] and d0 is added back; ``hsm_input_scale`` resizes the images before the network (disparities
are scaled back). Pixels whose estimate falls outside [d_min, d_max] or whose match lies left of the right
image (x - d < 0) are NaN; confidence = 1 - normalised entropy of the finest cost volume.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from lapnav.errors import InputError
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.hsm.model import HSMNet
from lapnav.torch_device import torch_device

log = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent.parent.parent / "weights"
SHIPPED = "hsm_lapnav.pt"


def shipped_weights() -> Path:
    """The checkpoint shipped in lapnav/weights/ (InputError when the package was installed without it)."""
    p = WEIGHTS_DIR / SHIPPED
    if not p.is_file():
        raise InputError(f"{p}: the shipped HSM model is missing (set hsm_weights to a checkpoint)")
    return p


def load_model(path: str | Path = "", device: str = "cpu") -> HSMNet:
    """An HSM network in eval mode from a lapnav checkpoint ("" = the shipped model)."""
    from lapnav.stereo.training.train import load_checkpoint, model_from_checkpoint

    path = Path(path) if path else shipped_weights()
    if not path.is_file():
        raise InputError(f"{path}: HSM weights not found")
    state = load_checkpoint(path, "cpu")
    state["model"] = {k: (v.float() if v.is_floating_point() else v) for k, v in state["model"].items()}
    return model_from_checkpoint(state, "cpu").to(torch_device(device)).eval()


def _to_tensor(img: np.ndarray, device) -> torch.Tensor:
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(f"hsm: expected HxWx3 RGB or HxW mono images, got shape {img.shape}")
    img = img[..., :3]
    scale = 255.0 if img.dtype == np.uint8 else (65535.0 if img.dtype == np.uint16 else 1.0)
    t = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)).astype(np.float32) / scale)
    return t.unsqueeze(0).to(device)


class HSMBackend:
    """``disparity(left_rect, right_rect, d_min, d_max) -> (disp (H,W) float32 px NaN invalid, conf (H,W))``."""

    def __init__(self, cfg: DepthConfig):
        self.cfg = cfg
        self.model = load_model(cfg.hsm_weights, cfg.device)
        self.device = next(self.model.parameters()).device
        w = self.model.arch.width
        if not math.isclose(w, cfg.hsm_width):
            log.info("hsm: checkpoint width %.3g used (hsm_width %.3g applies to new networks only)", w, cfg.hsm_width)
        if not cfg.hsm_input_scale > 0:
            raise InputError(f"hsm_input_scale must be > 0, got {cfg.hsm_input_scale}")

    @torch.no_grad()
    def disparity(
        self, left_rect: np.ndarray, right_rect: np.ndarray, d_min: float, d_max: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if np.shape(left_rect)[:2] != np.shape(right_rect)[:2]:
            raise InputError(f"hsm: left {np.shape(left_rect)} and right {np.shape(right_rect)} differ in size")
        if self.cfg.hsm_max_disparity > 0:
            d_max = float(self.cfg.hsm_max_disparity)
        d_min = max(0.0, float(d_min))
        if not d_max > d_min:
            raise InputError(f"hsm: empty disparity range [{d_min}, {d_max}]")
        h, w = np.shape(left_rect)[:2]
        s = float(self.cfg.hsm_input_scale)
        left, right = np.asarray(left_rect), np.asarray(right_rect)
        if s != 1.0:
            size = (max(8, int(round(w * s))), max(8, int(round(h * s))))
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            sx = size[0] / w
        else:
            sx = 1.0
        d0 = int(math.floor(d_min * sx))
        span = int(math.ceil(d_max * sx)) - d0 + 1
        from lapnav.stereo.training.datasets import shift_right

        lt = _to_tensor(left, self.device)
        rt = shift_right(_to_tensor(right, self.device), d0)
        outs, conf = self.model(lt, rt, span, with_confidence=True)
        disp = (outs[0][0] + d0).float().cpu().numpy()
        conf = conf[0].float().cpu().numpy()
        if s != 1.0:
            disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_LINEAR) / sx
            conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_LINEAR)
        disp = disp.astype(np.float32)
        xs = np.arange(w, dtype=np.float32)[None, :]
        bad = ~np.isfinite(disp) | (disp < d_min - 1.0) | (disp > d_max + 1.0) | (xs - disp < 0)
        disp[bad] = np.nan
        conf = np.clip(conf, 0.0, 1.0).astype(np.float32)
        conf[bad] = 0.0
        return disp, conf
