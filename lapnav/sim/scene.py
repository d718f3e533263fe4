"""A tissue-like textured surface: a height field z = h(x, y) in the world frame, seen from z < 0.

World frame: x, y span the tissue, +z points into the tissue (away from a camera looking down at it), so an
unrotated camera (R = I, optical axis +z, image x right, y down) looks straight at the surface.

The surface is DEFINED as the bilinear interpolant of ``height`` on a regular grid of ``texel`` spacing
(0.1 mm); the grid itself is a smooth sum of folds, ridges and bumps (5-20 mm relief), so the bilinear surface
deviates from a smooth one by ~1 um while being exactly evaluable (``sample_height``) for exact ray casting.
Its slope is bounded (``max_slope``): a ray whose angle to +z has tan < 1 / max_slope meets it exactly once.
The albedo is a texture on the same grid (a function of the surface point, never of an image): pink/red tissue
with darker and paler regions, low-contrast areas, mottling and branching vessels, plus a wetness map for the
specular highlights. ``albedo_levels`` is its image pyramid (level k has texel * 2**k spacing) for filtered
sampling.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class TissueScene:
    seed: int
    texel: float  # m: grid spacing of height and albedo
    origin: float  # m: x (and y) of grid node 0
    height: np.ndarray  # (n, n) float32 m: surface z at node (row j = y, column i = x)
    hgrad: np.ndarray  # (n, n, 3) float32: (h, dh/dx, dh/dy) (central differences) for shading
    albedo_levels: list = field(default_factory=list)  # [(n/2**k, n/2**k, 4) uint8]: linear RGB*255, wetness
    grain: np.ndarray | None = None  # (m, m) float32 periodic fine grain, zero mean, unit std
    grain_texel: float = 2e-5  # m: grain tile spacing
    bump: np.ndarray | None = None  # (m, m, 2) float32 normal-map slopes (shading only), spacing bump_texel
    bump_texel: float = 2e-4  # m
    max_slope: float = 0.0  # max |grad h| over the grid
    h_min: float = 0.0
    h_max: float = 0.0

    @property
    def n(self) -> int:
        return int(self.height.shape[0])

    @property
    def extent(self) -> tuple[float, float]:
        """(min, max) of x and of y covered by the surface (m)."""
        return self.origin, self.origin + (self.n - 1) * self.texel

    def sample_height(self, x: np.ndarray, y: np.ndarray):
        """Exact surface height and its (bilinear-patch) derivatives at world (x, y); NaN outside the grid.

        Returns (h, dh/dx, dh/dy) in the dtype of the input (use float64 for reference computations)."""
        dt = np.result_type(x, y, np.float32)
        u = (np.asarray(x, dt) - dt.type(self.origin)) / dt.type(self.texel)
        v = (np.asarray(y, dt) - dt.type(self.origin)) / dt.type(self.texel)
        n = self.n
        inside = (u >= 0) & (u <= n - 1) & (v >= 0) & (v <= n - 1)
        i = np.clip(np.floor(u), 0, n - 2).astype(np.intp)
        j = np.clip(np.floor(v), 0, n - 2).astype(np.intp)
        fx = u - i
        fy = v - j
        flat = self.height.reshape(-1)
        k = j * n + i
        h00, h10, h01, h11 = (
            flat[k].astype(dt, copy=False),
            flat[k + 1].astype(dt, copy=False),
            flat[k + n].astype(dt, copy=False),
            flat[k + n + 1].astype(dt, copy=False),
        )
        a = h00 + fx * (h10 - h00)
        b = h01 + fx * (h11 - h01)
        h = a + fy * (b - a)
        inv = dt.type(1.0 / self.texel)
        hx = ((1 - fy) * (h10 - h00) + fy * (h11 - h01)) * inv
        hy = (b - a) * inv
        nan = dt.type(np.nan)
        return np.where(inside, h, nan), np.where(inside, hx, nan), np.where(inside, hy, nan)


# --------------------------------------------------------------------------------------------------- build
HALF_SIZE = 0.115  # m: the surface spans [-HALF_SIZE, HALF_SIZE]^2
TEXEL = 1e-4  # m
MAX_SLOPE = 0.85  # slope bound (see module doc)
BUMP_SLOPE = 0.12  # rms slope of the shading micro relief (breaks highlights into wet speckles)


def _smooth_noise(rng: np.random.Generator, n: int, scale_px: float) -> np.ndarray:
    """Zero-mean unit-std smooth noise on an n x n grid with correlation length ~scale_px (blurred white noise
    on a coarse grid, upsampled bicubically)."""
    m = max(4, int(round(2 * n / scale_px)) + 1)
    g = cv2.GaussianBlur(rng.standard_normal((m, m)).astype(np.float32), (0, 0), 1.0)
    out = cv2.resize(g, (n, n), interpolation=cv2.INTER_CUBIC)
    out -= out.mean()
    out /= out.std() + 1e-12
    return out


def _periodic_noise(rng: np.random.Generator, m: int, sigma_px: float) -> np.ndarray:
    """Periodic (tileable) smooth noise, zero mean, unit std."""
    w = rng.standard_normal((m, m))
    f = np.fft.fftfreq(m)
    G = np.exp(-2 * (np.pi * sigma_px) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
    out = np.real(np.fft.ifft2(np.fft.fft2(w) * G))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _height_field(rng: np.random.Generator, n: int, texel: float) -> np.ndarray:
    """Sum of anisotropic Gaussian folds (m), evaluated on a coarse grid and upsampled (bicubic)."""
    coarse_step = 4 * texel
    nc = int(round((n - 1) * texel / coarse_step)) + 1
    xs = (np.arange(nc) * coarse_step - HALF_SIZE).astype(np.float32)
    X, Y = np.meshgrid(xs, xs)
    h = np.zeros_like(X)
    # (count, sigma_long range, aspect range, per-term slope range) for broad swells, folds/ridges, bumps
    families = [
        (4, (0.030, 0.060), (1.0, 2.0), (0.10, 0.25)),
        (9, (0.012, 0.035), (2.0, 5.0), (0.20, 0.45)),
        (40, (0.003, 0.008), (1.0, 2.5), (0.10, 0.30)),
    ]
    for count, (s_lo, s_hi), (a_lo, a_hi), (k_lo, k_hi) in families:
        for _ in range(count):
            cx, cy = rng.uniform(-HALF_SIZE, HALF_SIZE, 2)
            s_long = rng.uniform(s_lo, s_hi)
            s_short = s_long / rng.uniform(a_lo, a_hi)
            ang = rng.uniform(0, np.pi)
            slope = rng.uniform(k_lo, k_hi)
            amp = slope * s_short / 0.6065 * rng.choice([-1.0, 1.0])
            c, s = np.cos(ang), np.sin(ang)
            dx, dy = X - cx, Y - cy
            a = (c * dx + s * dy) / s_long
            b = (-s * dx + c * dy) / s_short
            h += np.float32(amp) * np.exp(-0.5 * (a * a + b * b))
    fine = cv2.resize(h, (n, n), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(fine, (0, 0), 2.0)  # removes the interpolation ripple of the normals


def _vessels(rng: np.random.Generator, n: int, texel: float) -> np.ndarray:
    """Branching vessel mask in [0, 1] (strength), drawn as anti-aliased poly-lines."""
    mask = np.zeros((n, n), np.uint8)
    px = 1.0 / texel
    shift = 2  # sub-pixel drawing precision (1/4 px)
    n_trees = int(rng.integers(220, 320))
    for _ in range(n_trees):
        strength = rng.uniform(0.45, 1.0)
        stack = [
            (
                rng.uniform(0, n),
                rng.uniform(0, n),
                rng.uniform(0, 2 * np.pi),
                rng.uniform(0.12e-3, 0.45e-3) * px,
                rng.uniform(0.012, 0.040) * px,
                0,
            )
        ]
        while stack:
            x, y, a, width, length, depth = stack.pop()
            step = 0.3e-3 * px
            turn = rng.normal(0, 0.02)
            pts = [(x, y)]
            travelled = 0.0
            while travelled < length:
                turn = 0.8 * turn + rng.normal(0, 0.025)
                a += turn
                x += step * np.cos(a)
                y += step * np.sin(a)
                travelled += step
                pts.append((x, y))
                if depth < 5 and rng.random() < 0.05:
                    side = rng.choice([-1.0, 1.0])
                    stack.append(
                        (
                            x,
                            y,
                            a + side * rng.uniform(0.5, 1.2),
                            width * rng.uniform(0.55, 0.8),
                            length * rng.uniform(0.3, 0.6),
                            depth + 1,
                        )
                    )
            arr = (np.asarray(pts) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
            thick = max(1, int(round(width)))
            val = int(255 * strength * (0.85**depth) * min(1.0, width))
            cv2.polylines(mask, [arr], False, max(val, 40), thick, cv2.LINE_AA, shift)
    mask = cv2.GaussianBlur(mask, (0, 0), 0.7)
    return mask.astype(np.float32) * np.float32(1 / 255)


def _albedo(rng: np.random.Generator, n: int, texel: float) -> np.ndarray:
    """(n, n, 4) uint8: linear RGB albedo * 255 and a wetness (specular) map * 255."""
    lo = n // 8 + 1  # low-frequency layers on a coarse grid
    mm_lo = 1e-3 / (texel * n / lo)  # coarse px per mm
    tone = _smooth_noise(rng, lo, 30 * mm_lo)
    dark = 1 / (1 + np.exp(-2.0 * (tone - 0.3)))  # dark red (liver-like) regions
    pale = np.clip(_smooth_noise(rng, lo, 22 * mm_lo) - 1.0, 0, 1)  # whitish (fat / fascia) patches
    purple = np.clip(_smooth_noise(rng, lo, 18 * mm_lo) - 0.9, 0, 1)
    contrast = 0.2 + 0.8 / (1 + np.exp(-2.5 * _smooth_noise(rng, lo, 25 * mm_lo)))  # low-contrast areas
    wet = 0.5 + 0.5 * np.tanh(1.5 * _smooth_noise(rng, lo, 10 * mm_lo) - 0.2)
    base = np.array([0.60, 0.20, 0.22], np.float32)
    rgb = base * (1 - dark[..., None]) + np.array([0.36, 0.05, 0.075], np.float32) * dark[..., None]
    rgb = rgb * (1 - 0.7 * pale[..., None]) + np.array([0.80, 0.52, 0.50], np.float32) * (0.7 * pale[..., None])
    rgb = rgb * (1 - 0.6 * purple[..., None]) + np.array([0.28, 0.08, 0.17], np.float32) * (0.6 * purple[..., None])
    low = np.concatenate([rgb, contrast[..., None], wet[..., None]], -1).astype(np.float32)
    low = cv2.resize(low, (n, n), interpolation=cv2.INTER_LINEAR)
    half = (n + 1) // 2
    mm_half = 1e-3 / (texel * n / half)
    mottle = 0.6 * _smooth_noise(rng, half, 2.0 * mm_half) + 0.4 * _smooth_noise(rng, half, 0.6 * mm_half)
    mottle = cv2.resize(mottle, (n, n), interpolation=cv2.INTER_LINEAR)
    contrast = low[..., 3]
    mottle *= contrast
    mottle *= np.float32(0.25)
    v = _vessels(rng, n, texel)
    v *= np.float32(0.35) + np.float32(0.65) * contrast
    out = np.empty((n, n, 4), np.uint8)
    vessel_col = (0.20, 0.012, 0.035)
    for c, tint in enumerate((0.45, 1.0, 0.9)):  # mottling is mostly haemoglobin: red changes least
        ch = low[..., c] * (np.float32(1.0) + np.float32(tint) * mottle)
        ch += (np.float32(vessel_col[c]) - ch) * v
        ch *= np.float32(255)
        out[..., c] = np.clip(ch, 0, 255).astype(np.uint8)
    out[..., 3] = np.clip(low[..., 4] * 255, 0, 255).astype(np.uint8)
    return out


def _bilinear_max_slope(h: np.ndarray, texel: float) -> float:
    """Exact max |grad h| of the bilinear surface: inside a cell the gradient is affine in the cell coordinates,
    so |grad|^2 (convex) peaks at a corner, where it is made of the two cell edges meeting there."""
    dx = np.diff(h, axis=1)  # (n, n-1): edges along x
    dy = np.diff(h, axis=0)  # (n-1, n): edges along y
    best = 0.0
    for xr in (slice(None, -1), slice(1, None)):  # bottom / top x-edge of the cell
        for yc in (slice(None, -1), slice(1, None)):  # left / right y-edge of the cell
            g2 = dx[xr, :] ** 2 + dy[:, yc] ** 2
            best = max(best, float(g2.max()))
    return float(np.sqrt(best)) / texel


@functools.lru_cache(maxsize=2)
def make_scene(seed: int = 0) -> TissueScene:
    """The tissue surface and texture of ``seed`` (deterministic; cached: the arrays must not be modified)."""
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    n = int(round(2 * HALF_SIZE / TEXEL)) + 1
    h = _height_field(rng, n, TEXEL)
    h -= np.float32(np.median(h[n // 3 : 2 * n // 3, n // 3 : 2 * n // 3]))  # mean surface near z = 0
    slope = _bilinear_max_slope(h, TEXEL)
    if slope > MAX_SLOPE:  # bound the slope (see doc)
        h *= np.float32(MAX_SLOPE / slope)
    h = h.astype(np.float32)
    gy, gx = np.gradient(h, TEXEL)
    hgrad = np.ascontiguousarray(np.stack([h, gx.astype(np.float32), gy.astype(np.float32)], -1))
    alb = _albedo(rng, n, TEXEL)
    levels = [alb]
    while min(levels[-1].shape[:2]) > 64:
        levels.append(cv2.pyrDown(levels[-1]))
    grain = _periodic_noise(rng, 512, 1.5)
    nb = (n - 1) // 2 + 1  # micro relief of the wet surface, for shading only
    b = 0.7 * _smooth_noise(rng, nb, 3.0) + 0.3 * _smooth_noise(rng, nb, 1.5)
    by, bx = np.gradient(b, 2 * TEXEL)
    k = BUMP_SLOPE / float(np.sqrt(np.mean(bx * bx + by * by)))
    bump = np.ascontiguousarray(np.stack([bx * k, by * k], -1).astype(np.float32))
    for a in [h, hgrad, grain, bump, *levels]:
        a.setflags(write=False)  # shared by every user of the cache
    return TissueScene(
        seed=int(seed),
        texel=TEXEL,
        origin=-HALF_SIZE,
        height=h,
        hgrad=hgrad,
        albedo_levels=levels,
        grain=grain,
        bump=bump,
        bump_texel=2 * TEXEL,
        max_slope=_bilinear_max_slope(h, TEXEL),
        h_min=float(h.min()),
        h_max=float(h.max()),
    )
