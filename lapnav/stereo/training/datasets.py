"""Stereo training data: sources of rectified pairs (with or without ground-truth disparity) and the cropping /
augmenting torch Dataset the trainer reads.

Sources (each is a sequence of :class:`StereoPair`):

* :class:`ProceduralStereo` - procedural tissue-like scenes rendered exactly (smooth surface + instruments that
  occlude it, vessel/speckle textures, shading, view-dependent highlights, photometric differences between the
  views); ground-truth disparity and occlusion are exact. Needs nothing on disk.
* :class:`SimStereo` - frames of ``lapnav.sim.simulate`` (exact gt_depth -> disparity = f*B/depth).
* :class:`FolderStereo` - files on disk in the SCARED keyframe (Left_Image.png/Right_Image.png + disparity or
  depth), Middlebury (im0/im1/disp0GT.pfm), KITTI (image_2/image_3/disp_occ_0) or plain (left.png/right.png
  [+ disparity.tiff]) layouts; ``labels=False`` drops the disparity (unsupervised use).
* :func:`pairs_from_frames` - any iterable of ``lapnav.frames.StereoFrame`` (a contract bag read by
  ``lapnav_ros.sequence.read_sequence`` in the CLI; this module never imports ROS).

Disparities are left-view, in pixels, NaN where unknown.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lapnav.datasets.images import read_pfm, read_rgb
from lapnav.errors import InputError


@dataclass
class StereoPair:
    left: np.ndarray  # HxWx3 uint8 RGB, rectified
    right: np.ndarray  # HxWx3 uint8 RGB
    disp: np.ndarray | None = None  # HxW float32 px, NaN unknown; None = unlabeled
    name: str = ""


# ----------------------------------------------------------------------------------------------------------------
# exact rendering of a left-view disparity map into the right view
# ----------------------------------------------------------------------------------------------------------------
def right_visibility(disp: np.ndarray) -> np.ndarray:
    """Left pixels visible in the right view (HxW bool): x - d(x) inside the image and not hidden behind a pixel
    further right that lands at or left of it (the rectified-stereo occlusion test)."""
    h, w = disp.shape
    f = np.arange(w, dtype=np.float64)[None, :] - disp.astype(np.float64)
    # suffix minimum of f over x' > x
    suf = np.minimum.accumulate(f[:, ::-1], axis=1)[:, ::-1]
    nxt = np.concatenate([suf[:, 1:], np.full((h, 1), np.inf)], axis=1)
    return (f < nxt - 1e-6) & (f >= 0)


def render_right(texture: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """The right view of a surface whose left view is ``texture`` (HxWxC float) with left disparity ``disp``:
    for every right pixel u, the visible left point x with x - d(x) = u (nearest surface), sampled bilinearly."""
    h, w = disp.shape
    vis = right_visibility(disp)
    xs = np.arange(w, dtype=np.float64)
    mapx = np.zeros((h, w), np.float32)
    for y in range(h):
        v = vis[y]
        if v.sum() < 2:
            mapx[y] = xs
            continue
        f = xs[v] - disp[y, v]
        mapx[y] = np.interp(xs, f, xs[v])  # f increases along visible pixels
    mapy = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(texture, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


# ----------------------------------------------------------------------------------------------------------------
# procedural scenes
# ----------------------------------------------------------------------------------------------------------------
def _smooth_noise(rng: np.random.Generator, h: int, w: int, cells: int, ch: int = 1) -> np.ndarray:
    g = rng.standard_normal((max(2, cells * h // max(h, w) + 1), max(2, cells * w // max(h, w) + 1), ch))
    out = cv2.resize(g.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    return out.reshape(h, w, ch)


def _fractal(rng, h, w, ch, octaves=(3, 8, 24, 64), decay=0.6):
    out = np.zeros((h, w, ch), np.float32)
    a = 1.0
    for c in octaves:
        out += a * _smooth_noise(rng, h, w, c, ch)
        a *= decay
    return out


@dataclass
class ProceduralConfig:
    width: int = 320  # px, rendered size (crops are taken from it)
    height: int = 256
    disp_min: tuple = (2.0, 70.0)  # range of the scene's smallest disparity, px
    disp_depth: tuple = (4.0, 90.0)  # range of the disparity spread of the tissue surface, px
    instruments: tuple = (0, 2)  # min/max number of occluding instruments
    noise: float = 0.02  # max per-pixel Gaussian noise (fraction of full scale)


class ProceduralStereo(Sequence):
    """``length`` deterministic procedural scenes (scene i uses seed ``seed + i``)."""

    def __init__(self, length: int = 1000, seed: int = 0, cfg: ProceduralConfig | None = None, cache: bool = True):
        self.length, self.seed, self.cfg = int(length), int(seed), cfg or ProceduralConfig()
        self._cache: dict[int, StereoPair] | None = {} if cache else None

    def __len__(self):
        return self.length

    def __getitem__(self, i):
        if not 0 <= i < self.length:
            raise IndexError(i)
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        pair = procedural_pair(np.random.default_rng(self.seed + i), self.cfg, name=f"proc{self.seed + i}")
        if self._cache is not None:
            self._cache[i] = pair
        return pair


def procedural_pair(rng: np.random.Generator, cfg: ProceduralConfig, name: str = "") -> StereoPair:
    # the scene is rendered wider than the image: right-view pixels near the right border see left-view points
    # beyond it (x = u + d); the extra columns are cropped off at the end
    h, w_img = cfg.height, cfg.width
    w = w_img + int(cfg.disp_min[1] + cfg.disp_depth[1] + 40)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # --- tissue surface disparity: tilted plane + bumps + smooth noise ---
    d0 = rng.uniform(*cfg.disp_min)
    spread = rng.uniform(*cfg.disp_depth)
    surf = rng.uniform(-1, 1) * xx / w + rng.uniform(-1, 1) * yy / h
    for _ in range(rng.integers(0, 6)):
        cx, cy, s = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.4) * w
        surf += rng.uniform(-1.5, 1.5) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    surf += rng.uniform(0, 0.6) * _smooth_noise(rng, h, w, int(rng.integers(2, 10)))[..., 0]
    surf = (surf - surf.min()) / max(float(np.ptp(surf)), 1e-6)
    disp = (d0 + spread * surf).astype(np.float32)
    # --- tissue texture ---
    hue = rng.uniform(-0.15, 0.15) if rng.random() < 0.8 else rng.uniform(-1, 1)
    base = np.array(
        [0.75 + hue, 0.35 + 0.5 * hue * rng.uniform(-1, 1), 0.35 + 0.5 * hue * rng.uniform(-1, 1)], np.float32
    ).clip(0.05, 1)
    contrast = rng.uniform(0.03, 0.25)
    tex = base[None, None, :] * (1 + contrast * _fractal(rng, h, w, 1)) + 0.04 * _fractal(rng, h, w, 3)
    vessels = np.zeros((h, w), np.float32)
    for _ in range(rng.integers(0, 12)):
        pts = [rng.uniform((0, 0), (w, h))]
        for _ in range(rng.integers(3, 9)):
            pts.append(pts[-1] + rng.normal(0, 0.12 * w, 2))
        cv2.polylines(
            vessels, [np.array(pts, np.int32)], False, float(rng.uniform(0.3, 1)), int(rng.integers(1, 4)), cv2.LINE_AA
        )
    vessels = cv2.GaussianBlur(vessels, (0, 0), rng.uniform(0.5, 2.0))
    tex = tex * (1 - 0.5 * vessels[..., None] * np.array([0.3, 0.8, 0.7], np.float32))
    # Lambertian shading from the surface slope (attached to the surface: identical in both views)
    gx, gy = np.gradient(disp)
    shade = 1.0 / np.sqrt(1 + (gx / 4) ** 2 + (gy / 4) ** 2)
    tex = tex * (0.6 + 0.4 * shade[..., None])
    # --- instruments: near, textured-metal bars entering from the border; they occlude the tissue ---
    for _ in range(rng.integers(cfg.instruments[0], cfg.instruments[1] + 1)):
        ang = rng.uniform(0, np.pi)
        px, py = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
        half = rng.uniform(0.03, 0.12) * min(w, h)
        nx, ny = -np.sin(ang), np.cos(ang)
        along = (xx - px) * np.cos(ang) + (yy - py) * np.sin(ang)
        dist = (xx - px) * nx + (yy - py) * ny
        mask = (np.abs(dist) < half) & (along > -rng.uniform(0.1, 0.6) * w)
        if not mask.any():
            continue
        d_inst = disp[mask].max() + rng.uniform(3, 30) + rng.uniform(-0.03, 0.03) * along
        disp = np.where(mask, d_inst, disp).astype(np.float32)
        grey = rng.uniform(0.3, 0.8)
        metal = grey * (0.8 + 0.2 * np.cos(dist / half * np.pi / 2))[..., None] * np.ones(3, np.float32)
        metal = metal + 0.05 * _fractal(rng, h, w, 1, octaves=(6, 24))
        tex = np.where(mask[..., None], metal, tex)
    tex = tex.clip(0, 1).astype(np.float32)
    # --- the two views ---
    left = tex.copy()
    right = render_right(tex, disp)
    # view-dependent specular highlights: at different surface points in each view
    for img in (left, right):
        for _ in range(rng.integers(0, 5)):
            cx, cy, s = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1, 6)
            img += rng.uniform(0.3, 1.0) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))[..., None]
    out = []
    for img in (left, right):
        g = rng.uniform(0.8, 1.2) * rng.uniform(0.9, 1.1, 3)
        img = np.clip(img * g + rng.uniform(-0.05, 0.05), 0, 1) ** rng.uniform(0.8, 1.25)
        if rng.random() < 0.5:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
        img = img + rng.normal(0, rng.uniform(0, cfg.noise), img.shape)
        out.append((np.clip(img[:, :w_img], 0, 1) * 255 + 0.5).astype(np.uint8))
    return StereoPair(out[0], out[1], np.ascontiguousarray(disp[:, :w_img]), name)


# ----------------------------------------------------------------------------------------------------------------
# lapnav.sim, frames and files on disk
# ----------------------------------------------------------------------------------------------------------------
def pairs_from_frames(frames: Iterable, camera, labels: bool = True) -> list[StereoPair]:
    """StereoFrames (rectified, left/right RGB, gt_depth metres) -> pairs; disparity = f*B/depth."""
    out = []
    for fr in frames:
        if fr.right is None:
            continue
        disp = None
        if labels and fr.gt_depth is not None:
            disp = camera.depth_to_disparity(fr.gt_depth)
            disp[~(disp > 0)] = np.nan
        out.append(StereoPair(_rgb(fr.left), _rgb(fr.right), disp, f"frame{fr.index}"))
    return out


class SimStereo(Sequence):
    """Frames of ``lapnav.sim.simulate`` over several seeds / motions (rendered once, on first use)."""

    def __init__(
        self,
        seeds: Iterable[int] = (0, 1, 2),
        frames: int = 8,
        width: int = 320,
        height: int = 256,
        motions: Sequence[str] = ("follow", "zoom_in", "zoom_out", "random"),
        labels: bool = True,
        stride: int = 1,
    ):
        self.args = (tuple(seeds), frames, width, height, tuple(motions), labels, stride)
        self._pairs: list[StereoPair] | None = None

    def _load(self) -> list[StereoPair]:
        if self._pairs is None:
            from lapnav.sim import SimConfig, simulate  # another engineer's module: imported lazily

            seeds, frames, w, h, motions, labels, stride = self.args
            pairs = []
            for k, seed in enumerate(seeds):
                motion = motions[k % len(motions)]
                try:
                    seq = simulate(SimConfig(width=w, height=h, frames=frames, motion=motion, seed=seed))
                except (TypeError, ValueError):
                    seq = simulate(SimConfig(width=w, height=h, frames=frames, seed=seed))
                pairs += pairs_from_frames(list(seq.frames)[::stride], seq.camera, labels)
            self._pairs = pairs
        return self._pairs

    def __len__(self):
        return len(self._load())

    def __getitem__(self, i):
        return self._load()[i]


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def read_disparity(path: str | os.PathLike) -> np.ndarray:
    """Disparity file -> float32 px, NaN unknown: .pfm (inf unknown), .tif/.tiff float (0 unknown),
    KITTI 16-bit .png (value/256, 0 unknown)."""
    p = str(path)
    if p.lower().endswith(".pfm"):
        d = read_pfm(p)
    else:
        raw = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"{path}: cannot read disparity")
        if raw.ndim == 3:
            raw = raw[..., 0]
        d = raw.astype(np.float32) / (256.0 if raw.dtype == np.uint16 else 1.0)
        d[d <= 0] = np.nan
    d = d.astype(np.float32)
    d[~np.isfinite(d)] = np.nan
    return d


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Depth map -> float32, NaN unknown; a 3-channel map is read as SCARED's XYZ point map (Z = channel 2).
    It must be aligned with the rectified left image (raw SCARED keyframes are not: convert them with
    ``lapnav import-scared`` and train on the bag)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"{path}: cannot read depth map")
    z = (raw[..., 2] if raw.ndim == 3 else raw).astype(np.float32)
    z[~(z > 0) | ~np.isfinite(z)] = np.nan
    return z


def _first(folder: Path, names: Sequence[str]) -> Path | None:
    for n in names:
        p = folder / n
        if p.is_file():
            return p
    return None


class FolderStereo(Sequence):
    """Pairs found under ``root`` in any of the known layouts (searched recursively):

    * SCARED keyframe: ``Left_Image.png``, ``Right_Image.png`` + ``disparity.tiff`` / ``left_disparity.tiff``
      (px) or a rectified ``left_depth_map.tiff`` (depth, or XYZ with Z in channel 2) with ``fb`` = fx*B
      (depth -> disparity; raw SCARED keyframes are unrectified: use ``lapnav import-scared`` and the bag);
    * Middlebury: ``im0.png``, ``im1.png``, ``disp0GT.pfm`` (or ``disp0.pfm``);
    * KITTI: ``image_2/NNNNNN_10.png``, ``image_3/...``, ``disp_occ_0/...`` (16-bit px*256);
    * plain: ``left.png``, ``right.png`` [+ ``disparity.tiff``].
    """

    def __init__(self, root: str | os.PathLike, labels: bool = True, fb: float | None = None):
        self.root, self.labels, self.fb = Path(root), labels, fb
        if not self.root.exists():
            raise InputError(f"{root}: no such folder")
        self.items = self._scan()
        if not self.items:
            raise InputError(f"{root}: no stereo pairs found (SCARED, Middlebury, KITTI or left/right layout)")

    def _scan(self) -> list[tuple[Path, Path, Path | None, str]]:
        items = []
        dirs = [self.root] + sorted(p for p in self.root.rglob("*") if p.is_dir())
        for d in dirs:
            for lname, rname, dnames in (
                ("Left_Image.png", "Right_Image.png", ("disparity.tiff", "left_disparity.tiff", "left_depth_map.tiff")),
                ("im0.png", "im1.png", ("disp0GT.pfm", "disp0.pfm")),
                ("left.png", "right.png", ("disparity.tiff", "disparity.pfm")),
            ):
                if (d / lname).is_file() and (d / rname).is_file():
                    items.append(
                        (
                            d / lname,
                            d / rname,
                            _first(d, dnames),
                            "depth" if (_first(d, dnames) or Path()).name == "left_depth_map.tiff" else "disp",
                        )
                    )
            if d.name == "image_2" and (d.parent / "image_3").is_dir():
                for lp in sorted(glob.glob(str(d / "*_10.png"))):
                    rp = d.parent / "image_3" / Path(lp).name
                    dp = d.parent / "disp_occ_0" / Path(lp).name
                    if rp.is_file():
                        items.append((Path(lp), rp, dp if dp.is_file() else None, "disp"))
        return items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        lp, rp, dp, kind = self.items[i]
        disp = None
        if self.labels and dp is not None:
            if kind == "depth":
                if not self.fb:
                    raise InputError(f"{dp}: a depth map needs fb (fx*baseline, px*m) to become disparity")
                disp = (self.fb / read_depth(dp)).astype(np.float32)
            else:
                disp = read_disparity(dp)
        return StereoPair(read_rgb(lp), read_rgb(rp), disp, str(lp.parent))


# ----------------------------------------------------------------------------------------------------------------
# the torch Dataset the trainer reads
# ----------------------------------------------------------------------------------------------------------------
class ConcatPairs(Sequence):
    def __init__(self, sources: Sequence[Sequence[StereoPair]]):
        self.sources = [s for s in sources if len(s)]
        self.offsets = np.cumsum([0] + [len(s) for s in self.sources])

    def __len__(self):
        return int(self.offsets[-1])

    def __getitem__(self, i):
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.sources[k][i - int(self.offsets[k])]


def disparity_window(
    disp: np.ndarray | None, rng: np.random.Generator, max_disp: int, margin: int = 8
) -> tuple[int, int]:
    """(d0, ndisp): the integer shift and disparity span searched for a crop (as the backend does from the
    camera's depth range), randomised around the crop's true range so the network sees many windows."""
    if disp is None or not np.isfinite(disp).any():
        return 0, max_disp
    lo, hi = float(np.nanmin(disp)), float(np.nanmax(disp))
    d0 = max(0, int(np.floor(lo)) - int(rng.integers(0, margin + 1))) if rng.random() < 0.7 else 0
    span = int(np.ceil(hi - d0)) + int(rng.integers(1, margin + 1))
    return d0, int(min(max(span, 8), max_disp))


class StereoCrops(torch.utils.data.Dataset):
    """Random crops of pairs as tensors: left/right (3,h,w) float [0,1] (right shifted by d0), disparity
    (h,w) minus d0 (NaN unknown), d0, ndisp. Augments: a gain/colour change per view."""

    def __init__(
        self,
        pairs: Sequence[StereoPair],
        crop: tuple[int, int] = (256, 192),
        max_disp: int = 160,
        seed: int = 0,
        augment: bool = True,
    ):
        self.pairs, self.crop, self.max_disp, self.seed, self.augment = pairs, crop, int(max_disp), seed, augment
        self.epoch = 0

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, i):
        rng = np.random.default_rng((self.seed, self.epoch, i))
        p = self.pairs[i]
        left, right = p.left.astype(np.float32) / 255, p.right.astype(np.float32) / 255
        disp = None if p.disp is None else p.disp.astype(np.float32)
        cw, ch = self.crop
        h, w = left.shape[:2]
        if h < ch or w < cw:  # upsize small images to the crop (rare)
            s = max(ch / h, cw / w)
            size = (int(np.ceil(w * s)), int(np.ceil(h * s)))
            left, right = cv2.resize(left, size), cv2.resize(right, size)
            if disp is not None:
                disp = cv2.resize(disp, size, interpolation=cv2.INTER_NEAREST) * s
            h, w = left.shape[:2]
        y = int(rng.integers(0, h - ch + 1))
        x = int(rng.integers(0, w - cw + 1))
        left, right = left[y : y + ch, x : x + cw], right[y : y + ch, x : x + cw]
        if disp is not None:
            disp = disp[y : y + ch, x : x + cw].copy()
            disp[disp > self.max_disp] = np.nan
        if self.augment:
            for img in (left, right):
                img *= rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3).astype(np.float32)
        d0, nd = disparity_window(disp, rng, self.max_disp)
        left_t = torch.from_numpy(np.ascontiguousarray(left.clip(0, 1).transpose(2, 0, 1)))
        right_t = shift_right(torch.from_numpy(np.ascontiguousarray(right.clip(0, 1).transpose(2, 0, 1)))[None], d0)[0]
        if disp is None:
            disp_t = torch.full((ch, cw), float("nan"))
        else:
            disp_t = torch.from_numpy(disp - d0)
        return {"left": left_t, "right": right_t, "disp": disp_t, "d0": d0, "ndisp": nd}


def shift_right(right: torch.Tensor, d0: int) -> torch.Tensor:
    """R'(u) = R(u - d0) on (B,C,H,W): left disparity d becomes d - d0 between left and R' (edge-replicated)."""
    d0 = int(d0)
    if d0 <= 0:
        return right
    w = right.shape[-1]
    if d0 >= w:
        return right[..., :1].expand_as(right).clone()
    return torch.cat([right[..., :1].expand(*right.shape[:-1], d0), right[..., : w - d0]], -1)


def collate(batch: list[dict]) -> dict:
    """Stack samples; the batch's search span is the largest ndisp (d0 stays per-sample)."""
    return {
        "left": torch.stack([b["left"] for b in batch]),
        "right": torch.stack([b["right"] for b in batch]),
        "disp": torch.stack([b["disp"] for b in batch]),
        "d0": torch.tensor([b["d0"] for b in batch]),
        "ndisp": max(b["ndisp"] for b in batch),
    }


def calibrated_pairs(
    folder: str | os.PathLike, board: tuple[int, int] = (9, 6), square: float = 0.025
) -> list[StereoPair]:
    """Unlabeled rectified pairs from a folder of raw left*/right* chessboard stereo images: the rig is
    calibrated from the board (lapnav.calibration) and every pair rectified with it (real stereo for the
    unsupervised step when no unlabeled rectified video is at hand)."""
    from lapnav.calibration import calibrate_folder, find_pairs

    res, _, _ = calibrate_folder(folder, board, square)
    cam = res.camera()
    (m1x, m1y), (m2x, m2y) = cam.rectify_maps()
    out = []
    for name, lp, rp in find_pairs(folder):
        lt = cv2.remap(read_rgb(lp), m1x, m1y, cv2.INTER_LINEAR)
        rt = cv2.remap(read_rgb(rp), m2x, m2y, cv2.INTER_LINEAR)
        out.append(StereoPair(lt, rt, None, f"{Path(folder).name}/{name}"))
    return out
