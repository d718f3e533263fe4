"""Training of the ``sgbm_refine`` refinement network (lapnav.stereo.refine).

* ``supervised``: on pairs with exact disparity (ProceduralStereo): SmoothL1 of the refined disparity against
  the ground truth over the in-view pixels, SGBM's gross mismatches left out (``supervised_loss``), +
  ``conf_weight`` x binary cross-entropy of the confidence against "refined disparity within 1 px of the truth".
* ``unsupervised`` (the paper's fine-tuning, Section II-B): on unlabeled target-domain pairs, L_photo + a1 L_dis
  + a2 L_s (lapnav.stereo.training.losses) with P_sup the disparity of the frozen starting model and O its
  occlusion mask; the confidence is distilled to the frozen model's (``conf_weight`` x BCE), since photometry
  says nothing about it.

Every pair is first run through the tuned SGBM backend once (``prepare``: its disparity, confidence and
answered mask are the network's input); training reads random full-width row bands of ``band`` rows (full
width keeps every right-view match inside the band's right image).  Checkpoints are atomic
(lapnav.stereo.refine.save_refine); a JSON-lines log records the losses.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from lapnav.errors import InputError
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.refine import RefineArch, RefineNet, save_refine, sgbm_inputs
from lapnav.stereo.training.datasets import StereoPair
from lapnav.stereo.training.losses import occlusion_mask, unsupervised_loss


@dataclass
class RefineTrainConfig:
    mode: str = "supervised"  # "supervised" (needs disparity) | "unsupervised" (photometric + distillation)
    steps: int = 1500  # optimiser steps
    batch_size: int = 4
    band: int = 128  # rows of a training band (full image width)
    lr: float = 1e-3  # initial learning rate (cosine decay to lr_final over the steps)
    lr_final: float = 5e-5
    conf_weight: float = 0.1  # weight of the confidence BCE
    gross: float = 3.0  # px: answered SGBM pixels further than this from the truth are left out of L_sup
    alpha1: float = 0.025  # distillation weight (unsupervised, paper)
    alpha2: float = 0.05  # gradient-matching smoothness weight (unsupervised, paper)
    alpha3: float = 0.1  # distillation floor inside visible regions (unsupervised, paper)
    occlusion_tol: float = 0.5  # px, occlusion test on the frozen model's disparity
    threads: int = 0  # torch CPU threads (0 = torch default)
    device: str = "cpu"
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 250
    time_limit_s: float = 0.0  # stop (with a checkpoint) after this many seconds (0 = none)

    def __post_init__(self):
        if self.mode not in ("supervised", "unsupervised"):
            raise InputError(f"train mode must be 'supervised' or 'unsupervised', not {self.mode!r}")
        if self.steps < 1 or self.batch_size < 1 or self.band < 16:
            raise InputError("need steps >= 1, batch_size >= 1 and band >= 16 rows")


@dataclass
class RefineSample:
    left: np.ndarray  # HxWx3 uint8
    right: np.ndarray
    disp: np.ndarray  # HxW float32 px: tuned SGBM's filled disparity
    conf: np.ndarray  # HxW float32: its confidence
    answered: np.ndarray  # HxW float32: 1 where SGBM answered (before the fill)
    gt: np.ndarray | None = None  # HxW float32 px, NaN unknown
    name: str = ""


def search_for(pair: StereoPair, default: tuple[float, float] = (0.0, 128.0)) -> tuple[float, float]:
    """Search range of a training pair: from 0 to its largest true disparity + 8 px rounded up to 16 (as a
    camera's depth range would give), ``default`` without labels."""
    if pair.disp is None or not np.isfinite(pair.disp).any():
        return default
    hi = float(np.nanmax(pair.disp)) + 8.0
    return 0.0, float(16 * math.ceil(hi / 16))


def prepare(
    pairs: Sequence[StereoPair],
    depth_cfg: DepthConfig | None = None,
    search: tuple[float, float] | None = None,
    labels: bool = True,
    field: float | None = None,
) -> list[RefineSample]:
    """Run the tuned SGBM backend on every pair (the refinement's input), with the residual field ``field`` (the
    trained model's ``arch.sgbm_field``; None = a new model's, ``RefineArch.sgbm_field``)."""
    from lapnav.stereo.refine import tuned_sgbm_config
    from lapnav.stereo.sgbm import SgbmBackend

    field = RefineArch.sgbm_field if field is None else field
    sgbm = SgbmBackend(tuned_sgbm_config(depth_cfg or DepthConfig(), field))
    out = []
    for p in pairs:
        lo, hi = search or search_for(p)
        d, c, a, _ = sgbm_inputs(sgbm, p.left, p.right, lo, hi)
        gt = p.disp.astype(np.float32) if (labels and p.disp is not None) else None
        out.append(RefineSample(p.left, p.right, d, c, a, gt, p.name))
    return out


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, np.float32))


def batch_of(samples: Sequence[RefineSample], band: int, rng: np.random.Generator, augment: bool = True) -> dict:
    """Random full-width row bands (one per sample; samples of a batch must share a width)."""
    out = {k: [] for k in ("left", "right", "disp", "conf", "answered", "gt")}
    for s in samples:
        h = s.left.shape[0]
        bh = min(band, h)
        y = int(rng.integers(0, h - bh + 1))
        sl = slice(y, y + bh)
        left = s.left[sl].astype(np.float32) / 255.0
        right = s.right[sl].astype(np.float32) / 255.0
        if augment:
            g = rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3).astype(np.float32)
            left, right = (left * g).clip(0, 1), (right * g * rng.uniform(0.97, 1.03)).clip(0, 1)
        out["left"].append(_t(left.transpose(2, 0, 1)))
        out["right"].append(_t(right.transpose(2, 0, 1)))
        out["disp"].append(_t(s.disp[sl]))
        out["conf"].append(_t(s.conf[sl]))
        out["answered"].append(_t(s.answered[sl]))
        out["gt"].append(_t(s.gt[sl]) if s.gt is not None else torch.full((bh, s.left.shape[1]), float("nan")))
    return {k: torch.stack(v) for k, v in out.items()}


def supervised_loss(pred, conf, gt, start, answered, conf_weight: float = 0.1, gross: float = 3.0):
    """(loss, terms): SmoothL1(pred - gt) over the pixels with ground truth that are in the right view (x - gt
    >= 0), leaving out SGBM's gross mismatches (answered pixels more than ``gross`` px off: a refinement that
    sees the matching cost within 2 px of the answer cannot tell where the true match is; they only teach it
    to move confident answers), + ``conf_weight`` x BCE of the confidence against |pred - gt| < 1 px over all
    in-view pixels with ground truth (there the gross mismatches are what the confidence must flag)."""
    w = gt.shape[-1]
    x = torch.arange(w, device=gt.device, dtype=gt.dtype).view(1, 1, w)
    seen = torch.isfinite(gt) & (x - gt >= 0)
    if not seen.any():
        z = pred.sum() * 0
        return z, {"sup": 0.0, "conf": 0.0}
    fit = seen & ~((answered > 0) & ((start - gt).abs() > gross))
    l_sup = F.smooth_l1_loss(pred[fit], gt[fit]) if fit.any() else pred.sum() * 0
    target = ((pred[seen] - gt[seen]).detach().abs() < 1.0).float()
    l_conf = F.binary_cross_entropy(conf[seen].clamp(1e-5, 1 - 1e-5), target)
    return l_sup + conf_weight * l_conf, {"sup": float(l_sup.detach()), "conf": float(l_conf.detach())}


def photometric_error(model: RefineNet, samples: Sequence[RefineSample], teacher: RefineNet | None = None) -> float:
    """Mean L_photo (occlusion-masked, by the ``teacher``'s or the model's own disparity) of ``model`` over the
    whole frames of ``samples``: the unsupervised objective's main term, for before/after comparisons."""
    from lapnav.stereo.training.losses import photometric_loss

    vals = []
    model.eval()
    with torch.no_grad():
        for s in samples:
            b = batch_of([s], s.left.shape[0], np.random.default_rng(0), augment=False)
            args = (b["left"], b["right"], b["disp"], b["conf"], b["answered"])
            d, _ = model(*args)
            ref = teacher(*args)[0] if teacher is not None else d
            occ = occlusion_mask(ref, 0.5)
            vals.append(float(photometric_loss(b["left"], b["right"], d, occ)))
    return float(np.mean(vals)) if vals else float("nan")


class RefineTrainer:
    """Train ``model`` (new, or the one fine-tuned) on ``samples`` into ``out_dir`` (checkpoint.pt, log.jsonl)."""

    def __init__(
        self,
        cfg: RefineTrainConfig,
        samples: Sequence[RefineSample],
        out_dir,
        model: RefineNet | None = None,
        arch: RefineArch | None = None,
        progress: Callable[[str], None] | None = None,
    ):
        if not len(samples):
            raise InputError("no training pairs")
        if cfg.mode == "supervised" and not any(s.gt is not None for s in samples):
            raise InputError("supervised training needs pairs with ground-truth disparity")
        if cfg.mode == "unsupervised" and model is None:
            raise InputError("unsupervised fine-tuning needs a starting model (the frozen supervised model)")
        self.cfg, self.samples, self.out = cfg, list(samples), Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.progress = progress or (lambda s: None)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)
        self.model = (model or RefineNet(arch)).to(self.device)
        self.teacher = None
        if cfg.mode == "unsupervised":
            self.teacher = copy.deepcopy(self.model).eval()
            for p in self.teacher.parameters():
                p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, betas=(0.9, 0.99))
        self.step = 0
        self.ckpt_path, self.log_path = self.out / "checkpoint.pt", self.out / "log.jsonl"
        # samples grouped by width (a batch shares one)
        self.groups: dict[int, list[RefineSample]] = {}
        for s in self.samples:
            self.groups.setdefault(s.left.shape[1], []).append(s)

    def lr_at(self, step: int) -> float:
        c = self.cfg
        t = min(1.0, step / max(1, c.steps))
        return c.lr_final + 0.5 * (c.lr - c.lr_final) * (1 + math.cos(math.pi * t))

    def train_step(self, batch: dict) -> dict:
        cfg = self.cfg
        self.model.train()
        b = {k: v.to(self.device) for k, v in batch.items()}
        args = (b["left"], b["right"], b["disp"], b["conf"], b["answered"])
        pred, conf = self.model(*args)
        if cfg.mode == "supervised":
            loss, info = supervised_loss(pred, conf, b["gt"], b["disp"], b["answered"], cfg.conf_weight, cfg.gross)
        else:
            with torch.no_grad():
                sup, sup_conf = self.teacher(*args)
                occ = occlusion_mask(sup, cfg.occlusion_tol)
            loss, info = unsupervised_loss(b["left"], b["right"], pred, sup, occ, cfg.alpha1, cfg.alpha2, cfg.alpha3)
            l_conf = F.binary_cross_entropy(conf.clamp(1e-5, 1 - 1e-5), sup_conf)
            loss = loss + cfg.conf_weight * l_conf
            info["conf"] = float(l_conf.detach())
        for g in self.optimizer.param_groups:
            g["lr"] = self.lr_at(self.step)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.optimizer.step()
        self.step += 1
        return {"loss": float(loss.detach()), **info}

    def save(self, extra: dict | None = None) -> Path:
        return save_refine(
            self.ckpt_path, self.model, {"train": asdict(self.cfg), **(extra or {})}, self.optimizer, self.step
        )

    def run(self) -> Path:
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        widths = sorted(self.groups)
        t0 = time.time()
        acc: dict[str, float] = {}
        n = 0
        while self.step < cfg.steps:
            g = self.groups[widths[int(rng.integers(0, len(widths)))]]
            idx = rng.integers(0, len(g), cfg.batch_size)
            info = self.train_step(batch_of([g[i] for i in idx], cfg.band, rng))
            for k, v in info.items():
                acc[k] = acc.get(k, 0.0) + v
            n += 1
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                rec = {"step": self.step, "lr": self.lr_at(self.step), "time_s": round(time.time() - t0, 1)}
                rec.update({k: v / n for k, v in acc.items()})
                with open(self.log_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                self.progress(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items()))
                acc, n = {}, 0
            if self.step % cfg.checkpoint_every == 0:
                self.save()
            if cfg.time_limit_s and time.time() - t0 >= cfg.time_limit_s:
                break
        return self.save()


# ----------------------------------------------------------------------------------------------------------------
# the recipe of the shipped weights (lapnav/weights/sgbm_refine.pt)
# ----------------------------------------------------------------------------------------------------------------
def training_scenes(n: int = 400, seed: int = 0):
    """The procedural scenes the shipped weights were trained on: ProceduralStereo 320x256 with the disparity
    spans of a laparoscope (smallest disparity 2-35 px, tissue spread 4-45 px, instruments up to 30 px nearer),
    not the default's (up to ~190 px at 320 px wide, 3x what real pairs show)."""
    from lapnav.stereo.training.datasets import ProceduralConfig, ProceduralStereo

    return ProceduralStereo(n, seed=seed, cfg=ProceduralConfig(disp_min=(2.0, 35.0), disp_depth=(4.0, 45.0)))


def main(argv=None) -> int:
    """``python -m lapnav.stereo.training.refine_train --out DIR``: the supervised training of the shipped
    weights (procedural scenes only), then ``export`` DIR/checkpoint.pt without the optimiser state."""
    import argparse

    ap = argparse.ArgumentParser(description="supervised training of the sgbm_refine weights on procedural scenes")
    ap.add_argument("--out", required=True)
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=RefineTrainConfig.steps)
    ap.add_argument("--band", type=int, default=96)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--time-limit", type=float, default=0.0)
    ap.add_argument("--init", default="", help="continue from these weights (a new optimiser)")
    args = ap.parse_args(argv)
    from lapnav.stereo.refine import load_refine

    t0 = time.time()
    model = load_refine(args.init) if args.init else None
    samples = prepare(training_scenes(args.pairs, args.seed), field=model.arch.sgbm_field if model else None)
    print(f"prepared {len(samples)} scenes in {time.time() - t0:.0f} s", flush=True)
    cfg = RefineTrainConfig(
        steps=args.steps, band=args.band, threads=args.threads, time_limit_s=args.time_limit, log_every=50
    )
    RefineTrainer(cfg, samples, args.out, model=model, progress=lambda s: print(s, flush=True)).run()
    return 0


def export(checkpoint, out, extra: dict | None = None) -> Path:
    """A deployable copy of a checkpoint: weights + architecture + provenance, no optimiser state."""
    from lapnav.stereo.refine import load_refine, load_refine_state

    state = load_refine_state(checkpoint)
    return save_refine(out, load_refine(checkpoint), {**state.get("extra", {}), **(extra or {})}, step=state["step"])


if __name__ == "__main__":
    raise SystemExit(main())
