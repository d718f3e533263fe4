"""Training configuration (no torch import: the command line reads its defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from lapnav.errors import InputError

SCALE_WEIGHTS = (0.75, 0.19, 0.05, 0.01)  # supervised loss weight per output scale, finest first (paper)


@dataclass
class StereoTrainConfig:
    mode: str = "supervised"  # "supervised" (needs disparity) | "unsupervised" (photometric + distillation)
    epochs: int = 20  # passes over the training pairs
    batch_size: int = 4
    lr: float = 2e-5  # initial learning rate
    lr_milestones: tuple = (5, 10, 15)  # epochs at which the lr is multiplied by lr_gamma
    lr_gamma: float = 0.5
    betas: tuple = (0.9, 0.99)  # Adam betas
    weight_decay: float = 0.0
    scale_weights: tuple = SCALE_WEIGHTS  # supervised loss weight per output scale, finest first
    alpha1: float = 0.025  # distillation weight (unsupervised)
    alpha2: float = 0.05  # gradient-matching smoothness weight (unsupervised)
    alpha3: float = 0.1  # distillation floor inside visible regions (unsupervised)
    occlusion_tol: float = 0.5  # px, tolerance of the occlusion test on the frozen model's disparity
    crop: tuple = (256, 192)  # training crop (width, height), px
    max_disp: int = 160  # px, largest disparity span searched per crop
    width: float = 0.5  # network width multiplier (new models only; a checkpoint keeps its own)
    finest_stride: int = 4  # stride of the finest cost volume (new models only)
    refine: bool = True  # full-resolution refinement (new models only)
    device: str = "cpu"
    threads: int = 0  # torch CPU threads (0 = torch default)
    seed: int = 0
    checkpoint_every: int = 100  # steps between checkpoints (and one at the end of each epoch)
    log_every: int = 10  # steps between log lines
    max_steps: int = 0  # stop after this many steps in total (0 = run all epochs)
    time_limit_s: float = 0.0  # stop (with a checkpoint) after this many seconds (0 = no limit)
    grad_clip: float = 10.0  # gradient-norm clip (0 = off)
    freeze_bn: bool | None = None  # batch-norm statistics frozen (None: frozen when fine-tuning unsupervised)

    def __post_init__(self):
        if self.mode not in ("supervised", "unsupervised"):
            raise InputError(f"train mode must be 'supervised' or 'unsupervised', not {self.mode!r}")
        self.crop, self.lr_milestones = tuple(self.crop), tuple(self.lr_milestones)
        self.betas, self.scale_weights = tuple(self.betas), tuple(self.scale_weights)
