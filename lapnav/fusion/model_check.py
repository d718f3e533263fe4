"""The model seen from a pose: its render (cached), the consistency checks of a frame against it, the checks of an
odometry estimate, the verification of a relocalized pose, and the re-activation of archived surfels on a revisit.

``ModelView`` renders the surfel model at a pose (one surfel index per pixel, splatted); a frame is consistent
with the model there when enough of its pixels see the model (overlap), their depth agrees, and its high-passed
texture correlates with the model's colours (NCC), relative to the recent tracked frames' figures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from ..geometry import inv_T
from .image_tracking import centred_ncc, highpass
from .kernels import integrate_numba
from .odometry import depth_scaled_condition, median_depth, motion_size, track
from .pyramid import intensity


@dataclass
class ModelCheck:
    overlap: float
    agreement: float
    ncc: float
    sharpness: float = float("nan")  # std of the frame's high-passed intensity / the model's, over the same pixels
    peak_ncc: float = float("nan")  # the NCC without the frame's specular highlights (texture_peak) ...
    side_ncc: float = float("nan")  # ... its largest value with the model shifted around the pose (both rings) ...
    far_ncc: float = float("nan")  # ... and on the outer ring


def condition(H: np.ndarray | None, levels) -> float:
    """Smallest / largest eigenvalue of the 6x6 odometry system with the rotation block scaled by the frame's
    median depth (so both blocks are in metres); nan without a system."""
    if H is None:
        return float("nan")
    return depth_scaled_condition(H, median_depth(levels))


def odometry_failure(odo, cfg, dt: float, cond: float) -> str | None:
    """Why an odometry estimate over a stamp gap ``dt`` is not trusted (divergence, too few inliers, too large a
    residual, a jump beyond the speed limits, ill-conditioning), or None."""
    if not np.all(np.isfinite(odo.T_prev_cur)):
        return "odometry diverged"
    trans, rot = motion_size(odo.T_prev_cur)
    lim_t = min(cfg.checks.max_translation, cfg.checks.max_speed * dt)
    lim_r = min(cfg.checks.max_rotation, cfg.checks.max_angular_speed * dt)
    if odo.inlier_fraction < cfg.checks.min_inlier_fraction:
        return f"inlier fraction {odo.inlier_fraction:.2f} < {cfg.checks.min_inlier_fraction:.2f}"
    if odo.residual > cfg.checks.max_residual:
        return f"residual {odo.residual * 1e3:.2f} mm > {cfg.checks.max_residual * 1e3:.2f} mm"
    if trans > lim_t or rot > lim_r:
        return (
            f"pose jump {trans * 1e3:.1f} mm / {np.degrees(rot):.1f} deg in {dt:.3f} s (limits "
            f"{lim_t * 1e3:.1f} mm / {np.degrees(lim_r):.1f} deg)"
        )
    if not cond >= cfg.checks.min_condition:
        return f"ill-conditioned odometry (eigenvalue ratio {cond:.1e} < {cfg.checks.min_condition:.0e})"
    return None


def fill_splat_holes(vert: np.ndarray, nrm: np.ndarray, passes: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Vertex/normal maps (3,H,W) of a point-splatted model render with each empty pixel (z = 0) given a
    neighbour's surfel (8-neighbourhood, ``passes`` times): the gaps between surfels seen closer than they were
    made. A stand-in for the fused prediction (dense where the frame was fused) when the model is rendered at a
    relocalized pose without fusing."""
    v, n = np.ascontiguousarray(vert), np.ascontiguousarray(nrm)
    for _ in range(passes):
        empty = v[2] <= 0
        if not empty.any():
            break
        v2, n2 = v.copy(), n.copy()
        h, w = v.shape[1:]
        vp = np.pad(v, ((0, 0), (1, 1), (1, 1)))
        npd = np.pad(n, ((0, 0), (1, 1), (1, 1)))
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            sv = vp[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            sn = npd[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            take = empty & (sv[2] > 0) & (v2[2] <= 0)
            v2[:, take] = sv[:, take]
            n2[:, take] = sn[:, take]
        v, n = v2, n2
    return np.ascontiguousarray(v), np.ascontiguousarray(n)


def _block_coverage(index: np.ndarray, rows: np.ndarray, cols: np.ndarray, w: int) -> np.ndarray:
    """Which sampled pixels see the model: the model is splatted one surfel per pixel, so a close-up of surfels
    made from farther away leaves holes between them; a pixel sees the model when its block of ~width/80 px holds
    a surfel."""
    h = index.shape[0]
    b = max(2, int(round(w / 80)))
    hb, wb = -(-h // b), -(-w // b)
    pad = np.zeros((hb * b, wb * b), bool)
    pad[: index.shape[0], : index.shape[1]] = index >= 0
    block = pad.reshape(hb, b, wb, b).any(axis=(1, 3))
    return block[(rows // b)[:, None], (cols // b)[None, :]]


def texture_peak(hm, seen, hf, rr, cc, checks, width: int, near: bool = True) -> tuple[float, float, float]:
    """The texture check's peak test: (the NCC without the frame's specular highlights, its largest value with the
    model shifted around the pose by either ring, by the outer ring).

    Highlights: pixels of the frame's high-passed intensity ``hf`` (half resolution, 0..1 grey) more than
    ``check_highlight_rise`` above their local mean, and their 8 neighbours. On wet tissue they are the strongest
    texture there is, and they move with the viewpoint, so over a glittering patch the correlation at the right pose
    falls. Left out, the correlation also rises at a wrong pose, so the pose must be where it peaks: the model's
    texture ``hm`` (sampled at ``rr``, ``cc``; ``seen``: where it has a surfel) shifted by one and two rings of
    ~0.8 and ~1.6 high-pass sigmas (8 directions each) must correlate less, by ``check_peak_margin``. A pose 0.5 mm
    or more off on a textured surface peaks at a shift; a far one correlates nowhere. The other way round, a frame
    whose texture correlates more with the model shifted by the outer ring than at the pose (by
    ``check_peak_reject``) is misaligned by about a high-pass sigma or more even when its correlation passes the
    limit: with instruments over smooth real tissue a pose 1 mm or 0.5 deg off kept ~0.8 of the right pose's.
    Cost: 17 correlations of the sampled pixels, 9 without the inner ring (``near`` False: the second figure is
    then the outer ring's)."""
    spec = np.nan_to_num(hf, nan=0.0) > checks.check_highlight_rise
    spec = cv2.dilate(spec.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    keep = ~spec[rr, cc]
    if keep.sum() < 16:
        return (float("nan"),) * 3
    rr, cc = rr[keep], cc[keep]
    h, w = hm.shape
    hmf, seenf = hm.ravel(), seen.ravel()
    base = rr * w + cc
    y = hf.ravel()[base].astype(np.float64)
    peak = centred_ncc(hmf[base].astype(np.float64), y)[0]
    sigma = checks.check_highpass * width / 2  # px at half resolution
    rings = []
    for r in (max(1, round(0.8 * sigma)),) * near + (max(2, round(1.6 * sigma)),):
        best = -1.0
        for dy, dx in ((r, 0), (-r, 0), (0, r), (0, -r), (r, r), (r, -r), (-r, r), (-r, -r)):
            idx = base + (dy * w + dx)
            ok = (rr >= -dy) & (rr < h - dy) & (cc >= -dx) & (cc < w - dx)
            ok[ok] = seenf[idx[ok]]
            if ok.sum() >= 16:
                best = max(best, centred_ncc(hmf[idx[ok]].astype(np.float64), y[ok])[0])
        rings.append(best)
    return peak, max(rings), rings[-1]


class ModelView:
    """The surfel model rendered at poses, for the checks, the odometry's reference and re-activation."""

    def __init__(self, cfg, surfels, kernels, K: np.ndarray, width: int, height: int, pyramid, device):
        self.cfg, self.surfels, self.kernels = cfg, surfels, kernels
        self.K, self.width, self.height = K, int(width), int(height)
        self.pyr, self.device = pyramid, device
        self._cache = None  # (pose bytes, index, surfel count) of the last render
        self.reactivated = 0  # inactive surfels re-activated since begin_frame()

    def begin_frame(self) -> None:
        self.reactivated = 0

    def invalidate(self) -> None:
        """The model changed: the next render is fresh."""
        self._cache = None

    # ------------------------------------------------------------------ render
    def render_index(self, T_map_cam: np.ndarray) -> np.ndarray:
        """(H,W) int64 index of the model surfel seen by each pixel at a pose (-1 none); the last render is kept
        so that fusing at the same pose does not render again."""
        key = np.asarray(T_map_cam, np.float64).tobytes()
        if self._cache is not None and self._cache[0] == key and self._cache[2] == len(self.surfels):
            return self._cache[1]
        cfg, h, w = self.cfg, self.height, self.width
        index = self.kernels.render_index(
            self.surfels, inv_T(T_map_cam), self.K, h, w, cfg.min_depth, cfg.association.confidence_stable
        )
        self._cache = (key, index, len(self.surfels))
        return index

    def prediction(self, T_map_cam: np.ndarray) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The model's vertex/normal pyramid (camera frame, channel-first) rendered at a pose, without fusing."""
        h, w = self.height, self.width
        index = self.render_index(T_map_cam).reshape(-1)
        ok = index >= 0
        a = self.surfels.storage()[0]
        a = a.index_select(0, torch.as_tensor(np.where(ok, index, 0), device=a.device)).cpu().numpy()
        T_cm = inv_T(T_map_cam)
        R, t = T_cm[:3, :3], T_cm[:3, 3]
        vert = np.where(ok[:, None], np.einsum("ij,kj->ik", a[:, :3].astype(np.float64), R) + t, 0.0)
        nrm = np.where(ok[:, None], np.einsum("ij,kj->ik", a[:, 3:6].astype(np.float64), R), 0.0)
        vert, nrm = vert.astype(np.float32), nrm.astype(np.float32)
        vert, nrm = fill_splat_holes(vert.T.reshape(3, h, w), nrm.T.reshape(3, h, w), passes=2)
        preds = [(torch.from_numpy(vert).to(self.device), torch.from_numpy(nrm).to(self.device))]
        for _ in range(1, self.cfg.odometry.pyramid_levels):
            preds.append(self.kernels.downsample(*preds[-1]))
        return preds

    # ------------------------------------------------------------------ checks
    def check(self, levels, T_map_cam: np.ndarray, peak: bool = False, near_below: float = np.inf) -> ModelCheck:
        """Overlap, depth agreement and texture correlation of the frame with the model rendered at a pose, on the
        pixels of every ``check_stride``-th row/column (see ``_texture``); with ``peak`` its peak test too
        (``texture_peak``; its inner ring only for a correlation below ``near_below``)."""
        cfg = self.cfg
        s = cfg.checks.check_stride
        h, w = self.height, self.width
        index = self.render_index(T_map_cam)
        lv = levels[0]
        rows, cols = np.arange(0, h, s), np.arange(0, w, s)
        idx = index[::s, ::s]
        valid = lv.valid.cpu().numpy()[::s, ::s]
        n_valid = int(valid.sum())
        n_cov = int((valid & _block_coverage(index, rows, cols, w)).sum())
        has = valid & (idx >= 0)
        n_has = int(has.sum())
        if n_valid == 0 or n_has == 0:
            return ModelCheck(n_cov / max(n_valid, 1), 0.0, float("nan"))
        f = self.surfels.storage()[0].cpu().numpy()
        T_cm = inv_T(T_map_cam)
        # (no BLAS in this function: a threaded BLAS on a busy 2-core machine turns a 20k dot into ~100 ms)
        p = f[idx[has], :3].astype(np.float64)
        zm = p[:, 0] * T_cm[2, 0] + p[:, 1] * T_cm[2, 1] + p[:, 2] * T_cm[2, 2] + T_cm[2, 3]
        zf = lv.vertex[2].cpu().numpy()[::s, ::s][has]
        agree = np.abs(zm - zf) <= cfg.checks.check_depth_tolerance * zf
        n_ag = int(agree.sum())
        if n_ag >= 16:
            return ModelCheck(
                n_cov / n_valid, n_ag / n_has, *self._texture(levels, index, f, has, agree, peak, near_below)
            )
        return ModelCheck(n_cov / n_valid, n_ag / n_has, float("nan"))

    def _texture(self, levels, index, f, has, agree, peak: bool = False, near_below: float = np.inf) -> tuple:
        """(NCC, sharpness, peak NCC, side NCC, far NCC) of the frame's texture with the model's on the agreeing
        pixels. The texture is compared high-passed (minus its local box mean over ~2.5 ``check_highpass`` x image
        width), at half resolution (the frame's pyramid level 1, the model's colours at every 2nd pixel, its local
        mean by normalised convolution over the splat's holes): shading and vignetting vary slowly and correlate
        at any pose, the tissue's texture only where the alignment is right. With ``peak``, the ``texture_peak``
        figures (else NaN; the inner ring only for an NCC below ``near_below``)."""
        cfg, s, w = self.cfg, self.cfg.checks.check_stride, self.width
        lv = levels[0]
        idx2 = index[::2, ::2]
        seen2 = idx2 >= 0
        gm = np.zeros(idx2.shape, np.float32)
        c = f[idx2[seen2], 6:9]
        gm[seen2] = (
            c[:, 0] * np.float32(0.299 / 255) + c[:, 1] * np.float32(0.587 / 255) + c[:, 2] * np.float32(0.114 / 255)
        )
        k = 2 * max(1, int(round(1.25 * cfg.checks.check_highpass * w))) + 1  # box ~ Gaussian sigma at half res
        wm = cv2.blur(seen2.astype(np.float32), (k, k))
        hm = gm - cv2.blur(gm, (k, k)) / np.maximum(wm, 1e-3)
        gf = levels[1].grad[0].cpu().numpy() if len(levels) > 1 else lv.grad[0].cpu().numpy()[::2, ::2]
        hf = highpass(gf, cfg.checks.check_highpass, w)
        rr, cc = np.nonzero(has)
        rr, cc = rr[agree] * s // 2, cc[agree] * s // 2
        keep = np.isfinite(hf[rr, cc])  # NaN: next to a masked pixel (instrument)
        if not keep.all():
            rr, cc = rr[keep], cc[keep]
            if rr.size < 16:
                return (float("nan"),) * 5
        x, y = hm[rr, cc].astype(np.float64), hf[rr, cc].astype(np.float64)
        ncc, xx, yy = centred_ncc(x, y)
        sharp = float(np.sqrt(yy / xx)) if xx > 0 else float("nan")
        nan3 = (float("nan"),) * 3
        figures = texture_peak(hm, seen2, hf, rr, cc, cfg.checks, w, ncc < near_below) if peak else nan3
        return (ncc, sharp, *figures)

    def judge(self, levels, T_map_cam: np.ndarray, info: dict, nccs: list, sharps: list) -> str | None:
        """Compare the frame with the model rendered at ``T_map_cam`` (limits relative to the recent tracked frames'
        ``nccs`` / ``sharps``); why it is inconsistent, or None. The figures go into ``info``. The texture's peak
        test (``texture_peak``, without the frame's specular highlights): inconsistent when the model shifted by
        its outer ring correlates more than at the pose (``check_peak_reject``); a correlation below its limit
        still passes when it reaches the limit without highlights and peaks at the pose: the wet tissue's
        glitter, not a misalignment."""
        cfg = self.cfg
        t = time.perf_counter()
        lim = cfg.checks.min_photo_ncc
        if nccs:
            lim = max(lim, cfg.checks.photo_ncc_ratio * float(np.median(nccs)))
        mc = self.check(levels, T_map_cam, cfg.checks.check_highlight_rise > 0, lim)
        info.update(
            model_overlap=mc.overlap,
            model_agreement=mc.agreement,
            photo_ncc=mc.ncc,
            sharpness=mc.sharpness,
            check_ms=info.get("check_ms", 0.0) + (time.perf_counter() - t) * 1e3,
        )
        if not mc.overlap >= cfg.checks.min_model_overlap:
            return f"the frame sees too little of the model ({100 * mc.overlap:.0f}% of its pixels)"
        if not mc.agreement >= cfg.checks.min_model_agreement:
            return f"depth disagrees with the model ({100 * mc.agreement:.0f}% of the overlap agrees)"
        blur_lim = cfg.checks.min_sharpness_ratio * float(np.median(sharps)) if sharps else None
        if blur_lim is not None and mc.sharpness < blur_lim:  # (nan: judged by the NCC below)
            return f"image blurred (texture contrast {mc.sharpness:.2f} of the model's < {blur_lim:.2f})"
        if not mc.ncc >= lim:
            if mc.peak_ncc >= lim and mc.peak_ncc >= mc.side_ncc + cfg.checks.check_peak_margin:
                info["texture_peak"] = mc.peak_ncc
                return None
            peak = "" if np.isnan(mc.peak_ncc) else f"; without highlights {mc.peak_ncc:.2f}, shifted {mc.side_ncc:.2f}"
            return f"texture inconsistent with the model (NCC {mc.ncc:.2f} < {lim:.2f}{peak})"
        if cfg.checks.check_peak_reject > 0 and mc.far_ncc >= mc.peak_ncc + cfg.checks.check_peak_reject:
            return (
                f"texture peaks off the pose (NCC {mc.ncc:.2f}; without highlights {mc.peak_ncc:.2f} there, "
                f"{mc.far_ncc:.2f} shifted)"
            )
        return None

    # ------------------------------------------------------------------ relocalized poses
    def verify_relocalized(self, levels, T_reloc: np.ndarray, cluster, db, frame: int, nccs: list, sharps: list):
        """Refine and verify a relocalized pose: odometry (geometric) against the model rendered there, then the
        full odometry (geometric + photometric) against the cluster's keyframe nearest to it (KeyframeDatabase
        ``db``), as if that keyframe were the previous frame (its image, the model rendered at its pose), then the
        model checks at the refined pose. (T_map_cur, None, info) when it passes, (None, why, info) otherwise."""
        cfg = self.cfg
        info: dict = {}
        self.reactivate(levels, T_reloc, frame, require_alignment=False)  # the region may have left the window
        pred = self.prediction(T_reloc)
        odo = track(levels, pred, levels, np.eye(4), replace(cfg, w_photo=0.0), self.kernels.odometry_level)
        why = self._refinement_failure(odo, levels, "ICP from the relocalized pose", info)
        if why is not None:
            return None, why, info
        T = T_reloc @ odo.T_prev_cur
        if cluster and db is not None and len(db.gray) == len(db):
            j = min((int(i) for i in cluster), key=lambda i: np.linalg.norm(db.poses[i][:3, 3] - T[:3, 3]))
            T_kf = db.poses[j]
            pred = self.prediction(T_kf)
            z = pred[0][0][2]
            d_kf = torch.where(z > 0, z, torch.full_like(z, float("nan")))
            kf_levels = self.pyr.build(d_kf, intensity(db.gray[j]))
            odo = track(levels, pred, kf_levels, inv_T(T_kf) @ T, cfg, self.kernels.odometry_level)
            why = self._refinement_failure(odo, levels, f"odometry against keyframe {j}", info)
            if why is not None:
                return None, why, info
            T = T_kf @ odo.T_prev_cur
        trans, _ = motion_size(inv_T(T_reloc) @ T)
        if trans > cfg.relocalization.reloc_max_correction:
            return None, f"odometry moved the relocalized pose by {trans * 1e3:.1f} mm", info
        why = self.judge(levels, T, info, nccs, sharps)
        return (T if why is None else None), why, info

    def _refinement_failure(self, odo, levels, what: str, info: dict) -> str | None:
        cfg = self.cfg
        if not np.all(np.isfinite(odo.T_prev_cur)):
            return f"{what} diverged"
        if odo.inlier_fraction < cfg.checks.min_inlier_fraction:
            return f"{what}: inlier fraction {odo.inlier_fraction:.2f} < {cfg.checks.min_inlier_fraction:.2f}"
        if odo.residual > cfg.checks.max_residual:
            return f"{what}: residual {odo.residual * 1e3:.2f} mm > {cfg.checks.max_residual * 1e3:.2f} mm"
        info["condition"] = cond = condition(odo.information, levels)
        if not cond >= cfg.checks.min_condition:
            return f"{what}: ill-conditioned (eigenvalue ratio {cond:.1e})"
        info["inlier_fraction"] = odo.inlier_fraction
        return None

    # ------------------------------------------------------------------ revisits
    def reactivate(self, levels, T_map_cam: np.ndarray, frame: int, require_alignment: bool = True) -> int:
        """The revisit (loop-closure) check of the active window: render the INACTIVE surfels near the frame's
        view (the archive batches whose box meets the frame's points in the map frame) at ``T_map_cam``; on the
        pixels where the active model shows nothing but an inactive surfel is seen, compare it with the frame
        (depth within gamma_depth, normal within gamma_theta). When at least ``reactivate_agreement`` of them
        agree (``require_alignment``; a relocalized pose is verified otherwise), the agreeing ones are moved back
        to the working set (as updated at ``frame``), so that the frame fuses into them instead of duplicating the
        surface, and the cached render at this pose is patched with them (no re-render). Cost: the archived
        surfels near the view, not the map. Returns how many were re-activated."""
        cfg, s = self.cfg, self.surfels
        if cfg.window.active_window <= 0 or s.active_start == 0:
            return 0
        lv = levels[0]
        valid = lv.valid.cpu().numpy()
        vtx = lv.vertex.cpu().numpy()
        sub = valid[::4, ::4]
        if not sub.any():
            return 0
        T = np.asarray(T_map_cam, np.float64)
        pts = vtx[:, ::4, ::4][:, sub].astype(np.float64)
        pts = T[:3, :3] @ pts + T[:3, 3:4]
        margin = 0.002
        rows = s.archive_rows(pts.min(1) - margin, pts.max(1) + margin)
        if not len(rows):
            return 0
        T_cm = inv_T(T)
        if s.device.type == "cpu":  # the store itself (no copy)
            f, fi = (x.numpy() for x in s.storage())
            local = rows
        else:  # another device: a host copy of the candidates only
            sel = torch.as_tensor(rows, device=s.device)
            f, fi = (x.index_select(0, sel).cpu().numpy() for x in s.storage())
            local = np.arange(len(rows), dtype=np.int64)
        K = self.K
        arch = integrate_numba.render_rows(
            f,
            fi,
            local,
            T_cm[:3, :3].copy(),
            T_cm[:3, 3].copy(),
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            self.height,
            self.width,
            cfg.min_depth,
            cfg.max_depth,
        )
        active = self.render_index(T)
        pix, agree = integrate_numba.revisit_candidates(
            f,
            arch.reshape(-1),
            active.reshape(-1),
            valid,
            vtx,
            lv.normal.cpu().numpy(),
            T_cm[:3, :3].copy(),
            T_cm[:3, 3].copy(),
            cfg.association.gamma_depth,
            float(np.cos(cfg.association.gamma_theta)),
        )
        n_cand, n_ag = len(pix), int(agree.sum())
        if n_ag == 0 or (require_alignment and (n_cand < 16 or n_ag < cfg.window.reactivate_agreement * n_cand)):
            return 0
        pix = pix[agree]
        j = arch.reshape(-1)[pix]
        new_idx = s.reactivate(j if local is rows else rows[j], frame).cpu().numpy()
        index = active.copy()
        index.reshape(-1)[pix] = new_idx
        self._cache = (T.tobytes(), index, len(s))
        self.reactivated += n_ag
        return n_ag
