"""Knowledge distillation of the global descriptor (paper Eq. (distance_loss)): the student ``DescriptorNet``
regresses the teacher's descriptor of the clean image with an MSE loss, from photometrically perturbed copies
(gain, gamma, blur, noise) so that it learns the invariances the queries need.

Teacher: ``DenseSiftVLAD`` fitted on the training images (no pretrained NetVLAD exists offline).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from .classical import DenseSiftVLAD
from .descriptor import DescriptorNet, StudentDescriptor
from .local_features import to_gray


@dataclass
class DescriptorTrainConfig:
    input_size: tuple = (160, 128)  # student input (w, h)
    width: int = 32  # encoder channel width
    num_clusters: int = 16  # NetVLAD clusters of the student
    teacher_clusters: int = 32  # k-means codebook of the teacher
    dim: int = 256  # descriptor dimension (teacher PCA = student output)
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    gain: tuple = (0.6, 1.4)  # augmentation ranges (a bit wider than the test queries')
    gamma: tuple = (0.75, 1.3)
    blur_max: float = 1.5  # px at the original resolution
    noise: float = 0.02  # additive Gaussian noise (fraction of the range)
    seed: int = 0
    device: str = "cpu"


def _augment(x: torch.Tensor, cfg: DescriptorTrainConfig, blur_scale: float, gen: torch.Generator) -> torch.Tensor:
    """x: (B,1,h,w) in [0,1] -> perturbed and standardised like descriptor.preprocess."""
    b = x.shape[0]
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(b, 1, 1, 1, generator=gen)  # noqa: E731
    x = (x.clamp(1e-4, 1) ** u(*cfg.gamma)) * u(*cfg.gain)
    sig = float(torch.rand(1, generator=gen)) * cfg.blur_max * blur_scale
    if sig > 0.2:
        r = int(math.ceil(3 * sig))
        k = torch.exp(-(torch.arange(-r, r + 1, dtype=torch.float32) ** 2) / (2 * sig * sig))
        k = (k / k.sum()).view(1, 1, 1, -1)
        x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k)
        x = F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.transpose(2, 3))
    x = (x + cfg.noise * torch.randn(x.shape, generator=gen)).clamp(0, 1) * 255
    m = x.mean((2, 3), keepdim=True)
    s = x.std((2, 3), keepdim=True)
    return (x - m) / (s + 1.0)


def distill(
    images: list[np.ndarray], cfg: DescriptorTrainConfig, log=print, teacher: DenseSiftVLAD | None = None
) -> tuple[StudentDescriptor, DenseSiftVLAD, dict]:
    """Fit the teacher (unless given), compute its targets on the clean images, train the student."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    t0 = time.time()
    if teacher is None:
        teacher = DenseSiftVLAD(num_clusters=cfg.teacher_clusters, dim=cfg.dim)
        targets = torch.from_numpy(teacher.fit(images, seed=cfg.seed))
        log(f"teacher fitted on {len(images)} images ({time.time() - t0:.0f} s)")
    else:
        targets = torch.from_numpy(teacher.describe(images))
    small = np.stack([cv2.resize(to_gray(im), cfg.input_size, interpolation=cv2.INTER_AREA) for im in images])
    x_all = torch.from_numpy(small).float().div(255).unsqueeze(1)
    blur_scale = cfg.input_size[0] / float(np.median([im.shape[1] for im in images]))
    net = DescriptorNet(cfg.width, cfg.num_clusters, cfg.dim).to(cfg.device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps = cfg.epochs * math.ceil(len(images) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps, pct_start=0.1)
    history = []
    for ep in range(cfg.epochs):
        net.train()
        perm = torch.randperm(len(images), generator=gen)
        tot = 0.0
        for i in range(0, len(perm), cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            x = _augment(x_all[idx], cfg, blur_scale, gen).to(cfg.device)
            loss = F.mse_loss(net(x), targets[idx].to(cfg.device)) * cfg.dim  # = mean squared distance
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
        history.append(tot / len(images))
        log(f"epoch {ep + 1}/{cfg.epochs}: distillation loss {history[-1]:.4f} ({time.time() - t0:.0f} s)")
    info = {
        "teacher": "VLAD over dense RootSIFT, k-means codebook "
        f"K={teacher.num_clusters}, PCA-whitened to {teacher.dim}",
        "images": len(images),
        "epochs": cfg.epochs,
        "final_loss": history[-1] if history else None,
        "train_seconds": round(time.time() - t0, 1),
    }
    return StudentDescriptor(net.cpu().eval(), cfg.input_size, "cpu", info), teacher, info
