"""Instrument mask on the CPU (issue 28 part 2): which pixels of a rectified left image are surgical instruments
(or, optionally, a robot console's overlay), from cues that hold on real laparoscopic video. ROS-free, arrays in,
arrays out: ``InstrumentMasker(InstrumentMaskConfig()).compute(left_rgb, disparity_or_depth, camera, model_depth)
-> MaskResult(mask, score, ms)``; nonzero mask = ignore, as Fusion.process(mask=) and Localizer.localize(mask=)
take it.

Cues, on the image area-decimated to ``working_width`` (320 px: 640x512 -> 320x256; lapnav.instruments.cues,
lapnav.instruments.regions):

1. Appearance. Instruments are grey (black shafts, steel): R, G and B alike. Tissue is red, pink or yellow. The
   score of a pixel is its saturation (max - min) / (max + 16) against a threshold that falls with the brightness
   (0.22 up to grey level 60, 0.09 from 200: the saturation's noise falls with the brightness, and tissue whitened
   by wet reflection keeps 0.15-0.3 where bright metal keeps < 0.09), soft over +-0.05, times a ramp that rules out
   unlit black (< 20). An image whose median saturation is below 0.35 (pale tissue, washed-out picture) gets its
   thresholds shrunk in proportion. Saturated highlights (>= 245) say nothing by themselves: each highlight blob
   takes the mean score of the ring around it, so a highlight on wet tissue is tissue, one on metal is metal.
2. Nearness (with a disparity or depth). rho = q / q_tissue - 1, q the inverse depth (or the disparity, any scale),
   q_tissue the tissue's around the pixel: the fusion model's rendered depth where given (``model_depth``), else
   the mean of the tissue-looking pixels in a window of 5 % of the width (15 % where it holds none). Pixels nearer
   than the tissue by 4-12 % gain up to 0.6 of the missing score, unless their colour is clearly tissue
   (saturation above twice the threshold: folds and organ edges stay tissue).
3. Regions. Instruments enter the view through ports outside it: a connected candidate region is kept when it
   covers >= 0.15 % of the image and touches the border of the picture (the image's edge, or the black frame
   around a video's content) or covers >= 2 %; a region under 2 % must also have a mean score >= 0.85 (pale wet
   tissue and dark folds at the edge score lower). With depth, a region whose depth is known on >= 60 % of it and
   is near on < 10 % of that lies on the tissue and is dropped; one near on more than half is kept anywhere.
   (The stereo knows >= 90 % of textured tissue and 19-57 % of an instrument; at 20 %, until 2026-12-25, a shaft
   that came nearer than the disparity search window, answered on a third of it with the tissue's disparity, was
   dropped on 20 consecutive frames of a simulated flight: IoU 0.50 there.)
4. Back to the image's size: the score bilinearly upsampled inside the kept regions, and recomputed from the
   full-size pixels on the band where the upsampled score is between 0.1 and 0.9 (the edges).
5. Optional (``overlays``, off by default; stateful): console overlays (lapnav.instruments.overlay: textured
   patches at zero disparity with the right image; console colours and pure white text that stay at the same
   pixel without it) that persist for ``overlay_frames`` frames are masked too.

Motion and residuals are not used, nor is the regions' elongation (the border and area rules sufficed on every
set below; elongation would keep sutures).

Cost (bench/bench_instrument_mask.py --quick, 640x512, 2026-12-25, 52cddf1): 4.0 ms per frame from the image
alone, 6.9 ms with the disparity, 7.0 ms with model_depth, against a NumPy reference workload that took 16.5 ms
in the same run (0.24 / 0.42 / 0.43 x; on 2026-12-24, before the changes below, 0.35 / 0.51 / 0.52 x of a 7.6 ms
reference). Given the ``appearance`` of the same image's earlier compute() (depth_node's arrival mask) the mask with
the depth skips the appearance stage, about a third of it. The edge band and the highlights are found with
cv2.findNonZero (np.nonzero cost 0.9 ms on a 640x512 mask), the channel max and min on uint8. A 1280x1024 image
costs ~2x (decimation by 4, the full-size upsampling); the graph's rectified images are 640 px wide. ``occluded``
(the half-occlusion band, lapnav.instruments.occlusion) adds the right image's mask (appearance and regions, no
edge refinement) and ~2.5 ms.

What it gets (same bench; held-out simulator seeds 3-4, 12 settings: procedural and SCARED-texture scenes x N =
1, 2, 3 instruments x default and 0.3 coverage, 20 frames each, all five motions):

* simulator, exact masks: IoU 0.992 mean over 240 frames, every setting's mean >= 0.980 and 10th percentile >=
  0.971, precision 0.999, recall 0.993, the same from the image alone, with the disparity or with the tissue's
  exact depth as model_depth: the simulator's instruments are exactly grey, so appearance decides; depth changes
  the figures in the third decimal. Flights without instruments: nothing masked (their highlights included).
* desaturated images (colour halved towards grey): IoU >= 0.970 per setting, p10 >= 0.960 (the median-saturation
  rule).
* a red colour cast (green and blue x 0.85, a white balance 15 % off): IoU 0.59-0.98 per setting (p10 down to
  0.39), worst where the instruments are large, near and bright (bright metal at saturation 0.15 reads as pale wet
  tissue); precision stays 1.0.
* real, labelled: one EndoVis 2017 frame (da Vinci, porcine, two instruments; its binary mask; a public copy in
  the jlee17/iot-devcloud repository, not shipped), image alone at 640x512: IoU 0.898, precision 0.985, recall
  0.911; the misses are the shafts' dark lower edges that reflect the red tissue and a 1-2 px band along every
  edge where the labels are generous.
* real, unlabelled (qualitative): a 20-frame EndoVis clip (same source, image alone): every instrument masked,
  including a motion-blurred shaft and tool tips at the left edge, but for a tip of 0.15 % of the view in one
  frame; the curved needle is masked with its holder,
  the suture is not; no tissue masked. The SurgT da Vinci clip in ../shared/data (rectified, stereo): nothing
  masked in its 10 frames; pale peritoneum, a dark glossy liver, blood and highlights are all left alone, and so
  is the brown instrument tip at the top edge (0.1 % of the view after rectification, saturation 0.4: a miss).

The IoU targets of issue 28 (>= 0.85 mean, >= 0.70 at p10) are met on the simulator with a wide margin and on the
one real labelled frame (0.90); a single frame is no p10. They are missed under a 15 % white-balance error with
large instruments.

Known failure cases: instruments that are not grey (blood-covered, strongly reflecting red tissue, coloured jaw
inserts or clips, the SurgT tip) are missed; white or grey non-tissue (gauze, a white swab) is masked, which a
pipeline that ignores masked pixels may well want; colour casts as above; instrument parts under 0.15 % of the
view, and tips cut from their shaft by a fold when under 2 % and without depth, are dropped; dark shafts below
grey level ~26 are missed; pale grey tissue in a region of >= 2 % of the view (or a smaller one at the picture's
edge that scores >= 0.85) is masked from the image alone (the depth rule drops it where the depth is known). The
depth rules rely on the stereo: it answers on only 19-57 % of the instruments' pixels in four simulated flights
(little texture, near instruments outside the search range), and a stereo that put a shaft at the tissue's depth
would drop it. Overlays: a still camera over a blue-green spot, or a highlight that stays, is masked once it has
stayed overlay_frames frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from ..errors import InputError
from ..params import param, validate
from ..working_resolution import decimation
from .cues import greyness, instrument_score, model_scale, relative_nearness
from .occlusion import right_occluded
from .overlay import OverlayConfig, OverlayDetector
from .regions import select_regions


@dataclass
class InstrumentMaskConfig:
    """Instrument mask (lapnav.instruments.InstrumentMasker)."""

    working_width: int = param(
        320,
        "the cues are computed on the image area-decimated by width // this (640 px: 2), the mask brought back to "
        "the image's size; 0 = at the image's size",
        unit="px",
    )
    sat_dark: float = param(
        0.22,
        "a pixel up to value_mid bright is instrument-grey (score 0.5) at this saturation, (max - min) / (max + "
        "dark_offset) over the RGB channels (tissue is more saturated); the threshold falls with the brightness "
        "as the saturation's noise does",
        range=(0.0, 1.0),
    )
    sat_bright: float = param(
        0.09,
        "the same at value_bright and brighter (tissue whitened by wet reflection keeps some saturation, bright "
        "metal almost none); linear in between",
        range=(0.0, 1.0),
    )
    sat_ramp: float = param(0.05, "half width of the soft saturation threshold", range=(0.001, 1.0))
    tissue_sat_ref: float = param(
        0.35,
        "an image whose median saturation is below this (pale tissue, a washed-out picture) gets its saturation "
        "thresholds shrunk in proportion; 0 = never",
        range=(0.0, 1.0),
    )
    min_sat_factor: float = param(0.4, "the thresholds shrink at most to this share", range=(0.05, 1.0))
    value_mid: float = param(60.0, "brightness up to which sat_dark applies", unit="grey levels")
    value_bright: float = param(200.0, "brightness from which sat_bright applies", unit="grey levels")
    dark_offset: float = param(
        16.0, "added to the max in the saturation's denominator (dark pixels count as grey)", unit="grey levels"
    )
    dark_level: float = param(
        20.0,
        "no instrument below this brightness (unlit black: outside the scope's image, a video's black)",
        unit="grey levels",
    )
    dark_ramp: float = param(12.0, "the score ramps up over this much above dark_level", unit="grey levels")
    specular_level: float = param(
        245.0,
        "pixels this bright are highlights: each highlight blob takes the score of the ring around it",
        unit="grey levels",
    )
    threshold: float = param(0.5, "instrument where the score is above this", range=(0.0, 1.0))
    tissue_score: float = param(
        0.3, "pixels scoring below this are tissue for the nearness reference", range=(0.0, 1.0)
    )
    near_low: float = param(
        0.04,
        "relative nearness (q / q_tissue - 1, q inverse depth) from which depth adds to the score",
        range=(0.0, 10.0),
    )
    near_high: float = param(0.12, "relative nearness at which depth adds near_weight", range=(0.0, 10.0))
    near_weight: float = param(
        0.6, "how much nearness adds: score + (1 - score) * near_weight * ramp", range=(0.0, 1.0)
    )
    near_sat_factor: float = param(
        2.0,
        "nearness adds only where the saturation is below this times the thresholds (a tissue-coloured pixel stays "
        "tissue however near: folds, organ edges)",
        range=(1.0, 10.0),
    )
    surface_window: float = param(
        0.05,
        "window of the local tissue reference (normalised convolution of the tissue pixels' inverse depth; "
        "3x as wide where it holds no tissue), a share of the working width",
        range=(0.005, 1.0),
    )
    min_area: float = param(0.0015, "regions smaller than this share of the image are dropped", range=(0.0, 1.0))
    interior_area: float = param(
        0.02,
        "a region that does not touch the picture's border (the image's edge or a black frame around the content) "
        "needs this share of the image",
        range=(0.0, 1.0),
    )
    small_score: float = param(
        0.85, "a region smaller than interior_area needs at least this mean score", range=(0.0, 1.0)
    )
    near_level: float = param(
        0.06, "relative nearness above which a region's pixel counts as nearer than the tissue", range=(0.0, 10.0)
    )
    min_known: float = param(
        0.6,
        "the depth rule judges a region whose depth is known on at least this share of it (textured tissue: >= 0.9; "
        "the stereo answers on 19-57 % of an instrument, and an instrument nearer than the search window gets the "
        "tissue's disparity carried over it by the matcher where it does)",
        range=(0.0, 1.0),
    )
    min_near: float = param(
        0.1,
        "such a region with fewer near pixels than this share of its known ones lies on the tissue: dropped",
        range=(0.0, 1.0),
    )
    refine_edges: bool = param(
        True, "recompute the appearance at the image's size on the band where the upsampled score is uncertain"
    )
    right_occlusion: bool = param(
        True,
        "with the pair's right image and disparity (``occluded``): the tissue beside an instrument that the right "
        "view sees only behind it (lapnav.instruments.occlusion) has no depth: its answer is dropped",
    )
    occlusion_margin: int = param(
        -1, "px that band is grown by along the rows; -1 = 0.5 % of the width (at least 2)", unit="px", range=(-1, 100)
    )
    overlays: bool = param(
        False,
        "also mask console overlays (lapnav.instruments.overlay: at zero disparity given the right image, else "
        "console colours or pure white that stay at the same pixel) found in overlay_frames frames (stateful)",
    )
    overlay_frames: int = param(5, "frames an overlay pixel must persist", unit="frames", range=(1, 1000))

    def __post_init__(self):
        validate(self)
        if self.near_high <= self.near_low:
            raise ValueError(f"near_high must be above near_low, got {self.near_high} <= {self.near_low}")


@dataclass(frozen=True)
class Appearance:
    """The appearance stage of one image at the working size (``MaskResult.appearance``): what a later
    ``compute`` of the same image, with its depth, starts from instead of computing it again."""

    shape: tuple[int, int]  # (H, W) of the image it was computed from
    score: np.ndarray  # appearance score (smoothed), working size
    value: np.ndarray  # channel max, working size (grey levels)
    minimum: np.ndarray  # channel min, working size
    factor: float  # the image's saturation-threshold factor (lapnav.instruments.cues.sat_factor)


@dataclass
class MaskResult:
    mask: np.ndarray  # (H, W) bool: instrument (or console overlay) pixels of the left image
    score: np.ndarray  # (H, W) float32 in [0, 1]: the cues' score before the region rules (mask: above threshold)
    ms: float  # wall time of compute(), milliseconds
    regions: int = 0  # instrument regions kept
    geometry: bool = False  # whether a depth or disparity took part
    appearance: Appearance | None = None  # the image's appearance stage, for a later compute() of the same image


class InstrumentMasker:
    """Instrument mask of rectified left images (see the module docstring). One masker per camera stream when
    ``overlays`` is on (it remembers where overlays stayed); otherwise stateless."""

    def __init__(self, cfg: InstrumentMaskConfig | None = None):
        self.cfg = cfg or InstrumentMaskConfig()
        ov = OverlayConfig(working_width=self.cfg.working_width, frames=self.cfg.overlay_frames)
        self._overlay = OverlayDetector(ov) if self.cfg.overlays else None
        self._right: InstrumentMasker | None = None  # the right view's (``occluded``)

    def compute(
        self,
        left_rgb_rectified: np.ndarray,
        disparity_or_depth=None,
        camera=None,
        model_depth: np.ndarray | None = None,
        *,
        kind: Literal["auto", "disparity", "depth"] = "auto",
        right_rgb_rectified: np.ndarray | None = None,
        appearance: Appearance | None = None,
    ) -> MaskResult:
        """The mask of one rectified left image (HxWx3 uint8 RGB).

        ``disparity_or_depth``: the depth stage's disparity (px) or depth (m) of this image (NaN or <= 0 unknown;
        any size: sampled to the working grid; a DepthResult is read for its disparity), or None (appearance
        only). ``kind`` "auto": depth when the median is below 1 (metres), else disparity. ``camera``: the
        rectified StereoCamera of the image (optional: the disparity's principal-point offset, the scale of
        model_depth against a disparity). ``model_depth``: the fusion model's depth rendered at the tracked pose
        (m, NaN where the model has none): the tissue reference there instead of the local one.
        ``right_rgb_rectified``: the pair's right image, for ``overlays`` (zero disparity; without it the overlay
        detector falls back on console colours, lapnav.instruments.overlay). ``appearance``: the
        ``MaskResult.appearance`` of an earlier compute() of this same image (e.g. from the image alone on its
        arrival), whose appearance stage is then not computed again (the caller vouches that it is the same image;
        one of another size is ignored)."""
        t0 = time.perf_counter()
        img = _check_image(left_rgb_rectified)
        cfg = self.cfg
        H, W = img.shape[:2]
        k = decimation(W, cfg.working_width)
        w, h = max(W // k, 1), max(H // k, 1)
        if appearance is None or appearance.shape != (H, W) or appearance.score.shape != (h, w):
            small = img if k == 1 else cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            a, V, m, factor = instrument_score(small, cfg)
            appearance = Appearance((H, W), cv2.blur(a, (3, 3)), V, m, factor)
        a, V, m, factor = appearance.score, appearance.value, appearance.minimum, appearance.factor
        rho = near = None
        if disparity_or_depth is not None:
            q, q_model = _nearness_inputs(disparity_or_depth, model_depth, camera, kind, (w, h), a < cfg.tissue_score)
            if q is not None:
                win = max(3, int(round(cfg.surface_window * w)) | 1)
                rho = relative_nearness(q, a < cfg.tissue_score, win, q_model)
                near = np.nan_to_num(np.clip((rho - cfg.near_low) / (cfg.near_high - cfg.near_low), 0, 1))
                near *= greyness(V, m, cfg, cfg.near_sat_factor * factor)  # never on clearly tissue colours
                a = a + (1 - a) * np.float32(cfg.near_weight) * near
        thr = np.float32(cfg.threshold)
        dark = V < np.float32(cfg.dark_level)
        keep, regions = select_regions((a > thr).astype(np.uint8), a, rho, cfg, dark)
        overlay = self._overlay.update(img, right_rgb_rectified) if self._overlay is not None else None
        if k == 1:  # (the score a copy, not the appearance's own array, which may be reused)
            score, mask = (a.copy() if a is appearance.score else a), (a > thr) & (keep > 0)
        else:
            score, mask = self._upsample(img, a, keep, near, k, (W, H), factor)
        if overlay is not None and overlay.any():  # (at the image's size)
            mask |= overlay
            score = np.maximum(score, overlay.astype(np.float32))
        ms = (time.perf_counter() - t0) * 1e3
        return MaskResult(mask, score.astype(np.float32, copy=False), ms, regions, rho is not None, appearance)

    def occluded(self, right_rgb_rectified: np.ndarray, disparity, left_mask: np.ndarray | None) -> np.ndarray | None:
        """The left image's pixels whose depth cannot be measured because the right view sees them only behind an
        instrument (lapnav.instruments.occlusion; bool at the disparity's size), or None when ``right_occlusion``
        is off or the right view shows no instrument. ``right_rgb_rectified``: the pair's right image (its
        instruments from their appearance, as ``compute`` finds them in the left one); ``disparity``: the depth
        stage's (px, x_left - x_right, NaN unknown; a DepthResult is read for it); ``left_mask``: the left image's
        instruments."""
        if not self.cfg.right_occlusion:
            return None
        if hasattr(disparity, "disparity") and not isinstance(disparity, np.ndarray):
            disparity = disparity.disparity
        disp = np.asarray(disparity, np.float32)
        if self._right is None:  # (a masker of its own: the overlay history is the left view's)
            self._right = InstrumentMasker(replace(self.cfg, overlays=False, refine_edges=False))
        right = self._right.compute(right_rgb_rectified).mask  # (its edges unrefined: the band's margin covers them)
        if not right.any():
            return None
        if right.shape != disp.shape:
            right = cv2.resize(right.view(np.uint8), disp.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        lm = None if left_mask is None or left_mask.shape != disp.shape else left_mask
        margin = None if self.cfg.occlusion_margin < 0 else self.cfg.occlusion_margin
        band = right_occluded(right, disp, lm, margin)
        return band if band.any() else None

    def reset(self) -> None:
        """Forget the overlay history (a new stream)."""
        if self._overlay is not None:
            self._overlay.reset()

    def _upsample(self, img, a, keep, near, k, size, factor):
        """(score, mask) at the image's size: the working score bilinearly upsampled, within the kept regions
        (nearest, grown by k px); with refine_edges, the appearance recomputed at full size where the upsampled
        score is between 0.1 and 0.9 inside a kept region (the edges), the depth's part taken from the working
        grid."""
        cfg = self.cfg
        score = cv2.resize(a, size, interpolation=cv2.INTER_LINEAR)
        kf = cv2.resize(keep, size, interpolation=cv2.INTER_NEAREST)
        kf = cv2.dilate(kf, np.ones((k + 1, k + 1), np.uint8)) > 0
        if cfg.refine_edges:
            band = cv2.findNonZero((kf & (score > 0.1) & (score < 0.9)).view(np.uint8))  # (20x np.nonzero's speed)
            if band is not None:
                xs, ys = band.reshape(-1, 2).T
                c0, c1, c2 = img[ys, xs].T  # (uint8: channel-wise max and min, faster than an axis reduction)
                V = np.maximum(np.maximum(c0, c1), c2).astype(np.float32)
                g = greyness(V, np.minimum(np.minimum(c0, c1), c2).astype(np.float32), cfg, factor)
                if near is not None:
                    hh, ww = near.shape
                    nb = near[np.minimum(ys // k, hh - 1), np.minimum(xs // k, ww - 1)]
                    g = g + (1 - g) * np.float32(cfg.near_weight) * nb
                spec = V >= np.float32(cfg.specular_level)
                score[ys, xs] = np.where(spec, score[ys, xs], g)
        return score, (score > np.float32(cfg.threshold)) & kf


def _check_image(img) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise InputError("instrument mask: the left image must be an HxWx3 RGB array")
    if img.dtype != np.uint8:
        raise InputError(f"instrument mask: the left image must be uint8, got {img.dtype}")
    return img


def _nearness_inputs(obs, model_depth, camera, kind, size, tissue):
    """(q, q_model) at the working size: q the observed inverse depth (1/m) or disparity minus the principal
    offset (px), q_model the model's in the same units (None without model_depth or a scale); (None, None)
    when the observation holds no valid value."""
    if hasattr(obs, "disparity") and not isinstance(obs, np.ndarray):
        obs, kind = obs.disparity, "disparity"
    arr = np.asarray(obs, dtype=np.float32)
    if arr.ndim != 2 or arr.size == 0:
        raise InputError("instrument mask: the disparity or depth must be an HxW array")
    src_w = arr.shape[1]
    arr = cv2.resize(arr, size, interpolation=cv2.INTER_NEAREST)
    good = np.isfinite(arr) & (arr > 0)
    if not good.any():
        return None, None
    if kind == "auto":
        kind = "depth" if float(np.median(arr[good])) < 1.0 else "disparity"
    if kind not in ("disparity", "depth"):
        raise InputError(f"instrument mask: kind must be auto, disparity or depth, got {kind!r}")
    scale = src_w / camera.width if camera is not None else 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == "depth":
            q = np.where(good, 1.0 / arr, np.nan).astype(np.float32)
        else:
            off = _principal_offset(camera) * scale if camera is not None else 0.0
            q = np.where(good, arr - np.float32(off), np.nan).astype(np.float32)
        if model_depth is None:
            return q, None
        md = cv2.resize(np.asarray(model_depth, dtype=np.float32), size, interpolation=cv2.INTER_NEAREST)
        inv = np.where(np.isfinite(md) & (md > 0), 1.0 / md, np.nan).astype(np.float32)
    if kind == "depth":
        return q, inv
    s = camera.fx * camera.baseline * scale if camera is not None and camera.right is not None else None
    s = s if s is not None else model_scale(q, inv, tissue)
    return q, (None if s is None else (inv * np.float32(s)).astype(np.float32))


def _principal_offset(camera) -> float:
    return float(camera.left.P[0, 2] - camera.right.P[0, 2]) if camera.right is not None else 0.0
