"""Global image descriptor network (the distilled student f_e): a small CNN encoder + a NetVLAD layer.

Input: the grey image resized to ``input_size`` and standardised per image (robust to gain changes);
output: an L2-normalised descriptor of ``out_dim`` (the teacher's dimension, so the MSE distillation loss of
the paper's Eq. (distance_loss) compares like with like).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..errors import InputError
from ..torch_threads import torch_threads
from .local_features import to_gray

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "descriptor_student.pt"


def preprocess(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h,w) float32 grey image resized to size=(w,h), zero mean and unit standard deviation."""
    g = cv2.resize(to_gray(image), tuple(int(s) for s in size), interpolation=cv2.INTER_AREA).astype(np.float32)
    return (g - g.mean()) / (g.std() + 1.0)


class NetVLAD(nn.Module):
    """NetVLAD aggregation (Arandjelovic et al. 2016): soft-assignment to K centroids, residual sums,
    intra-normalisation, L2 normalisation."""

    def __init__(self, num_clusters: int, dim: int):
        super().__init__()
        self.num_clusters, self.dim = num_clusters, dim
        self.assign = nn.Conv2d(dim, num_clusters, 1, bias=True)
        self.centroids = nn.Parameter(torch.randn(num_clusters, dim) * 0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        x = F.normalize(x, dim=1)
        a = F.softmax(self.assign(x).flatten(2), dim=1)  # (B,K,HW)
        feats = x.flatten(2)  # (B,D,HW)
        vlad = torch.einsum("bkn,bdn->bkd", a, feats) - a.sum(2).unsqueeze(2) * self.centroids.unsqueeze(0)
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation
        return F.normalize(vlad.reshape(b, -1), dim=1)


def _block(cin: int, cout: int, k: int, stride: int, relu: bool = True) -> list[nn.Module]:
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    return layers + [nn.ReLU(inplace=True)] if relu else layers


class DescriptorNet(nn.Module):
    """Encoder (5 conv layers, stride 8) -> NetVLAD(K, C) -> linear projection to out_dim -> L2."""

    def __init__(self, width: int = 32, num_clusters: int = 16, out_dim: int = 256):
        super().__init__()
        w = width
        self.encoder = nn.Sequential(
            *_block(1, w // 2, 5, 2),
            *_block(w // 2, w, 3, 2),
            *_block(w, w, 3, 1),
            *_block(w, 2 * w, 3, 2),
            *_block(2 * w, 2 * w, 3, 1, relu=False),
        )
        self.vlad = NetVLAD(num_clusters, 2 * w)
        self.project = nn.Linear(num_clusters * 2 * w, out_dim)
        self.hparams = {"width": width, "num_clusters": num_clusters, "out_dim": out_dim}

    def forward(self, x: torch.Tensor, grid: int = 1) -> torch.Tensor:
        """(B, out_dim) for grid = 1; for grid > 1 a spatial pyramid (B, (1 + grid^2) * out_dim): the whole
        image's descriptor followed by those of the grid x grid cells of the feature map (same NetVLAD and
        projection, each L2-normalised), the whole L2-normalised again."""
        fmap = self.encoder(x)
        whole = F.normalize(self.project(self.vlad(fmap)), dim=1)
        if grid <= 1:
            return whole
        h, w = fmap.shape[2:]
        cells = [
            F.normalize(
                self.project(
                    self.vlad(fmap[:, :, i * h // grid : (i + 1) * h // grid, j * w // grid : (j + 1) * w // grid])
                ),
                dim=1,
            )
            for i in range(grid)
            for j in range(grid)
        ]
        return F.normalize(torch.cat([whole] + cells, dim=1), dim=1)


class StudentDescriptor:
    """The trained student as a callable on images: ``describe(list of images) -> (B, dim) float32``.
    ``grid`` > 1 appends the descriptors of grid x grid image cells to the whole image's (a spatial pyramid
    over the same network, no retraining): NetVLAD alone is orderless, and on self-similar tissue texture the
    layout of the view is what tells a frame a few millimetres away from one farther along the same tissue."""

    def __init__(
        self,
        net: DescriptorNet,
        input_size: tuple[int, int],
        device: str = "cpu",
        info: dict | None = None,
        checksum: str = "",
        grid: int = 1,
    ):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.input_size = tuple(int(s) for s in input_size)
        self.info = info or {}
        self.grid = int(grid)
        if self.grid < 1:
            raise InputError(f"descriptor grid must be >= 1, got {grid}")
        # what a map database's global descriptors depend on: the weights and the pyramid
        self.checksum = checksum + (f"-grid{self.grid}" if self.grid > 1 and checksum else "")

    @property
    def dim(self) -> int:
        return self.net.hparams["out_dim"] * (1 + (self.grid * self.grid if self.grid > 1 else 0))

    def batch(self, images) -> torch.Tensor:
        arr = np.stack([preprocess(im, self.input_size) for im in images])[:, None]
        return torch.from_numpy(arr).to(self.device)

    @torch.inference_mode()
    def describe(self, images, batch_size: int = 32) -> np.ndarray:
        images = list(images)
        # one image on a CPU: intra-op threads only add hand-off latency (and contend on a shared machine)
        with torch_threads(1 if self.device.type == "cpu" and len(images) <= 2 else 0):
            out = [
                self.net(self.batch(images[i : i + batch_size]), self.grid).float().cpu().numpy()
                for i in range(0, len(images), batch_size)
            ]
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)

    def describe_one(self, image: np.ndarray) -> np.ndarray:
        return self.describe([image])[0]

    def save(self, path: str | Path, info: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu() for k, v in self.net.state_dict().items()}
        from ..durable import replacing_file  # written beside, fsynced, swapped in: old weights kept until then

        with replacing_file(path) as tmp:
            torch.save(
                {
                    "format": "lapnav-descriptor",
                    "version": 1,
                    "hparams": self.net.hparams,
                    "input_size": list(self.input_size),
                    "state_dict": state,
                    "info": info or self.info,
                },
                tmp,
            )
        return path

    @classmethod
    def load(cls, path: str | Path = "", device: str = "cpu", grid: int = 1) -> StudentDescriptor:
        path = Path(path) if path else DEFAULT_WEIGHTS
        if not path.is_file():
            raise InputError(f"{path}: descriptor weights not found (train them with `lapnav train-descriptor`)")
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
            if ck.get("format") != "lapnav-descriptor":
                raise ValueError("not a lapnav descriptor checkpoint")
            net = DescriptorNet(**ck["hparams"])
            net.load_state_dict(ck["state_dict"])
        except (OSError, RuntimeError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{path}: unreadable descriptor checkpoint ({e})") from None
        return cls(net, tuple(ck["input_size"]), device, ck.get("info", {}), file_checksum(path), grid)


def file_checksum(path: str | Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:16]
