"""HSM training: supervised multi-scale regression and the paper's unsupervised fine-tuning, with checkpoints
(resume restores model, optimiser, step and epoch) and a JSON-lines loss log.

Defaults are the paper's (Section III-B): Adam beta = (0.9, 0.99), batch 4, lr 2e-5 halved at epochs 5/10/15,
w_m = (0.75, 0.19, 0.05, 0.01), a1 = 0.025, a2 = 0.05, a3 = 0.1. Training from scratch needs a larger lr
(the shipped model used 1e-3 for the supervised pre-training, see docs/training.md).
"""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields
from pathlib import Path

import torch

from lapnav.errors import InputError
from lapnav.stereo.hsm.model import HSMArch, HSMNet
from lapnav.stereo.training.config import StereoTrainConfig
from lapnav.stereo.training.datasets import StereoCrops, StereoPair, collate
from lapnav.stereo.training.losses import multiscale_smooth_l1, occlusion_mask, unsupervised_loss


def lr_at_epoch(cfg: StereoTrainConfig, epoch: int) -> float:
    """The step schedule: lr * gamma^(number of milestones <= epoch) (epochs counted from 0)."""
    return cfg.lr * cfg.lr_gamma ** sum(1 for m in cfg.lr_milestones if epoch >= m)


# ----------------------------------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------------------------------
def save_checkpoint(
    path: str | os.PathLike,
    model: HSMNet,
    optimizer=None,
    step: int = 0,
    epoch: int = 0,
    cfg: StereoTrainConfig | None = None,
    extra: dict | None = None,
) -> Path:
    """Atomic write (temp file + rename) of model weights, architecture and training state."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": "lapnav-hsm",
        "version": 1,
        "arch": model.arch_dict(),
        "model": model.state_dict(),
        "step": step,
        "epoch": epoch,
        "config": asdict(cfg) if cfg else None,
        "extra": extra or {},
    }
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike, device: str = "cpu") -> dict:
    try:
        state = torch.load(str(path), map_location=device, weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise InputError(f"{path}: cannot read HSM checkpoint ({str(e).splitlines()[0] if str(e) else e})") from None
    if not isinstance(state, dict) or state.get("format") != "lapnav-hsm" or "model" not in state:
        raise InputError(f"{path}: not a lapnav HSM checkpoint")
    return state


def model_from_checkpoint(state: dict, device: str = "cpu") -> HSMNet:
    names = {f.name for f in fields(HSMArch)}
    arch = HSMArch(**{k: v for k, v in state["arch"].items() if k in names})
    model = HSMNet(arch)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        raise InputError(f"HSM checkpoint does not match its architecture ({str(e).splitlines()[0]})") from None
    return model.to(device)


def export_weights(
    checkpoint: str | os.PathLike, out: str | os.PathLike, half: bool = False, extra: dict | None = None
) -> Path:
    """A deployable copy: weights + architecture (+ extra, e.g. provenance), no optimiser state."""
    state = load_checkpoint(checkpoint)
    sd = state["model"]
    if half:
        sd = {k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}
    slim = {
        "format": "lapnav-hsm",
        "version": 1,
        "arch": state["arch"],
        "model": sd,
        "step": state["step"],
        "epoch": state["epoch"],
        "config": state.get("config"),
        "extra": {**state.get("extra", {}), **(extra or {})},
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(slim, tmp)
    os.replace(tmp, out)
    return out


# ----------------------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------------------
class Trainer:
    """Train ``model`` on ``pairs`` into ``out_dir`` (``checkpoint.pt``, ``log.jsonl``).

    Unsupervised mode needs ``teacher``: the frozen supervised model whose disparity gives P_sup and the
    occlusion mask O. ``resume`` continues from a checkpoint of this trainer (step, epoch, optimiser).
    """

    def __init__(
        self,
        cfg: StereoTrainConfig,
        pairs: Sequence[StereoPair],
        out_dir: str | os.PathLike,
        model: HSMNet | None = None,
        teacher: HSMNet | None = None,
        resume: str | None = None,
        progress: Callable[[str], None] | None = None,
    ):
        if not len(pairs):
            raise InputError("no training pairs")
        if cfg.mode == "supervised" and not any(pairs[i].disp is not None for i in range(min(len(pairs), 4))):
            raise InputError("supervised training needs pairs with ground-truth disparity")
        self.cfg, self.out = cfg, Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.progress = progress or (lambda s: None)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)
        self.step, self.epoch = 0, 0
        state = None
        if resume:
            state = load_checkpoint(resume, cfg.device)
            model = model_from_checkpoint(state, cfg.device)
        self.model = (model or HSMNet(HSMArch(cfg.width, finest_stride=cfg.finest_stride, refine=cfg.refine))).to(
            self.device
        )
        self.teacher = None
        if cfg.mode == "unsupervised":
            if teacher is None:
                teacher = copy.deepcopy(self.model)
            self.teacher = teacher.to(self.device).eval()
            for p in self.teacher.parameters():
                p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
        )
        if state is not None:
            if "optimizer" in state:
                self.optimizer.load_state_dict(state["optimizer"])
            self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.data = StereoCrops(pairs, cfg.crop, cfg.max_disp, seed=cfg.seed)
        self.log_path = self.out / "log.jsonl"
        self.ckpt_path = self.out / "checkpoint.pt"

    def _set_lr(self):
        for g in self.optimizer.param_groups:
            g["lr"] = lr_at_epoch(self.cfg, self.epoch)

    @property
    def bn_frozen(self) -> bool:
        return self.cfg.mode == "unsupervised" if self.cfg.freeze_bn is None else bool(self.cfg.freeze_bn)

    def _train_mode(self):
        self.model.train()
        if self.bn_frozen:  # batch 4 of small crops: keep the running statistics of the model fine-tuned
            for m in self.model.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()

    def train_step(self, batch: dict) -> dict:
        cfg = self.cfg
        self._train_mode()
        left = batch["left"].to(self.device)
        right = batch["right"].to(self.device)
        nd = int(batch["ndisp"])
        preds = self.model(left, right, nd)
        if cfg.mode == "supervised":
            gt = batch["disp"].to(self.device)
            loss, terms = multiscale_smooth_l1(preds, gt, cfg.scale_weights, max_disp=nd, return_terms=True)
            info = {f"l{m}": t for m, t in enumerate(terms)}
        else:
            with torch.no_grad():
                sup = self.teacher(left, right, nd)[0]
                occ = occlusion_mask(sup, cfg.occlusion_tol, batch["d0"].to(self.device))
            loss, info = unsupervised_loss(left, right, preds[0], sup, occ, cfg.alpha1, cfg.alpha2, cfg.alpha3)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        return {"loss": float(loss.detach()), **info}

    def save(self) -> Path:
        return save_checkpoint(self.ckpt_path, self.model, self.optimizer, self.step, self.epoch, self.cfg)

    def _log(self, rec: dict):
        with open(self.log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def run(self) -> Path:
        cfg = self.cfg
        t0 = time.time()
        steps_per_epoch = max(1, len(self.data) // cfg.batch_size)
        stop = False
        while self.epoch < cfg.epochs and not stop:
            self._set_lr()
            self.data.epoch = self.epoch
            g = torch.Generator().manual_seed(cfg.seed * 1000 + self.epoch)
            order = torch.randperm(len(self.data), generator=g).tolist()
            done_in_epoch = self.step - self.epoch * steps_per_epoch
            acc: dict[str, float] = {}
            n_acc = 0
            for b in range(max(0, done_in_epoch), steps_per_epoch):
                idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
                info = self.train_step(collate([self.data[i] for i in idx]))
                for k, v in info.items():
                    acc[k] = acc.get(k, 0.0) + v
                n_acc += 1
                if self.step % cfg.log_every == 0:
                    rec = {
                        "step": self.step,
                        "epoch": self.epoch,
                        "lr": lr_at_epoch(cfg, self.epoch),
                        "time_s": round(time.time() - t0, 1),
                        **{k: v / n_acc for k, v in acc.items()},
                    }
                    self._log(rec)
                    self.progress(
                        " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items())
                    )
                    acc, n_acc = {}, 0
                if self.step % cfg.checkpoint_every == 0:
                    self.save()
                if (cfg.max_steps and self.step >= cfg.max_steps) or (
                    cfg.time_limit_s and time.time() - t0 >= cfg.time_limit_s
                ):
                    stop = True
                    break
            if not stop:
                self.epoch += 1
            self.save()
        return self.ckpt_path


def steps_per_epoch(n_pairs: int, batch_size: int) -> int:
    return max(1, n_pairs // batch_size)


def lr_schedule_epochs(cfg: StereoTrainConfig) -> list[float]:
    """lr of every epoch (for logs and tests)."""
    return [lr_at_epoch(cfg, e) for e in range(cfg.epochs)]
