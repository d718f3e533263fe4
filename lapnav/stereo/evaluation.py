"""Depth-stage evaluation on stereo pairs with ground-truth disparity (``lapnav eval-depth --pair``).

A pair folder is either Middlebury 2014 style (im0.png, im1.png, disp0GT.pfm with inf = unknown, optional
mask0nocc.png with 255 = non-occluded, calib.txt with cam0/cam1/baseline(mm)/ndisp) or SCARED style
(left.png, right.png, disparity.tiff with 0 = unknown, optional occlusion.png with 128 = occluded).  Scores
are over the non-occluded ground-truth pixels: disparity EPE / bad-N over all of them after nearest fill (the
figure the issue names) and over the pixels the method answers, density, and the paper's depth metrics when
the pair has a calibration.

The disparity search range is the pair's own bound (Middlebury ``ndisp``) or, without a calibration,
``DEFAULT_SEARCH`` px (override with ``search=``), never the ground truth's range.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import CameraModel, StereoCamera
from ..datasets.images import read_pfm, read_rgb
from ..errors import InputError
from .backends import get_backend
from .config import DepthConfig
from .depth import check_pair, disparity_to_depth

DEFAULT_SEARCH = (0.0, 128.0)  # px: search range of a pair without calibration
NAMED_PAIRS = {"scared": "scared_d1k2", "middlebury": "middlebury_motorcycle_q"}


@dataclass
class GtPair:
    name: str
    left: np.ndarray  # HxWx3 uint8 RGB
    right: np.ndarray
    gt_disparity: np.ndarray  # HxW float32 px, NaN unknown
    valid: np.ndarray  # HxW bool: ground truth known and not occluded
    search: tuple[float, float]  # px: disparity search range
    camera: StereoCamera | None = None  # rectified rig when the pair has a calibration (depth metrics)


def shared_data_dir() -> Path:
    env = os.environ.get("LAPNAV_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def _read_mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(f"{path}: cannot read mask image")
    return m if m.ndim == 2 else m[..., 0]


def read_middlebury_calib(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def _matrix(text: str) -> np.ndarray:
    rows = [[float(x) for x in r.split()] for r in text.strip("[] ").split(";")]
    return np.array(rows, float)


def middlebury_camera(calib: dict, width: int, height: int) -> StereoCamera:
    """Rectified rig of a Middlebury calib.txt (baseline in mm; the right principal point is cam1's)."""
    k0, k1 = _matrix(calib["cam0"]), _matrix(calib["cam1"])
    b = float(calib["baseline"]) / 1000.0
    p1 = np.hstack([k1, [[-k1[0, 0] * b], [0], [0]]])
    return StereoCamera(
        CameraModel(width, height, k0), CameraModel(width, height, k1, P=p1, frame_id="right_camera_optical_frame")
    )


def load_pair(spec: str, search: tuple[float, float] | None = None) -> GtPair:
    """``spec``: "scared", "middlebury" (the folders of shared/data) or a pair folder (see module doc)."""
    folder = shared_data_dir() / NAMED_PAIRS[spec] if spec in NAMED_PAIRS else Path(spec)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such pair folder")
    if (folder / "im0.png").is_file() and (folder / "disp0GT.pfm").is_file():
        left, right = read_rgb(folder / "im0.png"), read_rgb(folder / "im1.png")
        gt = read_pfm(folder / "disp0GT.pfm")
        gt[~np.isfinite(gt) | (gt <= 0)] = np.nan
        valid = np.isfinite(gt)
        if (folder / "mask0nocc.png").is_file():
            valid &= _read_mask(folder / "mask0nocc.png") == 255
        camera, rng = None, DEFAULT_SEARCH
        if (folder / "calib.txt").is_file():
            calib = read_middlebury_calib(folder / "calib.txt")
            camera = middlebury_camera(calib, left.shape[1], left.shape[0])
            if "ndisp" in calib:
                rng = (0.0, float(calib["ndisp"]))
    elif (folder / "left.png").is_file() and (folder / "disparity.tiff").is_file():
        import tifffile

        left, right = read_rgb(folder / "left.png"), read_rgb(folder / "right.png")
        gt = np.squeeze(tifffile.imread(folder / "disparity.tiff")).astype(np.float32)
        gt[~np.isfinite(gt) | (gt <= 0)] = np.nan
        valid = np.isfinite(gt)
        if (folder / "occlusion.png").is_file():
            valid &= _read_mask(folder / "occlusion.png") != 128
        camera, rng = None, DEFAULT_SEARCH
    else:
        raise InputError(
            f"{folder}: not a pair folder (need im0.png, im1.png, disp0GT.pfm or left.png, right.png, disparity.tiff)"
        )
    check_pair(left, right)
    if gt.shape != left.shape[:2]:
        raise InputError(f"{folder}: ground truth {gt.shape} and images {left.shape[:2]} differ in size")
    return GtPair(folder.name, left, right, gt, valid, tuple(search) if search else rng, camera)


def score_disparity(pred: np.ndarray, pair: GtPair) -> dict:
    """{"all": EPE/bad-N over all valid GT pixels after nearest fill, "answered": over answered ones,
    "density"} (lapnav.metrics.disparity)."""
    from ..metrics.disparity import disparity_errors

    gt = np.nan_to_num(pair.gt_disparity, nan=0.0)
    all_ = disparity_errors(pred, gt, pair.valid, fill="nearest")
    ans = disparity_errors(pred, gt, pair.valid, fill=None)
    return {"all": all_, "answered": ans, "density": all_["density"]}


def evaluate_pair(pair: GtPair, cfg: DepthConfig, repeats: int = 1) -> dict:
    """Run ``cfg``'s backend on ``pair`` and score it; ``ms`` is the best of ``repeats`` runs."""
    backend = get_backend(cfg)
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        disp, _conf = backend.disparity(pair.left, pair.right, *pair.search)
        best = min(best, (time.perf_counter() - t0) * 1e3)
    disp = np.asarray(disp, np.float32)
    out = {"pair": pair.name, "backend": cfg.backend, "search_px": list(pair.search), "ms": best}
    out.update(score_disparity(disp, pair))
    out["depth"] = None
    if pair.camera is not None:
        from ..metrics.depth import depth_errors

        out["depth"] = depth_errors(
            disparity_to_depth(pair.camera, disp), disparity_to_depth(pair.camera, pair.gt_disparity), pair.valid
        )
    return out


def plain_sgbm_config(cfg: DepthConfig | None = None) -> DepthConfig:
    """The data README's reference: OpenCV SGBM 3-way, block 5, P1 600, P2 2400, uniqueness 5, speckle 100/2,
    LR check 1 px, colour, no left padding, no hole filling, no sub-pixel de-biasing, the camera's whole
    disparity range every frame; every answer published (no confidence cut, depth-edge band or exposure check)."""
    base = DepthConfig() if cfg is None else cfg
    return dataclasses.replace(
        base,
        backend="sgbm",
        sgbm_mode="3way",
        sgbm_block_size=5,
        sgbm_p1=600,
        sgbm_p2=2400,
        sgbm_uniqueness=5,
        sgbm_speckle_window=100,
        sgbm_speckle_range=2,
        sgbm_lr_max_diff=1,
        sgbm_color=True,
        sgbm_pad_left=False,
        sgbm_fill_holes=False,
        sgbm_max_width=0,
        sgbm_smooth_range=0.0,
        min_confidence=0.0,
        edge_band=0.0,
        sgbm_debias=False,
        search_track=False,
        dark_level=0.0,
        bright_level=255.0,
    )


def ablation_configs(cfg: DepthConfig) -> list[tuple[str, DepthConfig]]:
    """Cumulative steps from plain SGBM to ``cfg`` (what each step buys)."""
    plain = plain_sgbm_config(cfg)
    steps = [
        ("plain SGBM (data README settings)", plain),
        ("+ left padding, out-of-view rejection", dataclasses.replace(plain, sgbm_pad_left=True)),
        ("+ edge-aware scanline hole filling", dataclasses.replace(plain, sgbm_pad_left=True, sgbm_fill_holes=True)),
        (
            "+ bilateral disparity smoothing",
            dataclasses.replace(plain, sgbm_pad_left=True, sgbm_fill_holes=True, sgbm_smooth_range=2.0),
        ),
        (
            "configured sgbm, de-biasing curve only",
            dataclasses.replace(cfg, backend="sgbm", debias_field=0.0),
        ),
        ("configured sgbm", dataclasses.replace(cfg, backend="sgbm")),
    ]
    return steps
