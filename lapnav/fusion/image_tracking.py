"""Pose of an image whose depth has not come (yet): photometric alignment against the last fused frame.

In a live graph the depth stage is the slow one: most rectified images reach fusion long before their depth, and
many never get one (the depth stage works on the newest frame). Their pose can still be measured, from the image
alone, against the reference the odometry keeps anyway: the last fused frame's intensity and the model's vertex
map rendered at its pose. Each model point p (reference camera frame) is warped into the new image,

    E(S) = sum_p rho((I_cur(pi(S p)) - I_ref(p)) / s),    S = T_cur_ref,

Gauss-Newton on SE(3), coarse to fine, Huber rho with a robust (MAD) scale per level — the odometry's photometric
term (lapnav.fusion.odometry, paper Eq. 13) with the roles of the two frames swapped, so that the new frame needs
no depth (ElasticFusion's RGB odometry direction). The same compiled loop computes it (its geometric term off).

Every estimate is checked before it is called tracked (never a silently wrong pose): the share of the reference's
points that land in the image, the conditioning of the fit, the speed limits over the stamp gap, and the
normalised cross-correlation of the two images' high-passed intensity at the estimate (a wrong alignment or a
changed scene decorrelates the texture), against a floor and against its recent median.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import exp_se3
from .odometry import _mad_scale_np, _solve, depth_scaled_condition
from .pyramid import intensity_gradients, level_K


@dataclass
class Reference:
    """A fused frame as the reference of image-only tracking: per pyramid level the model's points seen from it
    (its camera frame) and its intensity there."""

    stamp: float
    T_map_ref: np.ndarray  # 4x4 float64
    pts: list[np.ndarray]  # per level (3, M) float32
    inten: list[np.ndarray]  # per level (M,) float32
    uv1: np.ndarray  # (2, M1) int: the level-1 pixels of pts[1] (for the texture correlation)
    highpass1: np.ndarray  # (M1,) float32: the reference's high-passed level-1 intensity there (NaN: none)
    median_z: float  # m


@dataclass
class ImageTrack:
    T_cur_ref: np.ndarray  # 4x4 float64
    overlap: float  # share of the finest level's reference points inside the image
    photo_rms: float  # RMS intensity residual (0..1) at the estimate, finest level
    ncc: float  # normalised cross-correlation of the high-passed intensities at the estimate
    condition: float  # smallest / largest eigenvalue of the (depth-scaled) normal equations
    iterations: int


def highpass(gray: np.ndarray, width_fraction: float, full_width: int) -> np.ndarray:
    """Intensity minus its local box mean (~ Gaussian of sigma ``width_fraction`` x ``full_width`` at half
    resolution, as the fusion's model check): shading varies slowly and correlates at any pose, texture does not."""
    k = 2 * max(1, int(round(1.25 * width_fraction * full_width))) + 1
    return gray - cv2.blur(gray, (k, k))


def centred_ncc(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(NCC, sum of squares of x, of y) of two float64 samples about their means (NCC 0 when either is constant).
    einsum, not a BLAS dot: a threaded BLAS on a busy 2-core machine turns a 20k dot into ~100 ms."""
    x = x - x.mean()
    y = y - y.mean()
    xx, yy = np.einsum("i,i->", x, x), np.einsum("i,i->", y, y)
    den = np.sqrt(xx * yy)
    return (float(np.einsum("i,i->", x, y) / den) if den > 0 else 0.0), xx, yy


def band(g: np.ndarray, fraction: float) -> np.ndarray:
    """The intensity the alignment compares: minus its local box mean over ``fraction`` x the image width (the
    light guide's shading, its fall-off and vignetting change as the camera moves, the tissue's texture does not;
    ``fraction`` 0: minus its mean), divided by its standard deviation over the image (an exposure or gain change
    between the frames scales the contrast, not the geometry). NaN pixels (masked: instruments) stay NaN and
    take no part in the local means or the deviation (normalised convolution)."""
    if not np.isfinite(g).all():
        return _band_masked(g, fraction)
    if fraction > 0:
        k = 2 * max(1, int(round(0.5 * fraction * g.shape[1]))) + 1
        b = g - cv2.blur(g, (k, k))
    else:
        b = g - np.float32(g.mean())
    sd = float(b.std())
    return b * np.float32(1.0 / sd) if sd > 1e-6 else b


def _band_masked(g: np.ndarray, fraction: float) -> np.ndarray:
    """``band`` of an image with NaN (masked) pixels."""
    ok = np.isfinite(g)
    if not ok.any():
        return g
    if fraction > 0:
        k = 2 * max(1, int(round(0.5 * fraction * g.shape[1]))) + 1
        g0 = np.where(ok, g, np.float32(0))
        w = cv2.blur(ok.astype(np.float32), (k, k))
        b = g - cv2.blur(g0, (k, k)) / np.maximum(w, np.float32(1e-3))
    else:
        b = g - np.float32(g[ok].mean())
    sd = float(b[ok].std())
    return (b * np.float32(1.0 / sd) if sd > 1e-6 else b).astype(np.float32)


def _masked_pyrdown(g: np.ndarray) -> np.ndarray:
    """pyrDown of an image with NaN (masked) pixels: NaN where the 5x5 kernel reaches one, else as pyrDown."""
    bad = ~np.isfinite(g)
    out = cv2.pyrDown(np.where(bad, np.float32(0), g))
    reach = (cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)[::2, ::2]
    out[reach[: out.shape[0], : out.shape[1]]] = np.nan
    return out


def level_band(g: np.ndarray, lv: int, levels: int, fraction: float, coarse_fraction: float) -> np.ndarray:
    """``band`` of pyramid level ``lv`` of ``levels``: ``fraction`` of the width, ``coarse_fraction`` at the
    coarsest level (the reference and the new image alike)."""
    return band(g, fraction if lv + 1 < levels else coarse_fraction)


def image_levels(
    gray: np.ndarray, levels: int, fraction: float = 0.0, coarse_fraction: float = 0.0
) -> list[np.ndarray]:
    """(3, h, w) float32 per level (finest first): the band-passed intensity (``band``: ``fraction`` of the
    width, ``coarse_fraction`` at the coarsest level), d/du, d/dv."""
    out, g = [], gray
    masked = not np.isfinite(gray).all()  # NaN: masked pixels (instruments), NaN at every level
    for lv in range(levels):
        out.append(intensity_gradients(level_band(g, lv, levels, fraction, coarse_fraction)))
        if lv + 1 < levels:
            g = _masked_pyrdown(g) if masked else cv2.pyrDown(g)
    return out


def make_reference(
    stamp: float,
    T_map_ref: np.ndarray,
    pred,
    levels,
    K: np.ndarray,
    strides,
    highpass_fraction: float,
    width: int,
    band_fraction: float = 0.0,
    coarse_fraction: float = 0.0,
):
    """The Reference of a fused frame: ``pred`` the model's (vertex, normal) pyramid at its pose, ``levels`` its
    frame pyramid (lapnav.fusion.odometry.Level: intensity in grad[0]), ``K`` the level-0 intrinsics, its
    intensity band-passed as image_levels does (``band_fraction``, ``coarse_fraction``); points
    every ``strides[l]`` px."""
    pts, inten = [], []
    uv1 = np.zeros((2, 0), np.int64)
    for lv, ((vert, _), fl) in enumerate(zip(pred, levels)):
        v = vert.cpu().numpy()
        g = fl.grad[0].cpu().numpy()
        g = level_band(g, lv, len(pred), band_fraction, coarse_fraction)
        s = int(strides[lv])
        ok = np.zeros(v.shape[1:], bool)
        ok[::s, ::s] = v[2, ::s, ::s] > 0
        rr, cc = np.nonzero(ok)
        p = np.ascontiguousarray(v[:, rr, cc], dtype=np.float32)
        # the intensity where the model point projects (a splatted surfel is not on its pixel's ray exactly)
        Kl = level_K(K, lv)
        u = (Kl[0, 0] * p[0] / p[2] + Kl[0, 2]).astype(np.float32)
        w = (Kl[1, 1] * p[1] / p[2] + Kl[1, 2]).astype(np.float32)
        i = cv2.remap(g, u[None], w[None], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        if lv == 1:
            uv1 = np.stack([cc, rr])
        if not np.isfinite(i).all():  # the fused frame's masked pixels (instruments): no reference there
            keep = np.isfinite(i)
            p, i = np.ascontiguousarray(p[:, keep]), i[keep]
            if lv == 1:
                uv1 = uv1[:, keep]
        pts.append(p)
        inten.append(i)
    g1 = levels[min(1, len(levels) - 1)].grad[0].cpu().numpy()
    hp = highpass(g1, highpass_fraction, width)[uv1[1], uv1[0]] if uv1.size else np.zeros(0, np.float32)
    # NaN next to a masked pixel: no texture to compare there (a zero would still enter the correlation and
    # lower it: by 0.01-0.02 with two instruments in view at 320x256)
    z = pts[0][2]
    return Reference(
        float(stamp),
        np.asarray(T_map_ref, np.float64).copy(),
        pts,
        inten,
        uv1,
        hp.astype(np.float32),
        float(np.median(z)) if z.size else 0.05,
    )


_NO_GEOMETRY = np.zeros((3, 1, 1), np.float32)  # the compiled loop's model maps: the geometric term stays off


def track_image(
    ref: Reference,
    cur: list[np.ndarray],
    K: np.ndarray,
    T_cur_ref: np.ndarray,
    iterations,
    huber_k: float,
    stop_translation: float,
    stop_rotation: float,
    highpass_fraction: float,
    width: int,
) -> ImageTrack:
    """Gauss-Newton from ``T_cur_ref`` (4x4) over the levels of ``cur`` (image_levels of the new image, of the
    reference's size, intrinsics ``K`` at level 0), coarse to fine; then the checks' figures at the estimate."""
    from .kernels.odometry_numba import linearise

    S = np.asarray(T_cur_ref, np.float64).copy()
    H_last, n_in, m_last, rms, iters = None, 0, 1, float("nan"), 0
    for lv in reversed(range(len(cur))):
        pts, inten = ref.pts[lv], ref.inten[lv]
        m = pts.shape[1]
        if m < 6:
            continue
        Kl = level_K(K, lv)
        fx, fy, cx, cy = Kl[0, 0], Kl[1, 1], Kl[0, 2], Kl[1, 2]
        rg, rp = np.empty(m, np.float64), np.empty(m, np.float64)
        ok, inp = np.empty(m, np.bool_), np.empty(m, np.bool_)
        args = (_NO_GEOMETRY, _NO_GEOMETRY, cur[lv], fx, fy, cx, cy, -1.0, 1.0, 1.0, float(huber_k))
        linearise(pts, pts, inten, S, *args, -1.0, -1.0, rg, ok, rp, inp)
        sp = _mad_scale_np(rp, inp, 1e-3)
        for _ in range(int(iterations[lv])):
            H, b, _, n_p, sum_rp2 = linearise(pts, pts, inten, S, *args, 1.0, sp, rg, ok, rp, inp)
            iters += 1
            H_last, n_in, m_last = H, n_p, m
            rms = float(np.sqrt(sum_rp2 / max(n_p, 1)))
            if n_p < 6:
                break
            xi = _solve(H, b)
            if xi is None:
                break
            S = exp_se3(xi) @ S
            if np.linalg.norm(xi[:3]) < stop_translation and np.linalg.norm(xi[3:]) < stop_rotation:
                break
    if H_last is None:
        return ImageTrack(S, 0.0, float("nan"), float("nan"), float("nan"), iters)
    return ImageTrack(
        S,
        n_in / m_last,
        rms,
        _ncc(ref, cur, K, S, highpass_fraction, width),
        depth_scaled_condition(H_last, ref.median_z),
        iters,
    )


def _ncc(ref: Reference, cur: list[np.ndarray], K: np.ndarray, S: np.ndarray, frac: float, width: int) -> float:
    """NCC of the reference's high-passed level-1 intensity with the new image's at the warped points."""
    lv = min(1, len(cur) - 1)
    p = ref.pts[lv].astype(np.float64)
    if p.shape[1] < 16 or ref.highpass1.size != p.shape[1]:
        return float("nan")
    q = S[:3, :3] @ p + S[:3, 3:4]
    Kl = level_K(K, lv)
    front = q[2] > 1e-6
    z = np.where(front, q[2], 1.0)
    u = Kl[0, 0] * q[0] / z + Kl[0, 2]
    v = Kl[1, 1] * q[1] / z + Kl[1, 2]
    h, w = cur[lv].shape[1:]
    inside = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    if inside.sum() < 16:
        return 0.0
    hc = highpass(cur[lv][0], frac, width)
    s = cv2.remap(hc, u[inside].astype(np.float32)[None], v[inside].astype(np.float32)[None], cv2.INTER_LINEAR).ravel()
    x = ref.highpass1[inside].astype(np.float64)
    y = s.astype(np.float64)
    keep = np.isfinite(x) & np.isfinite(y)  # NaN: either image's masked pixels (instruments) and their neighbours
    if not keep.all():
        x, y = x[keep], y[keep]
        if x.size < 16:
            return 0.0
    return centred_ncc(x, y)[0]
