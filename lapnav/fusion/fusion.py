"""The fusion pipeline: per frame, odometry against the surfel model, then association and fusion.

``Fusion.process(depth, image, stamp)`` returns a ``TrackResult``; the map frame is the first tracked left camera
pose (T_map_cam of the first frame = I). A frame is

* ``skipped: <why>``     : unusable input (wrong size, stamp not after the previous one, too little valid depth);
                           nothing changes;
* ``initialised``        : first usable frame (after construction, reset() or set_camera()): all valid pixels
                           become surfels;
* ``lost: <why>``        : odometry failed its checks; the map is not touched, no pose is reported as tracked;
* ``relocalized: <how>`` : the pose comes from relocalization against the keyframes of the map built so far,
                           verified by odometry against the model from that pose; reported as tracked, not fused
                           (the next frames are tracked from it and fused);
* ``ok``                 : tracked and fused.

``TrackResult.state`` is the tracker's state after the frame: ``initialising`` (no map yet), ``tracking``,
``relocalized`` (this frame), ``lost`` (with ``reason``). A frame is ``lost`` when the odometry diverged, has too
few correspondences or too large a residual, jumped further than the speed limits allow for the stamp gap, or is
inconsistent with the model rendered at the estimate (the share of the frame that sees the model, the share of it
that agrees in depth, the normalised cross-correlation of the frame's intensity with the model's colour) or
ill-conditioned. After a gap (a stamp gap > ``max_gap`` or any lost / depth-less frame since the last tracked
one) the odometry's pose is only accepted when relocalization confirms it; while lost, relocalization runs every
``reloc_period`` frames and tracking resumes from its (verified) pose. The constant-velocity motion prior is the
last relative motion scaled to the stamp gap on SE(3) (``exp(dt / dt_last * log(T_last))``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from ..camera import StereoCamera
from ..config import config_to_dict
from ..geometry import exp_se3, inv_T, log_se3
from ..mapdir import MapData
from ..torch_threads import torch_threads
from ..working_resolution import grid_factor, resize_frame, working_camera, working_size
from . import integrate_numba
from .config import FusionConfig
from .image_quality import DetailMonitor, fine_detail
from .image_tracking import highpass, image_levels, make_reference, track_image
from .kernels import pick_kernels
from .keyframes import KeyframeSelector
from .odometry import depth_scaled_condition, motion_size, track
from .pyramid import PyramidBuilder, intensity
from .relocalization import KeyframeDatabase
from .surfel_init import confidence_map
from .surfel_map import SurfelMap


@dataclass
class TrackResult:
    stamp: float
    T_map_cam: np.ndarray  # 4x4: the estimate (for a lost/skipped frame: the last tracked pose)
    tracked: bool
    fused: bool
    status: str  # "ok" | "initialised" | "lost: <why>" | "skipped: <why>"
    num_surfels: int
    inlier_fraction: float  # geometric correspondences / valid pixels (1.0 on initialisation)
    residual: float  # m: robust std of the inliers' point-to-plane residuals (0 on initialisation)
    ms: float  # wall time of process()
    state: str = ""  # tracker state after the frame: "initialising" | "tracking" | "relocalized" | "lost"
    reason: str = ""  # why lost (or skipped), "" otherwise
    gap: float = 0.0  # s: stamp gap since the last tracked frame (0 on initialisation)
    model_overlap: float = float("nan")  # share of the frame's valid pixels that see a model surfel at the estimate
    model_agreement: float = float("nan")  # share of those whose depth agrees with the model
    photo_ncc: float = float("nan")  # normalised cross-correlation of intensity with the model's colour there
    condition: float = float("nan")  # smallest / largest eigenvalue of the odometry's (depth-scaled) system
    sharpness: float = float("nan")  # high-passed contrast of the frame / of the model there (blur: << 1)
    detail: float = float("nan")  # fine image detail / its median over the recent tracked frames (blur: << 1)
    relocalization: str = ""  # what relocalization said on this frame ("" when it did not run)
    reloc_ms: float = 0.0  # ms of relocalization (query) on this frame
    keyframe_ms: float = 0.0  # ms this frame spent adding a relocalization keyframe (0: none; ~0.5: queued)
    check_ms: float = 0.0  # ms of the model-consistency check(s) on this frame (its render is reused to fuse)
    active_surfels: int = 0  # surfels in the active window (rendered / fused into); num_surfels counts all
    reactivated: int = 0  # inactive surfels re-activated on this frame (a revisit; fused into, not duplicated)
    source: str = "depth"  # what the pose was measured from: "depth" (odometry + model checks) or "image"


@dataclass
class ModelCheck:
    overlap: float
    agreement: float
    ncc: float
    sharpness: float = float("nan")  # std of the frame's high-passed intensity / the model's, over the same pixels


class Fusion:
    def __init__(self, cfg: FusionConfig, camera: StereoCamera):
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        # the per-pixel / per-surfel work: numba loops on CPU (cfg.compiled), torch ops otherwise; chosen once here
        self.kernels = pick_kernels(bool(cfg.compiled), self.device)
        self.surfels = SurfelMap(self.device)
        self.keyframes = KeyframeSelector(cfg.keyframe_translation, cfg.keyframe_rotation, cfg.max_keyframes)
        self.reloc_db: KeyframeDatabase | None = None
        self.restarts = 0  # young maps restarted (cfg.restart_within)
        self._detail = DetailMonitor(cfg.min_detail_ratio, rebase_after=cfg.detail_rebase_after)
        self._img_lock = threading.Lock()  # track_image runs beside process (another thread of a live node)
        self._received_image = None  # the last frame as process received it (a new keyframe's source)
        self.set_camera(camera)

    # ------------------------------------------------------------------ state
    def set_camera(self, camera: StereoCamera) -> None:
        """Use a new (rectified) camera; the map is re-initialised (the next usable frame starts a new map).
        Frames of a camera at least twice ``working_width`` wide are fused decimated (``self.camera`` is the working
        camera; ``process`` accepts frames of either size)."""
        self.input_size = (int(camera.height), int(camera.width))
        self.input_camera = camera  # what maps record as their camera (to_map_data); self.camera is the grid's
        camera = working_camera(camera, self.cfg.working_width)
        self.camera = camera
        self.width, self.height = int(camera.width), int(camera.height)
        self.K = np.asarray(camera.K, dtype=float)
        self.pyr = PyramidBuilder(
            self.K,
            self.width,
            self.height,
            self.cfg.pyramid_levels,
            self.cfg.max_depth_jump,
            self.device,
            self.cfg.normal_smoothing,
            self.kernels.normal_map,
        )
        self._conf0 = confidence_map(self.pyr.K[0], self.height, self.width, self.cfg.confidence_sigma)
        descriptor = self.reloc_db._descriptor if self.reloc_db is not None else None  # keep a loaded network
        if self.reloc_db is not None:
            self.reloc_db.close()
        self.reloc_db = (
            KeyframeDatabase(
                self.K,
                self.width,
                self.height,
                self.cfg.reloc_keyframe_translation,
                self.cfg.reloc_keyframe_rotation,
                self.cfg.reloc_max_keyframes,
                descriptor=descriptor,
                background=self.cfg.reloc_keyframes_background,
            )
            if self.cfg.relocalize
            else None
        )
        self.reset()

    def reset(self) -> None:
        """Forget the map, trajectory and keyframes; the next usable frame re-initialises."""
        self.surfels.clear()
        self.keyframes.reset()
        self._trajectory: list[tuple[float, np.ndarray]] = []
        self._last_stamp: float | None = None
        self._frame = 0
        self._T_map_prev: np.ndarray | None = None
        self._velocity: tuple[np.ndarray, float] | None = None  # (last relative motion, its stamp gap)
        self._prev_levels = None
        self._prev_pred = None
        self._last_tracked_stamp: float | None = None
        self._dts: list[float] = []  # stamp gaps of the last tracked frames (s)
        self._nccs: list[float] = []  # model texture correlation of the last tracked frames
        self._sharps: list[float] = []  # ... and their texture contrast relative to the model's
        self._gap_frames = 0  # lost or depth-less frames since the last tracked one
        self._detail.reset()
        self._lost_frames = 0
        self._state, self._reason = "initialising", ""
        self._continuing = False  # the camera must be found in the map (load_map, rewind) before tracking goes on
        self._find_why = ""  # ... why: "continuing a saved map", "stamps went back 100.0 s"
        self._loaded = False  # the map continues a saved one: never restarted as a young map
        self._render_cache = None  # (pose bytes, index) of the last model render at an estimate
        self._reactivated = 0  # inactive surfels re-activated on the current frame
        with self._img_lock:
            self._ref_frame = None  # (stamp, T_map_cam, prediction, levels) of the last fused frame: track_image's
            self._ref = None  # ... its image_tracking.Reference (built on first use)
            self._image_nccs = []  # texture correlation of the last image-tracked frames
            self._image_poses = {}  # stamp -> (reference stamp, T_map_cam) of the recent image-tracked frames
        if self.reloc_db is not None:
            self.reloc_db.reset()

    @property
    def last_stamp(self) -> float | None:
        """Stamp (s) of the last frame processed since the map started (None before the first)."""
        return self._last_stamp

    @property
    def initialised(self) -> bool:
        return self._T_map_prev is not None

    @property
    def trajectory(self) -> list[tuple[float, np.ndarray]]:
        """(stamp, T_map_cam) of every tracked (or initialising) frame, in order."""
        return [(s, T.copy()) for s, T in self._trajectory]

    @property
    def num_surfels(self) -> int:
        """Live surfels, active and inactive."""
        return self.surfels.num_surfels

    # ------------------------------------------------------------------ per frame
    @property
    def state(self) -> str:
        """The tracker's state: "initialising" | "tracking" | "relocalized" | "lost"."""
        return self._state

    def _result(self, stamp, t0, tracked, fused, status, inl=0.0, res=float("nan"), **extra) -> TrackResult:
        T = np.eye(4) if self._T_map_prev is None else self._T_map_prev.copy()
        if status.startswith("skipped:"):
            extra.setdefault("reason", status[len("skipped: ") :])
        extra.setdefault("reactivated", self._reactivated)
        return TrackResult(
            float(stamp),
            T,
            tracked,
            fused,
            status,
            self.surfels.num_surfels,
            float(inl),
            float(res),
            (time.perf_counter() - t0) * 1e3,
            state=self._state,
            active_surfels=self.surfels.num_active,
            **extra,
        )

    def _lose(self, why: str, dt: float | None = None) -> None:
        """Lost: nothing fused. The velocity is kept while the last tracked frame is at most a gap away (``dt``:
        its stamp gap), so that the next frame's prior still extrapolates the camera's motion over the whole gap —
        in a live graph that drops frames a lost frame means a larger step next time, not a stopped camera."""
        self._state, self._reason = "lost", why
        if dt is None or dt > self._max_gap():
            self._velocity = None
        self._gap_frames += 1
        self._lost_frames += 1

    def process(
        self, depth: np.ndarray, image: np.ndarray, stamp: float, confidence: np.ndarray | None = None
    ) -> TrackResult:
        """Track and fuse one frame: depth (H,W) float32 metres (NaN = invalid), image (H,W,3) uint8 RGB (or
        (H,W) mono) rectified left, at the camera's size or an integer decimation of it
        (lapnav.working_resolution.grid_factor), stamp seconds (strictly increasing). ``confidence`` (optional,
        (H,W) float in [0, 1], e.g. ``DepthResult.confidence`` / /stereo/confidence): a new surfel's confidence
        is the radial weight times it (paper Eq. 11 x the depth stage's confidence), and every measurement is
        weighted by it when fused, so a surfel from a low-confidence pixel needs more (or more confident) later
        observations to become stable (exported, preferred by the model prediction)."""
        t0 = time.perf_counter()
        self._reactivated = 0
        self._received_image = image  # a new keyframe's source (cfg.keyframe_width), before any decimation here
        grid = tuple(np.shape(depth)[:2])
        if (
            grid != (self.height, self.width)
            and np.shape(image)[:2] == grid
            and grid_factor(self.input_size[::-1], grid[::-1]) is not None
        ):  # the camera's frames, or an integer decimation of them (a stage upstream works at a smaller size)
            depth, image = resize_frame(depth, image, (self.width, self.height))
            if confidence is not None and np.shape(confidence)[:2] == grid:
                confidence = resize_frame(np.asarray(confidence, np.float32), None, (self.width, self.height))[0]
        conf = None
        if confidence is not None:
            c = np.asarray(confidence)
            if c.shape != (self.height, self.width) or not np.issubdtype(c.dtype, np.number):
                return self._result(
                    stamp,
                    t0,
                    False,
                    False,
                    f"skipped: confidence of shape {c.shape} does not match the camera's {self.width}x{self.height}",
                )
            c = np.clip(np.nan_to_num(c.astype(np.float32), nan=0.0), 0.0, 1.0)
            if not np.all(c > 0):  # a pixel of zero confidence is no measurement
                depth = (
                    np.where(c > 0, np.asarray(depth, np.float32), np.float32(np.nan))
                    if np.shape(depth) == c.shape
                    else depth
                )
            conf = torch.as_tensor(c, device=self.device)
        with torch_threads(self.cfg.cpu_threads if self.device.type == "cpu" else 0), torch.no_grad():
            return self._process(depth, image, stamp, t0, confidence=conf)

    def _process(
        self, depth: np.ndarray, image: np.ndarray, stamp: float, t0: float, confidence: torch.Tensor | None = None
    ) -> TrackResult:
        cfg = self.cfg
        depth = np.asarray(depth)
        image = np.asarray(image)
        size = (self.height, self.width)
        if depth.shape != size:
            got = f"{depth.shape[1]}x{depth.shape[0]}" if depth.ndim == 2 else f"of shape {depth.shape}"
            return self._result(
                stamp, t0, False, False, f"skipped: depth is {got}, camera is {self.width}x{self.height}"
            )
        if image.shape[:2] != size or image.dtype != np.uint8 or not (image.ndim == 2 or image.shape[2:] == (3,)):
            return self._result(
                stamp,
                t0,
                False,
                False,
                f"skipped: image is not a uint8 RGB/mono image of the camera's size ({self.width}x{self.height})",
            )
        if not np.isfinite(stamp):
            return self._result(stamp, t0, False, False, "skipped: stamp is not finite")
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return self._result(
                stamp,
                t0,
                False,
                False,
                f"skipped: stamp {stamp:.6f} not after the previous {self._last_stamp:.6f} (out of order)",
            )
        self._last_stamp = float(stamp)
        rgb = np.repeat(image[..., None], 3, 2) if image.ndim == 2 else image
        d = torch.as_tensor(np.ascontiguousarray(depth, dtype=np.float32), device=self.device)
        d = torch.where((d >= cfg.min_depth) & (d <= cfg.max_depth), d, torch.full_like(d, float("nan")))
        frac = float(torch.isfinite(d).float().mean())
        if frac < cfg.min_valid_fraction:
            why = f"{'no' if frac == 0 else 'too little'} valid depth ({100 * frac:.1f}% of pixels)"
            if self.initialised:  # the view is blocked: a gap, no pose is known until it is found again
                self._lose(why)
            return self._result(stamp, t0, False, False, f"skipped: {why}")
        new = self.kernels.surfel_maps(
            d,
            self.pyr.K[0],
            self.pyr.rays[0],
            self._conf0,
            cfg.max_depth_jump,
            cfg.min_normal_z,
            cfg.normal_radius,
            cfg.normal_smoothing,
        )
        if confidence is not None:
            new.confidence = new.confidence * confidence  # radial weight x depth confidence
        gray = intensity(rgb)
        levels = self.pyr.build(d, gray, new.vertex, new.normal, new.valid)
        colors = torch.as_tensor(rgb, device=self.device).permute(2, 0, 1).float().contiguous()
        detail = fine_detail(gray) if cfg.min_detail_ratio > 0 else float("nan")

        if self._continuing:  # a saved map: the camera must be found in it, never a new map over it
            return self._find_in_loaded_map(levels, rgb, stamp, t0, detail)
        if not self.initialised:
            self._detail.accept(detail)
            return self._start_map(new, levels, colors, stamp, rgb, t0, "initialised")

        dt = float(stamp) - self._last_tracked_stamp
        info = {"gap": dt}
        info["detail"], why = self._detail.judge(detail)
        if why is not None:  # a degraded image (blur burst): neither tracked nor fused, no relocalization on it
            self._lose(why, dt)
            return self._result(stamp, t0, False, False, f"lost: {why}", reason=why, **info)
        max_gap = self._max_gap()
        gap = self._gap_frames > 0 or (bool(self._dts) and dt > max_gap)  # no stamp gap before a rate is known
        with self._img_lock:
            img = self._image_poses.pop(float(stamp), None)
        if self._velocity is None and img is not None and img[0] == self._last_tracked_stamp:
            # no velocity (the map's start, after a gap) but its image was posed against the last fused frame:
            # the odometry starts there (a velocity, where known, is the better start: unchanged)
            T_init = inv_T(self._T_map_prev) @ img[1]
        else:
            T_init = self._motion_prior(dt, max_gap)
        odo, T_map_cur, why = self._track_from(levels, self._T_map_prev, T_init, dt, info)
        # a young map restarts when the frame it lost follows a gap or comes before any frame rate is known (a live
        # start); a frame of a steady stream that does not fit (another scene, a glitch) is lost, never fused
        young = not self._loaded and len(self._trajectory) <= cfg.restart_within
        if why is not None and young and (gap or not self._dts):
            res = self._restart(why, new, levels, colors, stamp, rgb, t0)
            self._detail.accept(detail)
            return res
        # after a gap: relocalize to confirm an odometry that passed (always) or to find the way back (throttled)
        reloc_due = self.reloc_db is not None and (why is None or self._lost_frames % cfg.reloc_period == 0)
        if gap and reloc_due:
            reloc = self.reloc_db.localize(rgb)
            info["relocalization"], info["reloc_ms"] = reloc.message, reloc.ms
            if why is None:
                if reloc.success:
                    dtr, drot = motion_size(inv_T(reloc.T_map_cam) @ T_map_cur)
                    if dtr > cfg.reloc_agree_translation or drot > cfg.reloc_agree_rotation:
                        why = (
                            f"odometry after a {dt:.2f} s gap disagrees with relocalization by {dtr * 1e3:.1f} mm "
                            f"/ {np.degrees(drot):.1f} deg"
                        )
                elif cfg.gap_requires_relocalization:
                    why = f"odometry after a {dt:.2f} s gap not confirmed ({reloc.message})"
            if why is not None and reloc.success:  # resume from the relocalized pose once it is verified
                T_v, why_v, info_v = self._verify_relocalized(levels, reloc.T_map_cam, reloc.cluster)
                if why_v is None:
                    self._resume(levels, T_v, stamp)
                    self._detail.accept(detail)
                    inl = info_v.pop("inlier_fraction", 0.0)
                    info.update(info_v)
                    return self._result(stamp, t0, True, False, f"relocalized: {reloc.message}", inl, **info)
                why = f"{why}; relocalized pose failed verification: {why_v}"
        if why is not None:
            self._lose(why, dt)
            return self._result(
                stamp, t0, False, False, f"lost: {why}", odo.inlier_fraction, odo.residual, reason=why, **info
            )
        self._velocity = (odo.T_prev_cur, dt) if not gap else None
        if not gap:
            self._dts.append(dt)
            del self._dts[:-10]
        if np.isfinite(info.get("photo_ncc", float("nan"))):
            self._nccs.append(info["photo_ncc"])
            del self._nccs[:-10]
        if np.isfinite(info.get("sharpness", float("nan"))):
            self._sharps.append(info["sharpness"])
            del self._sharps[:-10]
        self._T_map_prev = T_map_cur
        self._last_tracked_stamp = float(stamp)
        self._gap_frames = self._lost_frames = 0
        self._state, self._reason = "tracking", ""
        self._detail.accept(detail)
        info["keyframe_ms"] = self._integrate(new, levels, colors, T_map_cur, stamp, rgb)
        return self._result(stamp, t0, True, True, "ok", odo.inlier_fraction, odo.residual, **info)

    def _restart(self, why: str, new, levels, colors, stamp: float, rgb: np.ndarray, t0: float) -> TrackResult:
        """A young map (``cfg.restart_within``) that lost the camera starts again on this frame: the map so far,
        its trajectory and keyframes are forgotten, this frame is the new map's origin."""
        self.reset()
        self.restarts += 1
        self._last_stamp = float(stamp)
        return self._start_map(new, levels, colors, stamp, rgb, t0, f"initialised: map restarted ({why})")

    def _start_map(self, new, levels, colors, stamp: float, rgb: np.ndarray, t0: float, status: str) -> TrackResult:
        """This frame is the map's origin: fused at the identity pose, tracking from it."""
        self._T_map_prev = np.eye(4)
        self._state, self._reason = "tracking", ""
        self._last_tracked_stamp = float(stamp)
        kf_ms = self._integrate(new, levels, colors, np.eye(4), stamp, rgb)
        return self._result(stamp, t0, True, True, status, 1.0, 0.0, keyframe_ms=kf_ms)

    # ------------------------------------------------------------------ image-only tracking
    def track_image(self, image: np.ndarray, stamp: float) -> TrackResult:
        """The pose of an image whose depth has not come (a live graph's images between depth maps), from the
        image alone: photometric alignment against the last fused frame (lapnav.fusion.image_tracking), checked
        (reference age, distance from the reference, speed limits, correction of the prediction, overlap,
        conditioning, texture correlation at the estimate). Nothing is fused and the tracker's state does not
        change; ``tracked`` False (status ``not tracked: <why>``) when there is no recent reference or a check
        fails: such an image has no pose until its depth (or a later one) comes. Without a depth velocity (the
        map's start, after a gap) a tracked image's pose starts the odometry of its depth. Safe to call while
        ``process`` runs on another thread."""
        t0 = time.perf_counter()
        cfg = self.cfg
        ref_frame = self._ref_frame
        T_last = np.eye(4) if self._T_map_prev is None else self._T_map_prev.copy()

        def result(tracked, status, T=T_last, **extra):
            return TrackResult(
                float(stamp),
                T,
                tracked,
                False,
                status,
                self.surfels.num_surfels,
                float(extra.pop("overlap", 0.0)),
                float("nan"),
                (time.perf_counter() - t0) * 1e3,
                state=self._state,
                reason="" if tracked else status.split(": ", 1)[-1],
                source="image",
                **extra,
            )

        if ref_frame is None or self._state not in ("tracking", "relocalized"):
            return result(False, f"not tracked: no tracked frame to align the image to (tracker {self._state})")
        s_ref, T_map_ref, pred, levels = ref_frame
        dt_ref = float(stamp) - s_ref
        if not np.isfinite(dt_ref) or dt_ref <= 0:
            return result(False, "not tracked: the image is not newer than the last fused frame")
        if dt_ref > cfg.image_max_age:
            return result(False, f"not tracked: the last fused frame is {dt_ref:.2f} s old (> {cfg.image_max_age} s)")
        image = np.asarray(image)
        grid = tuple(image.shape[:2])
        if grid != (self.height, self.width):
            if grid_factor(self.input_size[::-1], grid[::-1]) is None or image.dtype != np.uint8:
                return result(False, f"not tracked: image of shape {image.shape} is not the camera's")
            image = resize_frame(None, image, (self.width, self.height))[1]
        rgb = np.repeat(image[..., None], 3, 2) if image.ndim == 2 else image
        with self._img_lock:
            ref = self._ref
            if ref is None or ref.stamp != s_ref:
                ref = self._ref = make_reference(
                    s_ref,
                    T_map_ref,
                    pred,
                    levels,
                    self.K,
                    cfg.strides,
                    cfg.check_highpass,
                    self.width,
                    cfg.image_band,
                    cfg.image_coarse_band,
                )
            same = [(t, T) for t, (r, T) in self._image_poses.items() if r == s_ref and t < stamp]
        # the prior: the depth odometry's velocity from the reference, never a velocity from image poses (the
        # photometric fit is weakly constrained along rotation-translation couplings: fed back, its error would
        # drift); without a velocity, the newest image posed against this reference, as it is
        if self._velocity is not None or not same:
            T_prior = T_map_ref @ self._motion_prior(dt_ref, self._max_gap())
        else:
            T_prior = max(same, key=lambda x: x[0])[1]

        def apparent(T_ref_x):  # the image motion a pose implies: translation over the scene's depth + rotation
            t, r = motion_size(T_ref_x)
            return t / ref.median_z + r

        a = apparent(inv_T(T_map_ref) @ T_prior)
        if a > cfg.image_max_motion:  # beyond the fit's basin of convergence: no answer rather than a wrong one
            return result(False, f"not tracked: predicted too far from the last fused frame ({a:.3f} of the depth)")
        cur = image_levels(intensity(rgb), cfg.pyramid_levels, cfg.image_band, cfg.image_coarse_band)
        it = track_image(
            ref,
            cur,
            self.K,
            inv_T(T_prior) @ T_map_ref,
            cfg.image_iterations,
            cfg.huber_k,
            cfg.stop_translation,
            cfg.stop_rotation,
            cfg.check_highpass,
            self.width,
        )
        info = {"gap": dt_ref, "photo_ncc": it.ncc, "condition": it.condition, "overlap": it.overlap}
        if not np.all(np.isfinite(it.T_cur_ref)):
            return result(False, "not tracked: image alignment diverged", **info)
        T_ref_cur = inv_T(it.T_cur_ref)
        T_map_cur = T_map_ref @ T_ref_cur
        trans, rot = motion_size(T_ref_cur)
        a = apparent(T_ref_cur)
        if a > cfg.image_max_motion:
            return result(False, f"not tracked: too far from the last fused frame ({a:.3f} of the depth)", **info)
        lim_t, lim_r = cfg.max_speed * dt_ref, cfg.max_angular_speed * dt_ref
        if trans > lim_t or rot > lim_r:
            why = f"pose jump {trans * 1e3:.1f} mm / {np.degrees(rot):.1f} deg in {dt_ref:.3f} s"
            return result(False, f"not tracked: {why}", **info)
        dtr, _ = motion_size(inv_T(T_prior) @ T_map_cur)
        if dtr > cfg.image_max_correction:  # a refinement of the prediction, not a search: far from it, unsure
            why = f"the fit moved {dtr * 1e3:.1f} mm from the prediction (> {cfg.image_max_correction * 1e3:.1f} mm)"
            return result(False, f"not tracked: {why}", **info)
        if not it.overlap >= cfg.image_min_overlap:
            return result(False, f"not tracked: {100 * it.overlap:.0f}% of the reference in the image", **info)
        if not it.condition >= cfg.min_condition:
            return result(False, f"not tracked: ill-conditioned alignment ({it.condition:.1e})", **info)
        with self._img_lock:
            lim = cfg.image_min_ncc
            if self._image_nccs:
                lim = max(lim, cfg.image_ncc_ratio * float(np.median(self._image_nccs)))
            if not it.ncc >= lim:
                return result(False, f"not tracked: texture inconsistent (NCC {it.ncc:.2f} < {lim:.2f})", **info)
            self._image_nccs.append(it.ncc)
            del self._image_nccs[:-10]
            self._image_poses[float(stamp)] = (s_ref, T_map_cur)
            while len(self._image_poses) > 64:  # bounded: the oldest go first
                self._image_poses.pop(next(iter(self._image_poses)))
        return result(True, "tracked: image only", T_map_cur.copy(), **info)

    # ------------------------------------------------------------------ tracking
    def _max_gap(self) -> float:
        """s: the stamp gap beyond which a frame comes after a "gap": max(max_gap, gap_factor x the median stamp
        gap of the last 10 tracked frames), so that a slow stream (e.g. 1 frame/s) is not one gap after another."""
        med = float(np.median(self._dts)) if self._dts else 0.0
        return max(self.cfg.max_gap, self.cfg.gap_factor * med)

    def _motion_prior(self, dt: float, max_gap: float) -> np.ndarray:
        """The constant-velocity start of the odometry: the last relative motion scaled to the stamp gap ``dt``
        on SE(3) (capped at ``max_gap``); identity without a (recent) velocity."""
        if not self.cfg.constant_velocity or self._velocity is None:
            return np.eye(4)
        T, dt_last = self._velocity
        s = min(dt, max_gap) / dt_last
        if abs(s - 1.0) < 1e-6:
            return T.copy()
        return exp_se3(s * log_se3(T))

    def _track_from(self, levels, T_map_ref: np.ndarray, T_init: np.ndarray, dt: float, info: dict):
        """Odometry against the last good frame's prediction (at ``T_map_ref``) from ``T_init`` and every check;
        (odometry, T_map_cur, why-lost or None); the check figures go into ``info``."""
        cfg = self.cfg
        odo = track(levels, self._prev_pred, self._prev_levels, T_init, cfg, self.kernels.odometry_level)
        info["condition"] = cond = _condition(odo.information, levels)
        if not np.all(np.isfinite(odo.T_prev_cur)):
            return odo, None, "odometry diverged"
        trans, rot = motion_size(odo.T_prev_cur)
        lim_t = min(cfg.max_translation, cfg.max_speed * dt)
        lim_r = min(cfg.max_rotation, cfg.max_angular_speed * dt)
        if odo.inlier_fraction < cfg.min_inlier_fraction:
            return odo, None, f"inlier fraction {odo.inlier_fraction:.2f} < {cfg.min_inlier_fraction:.2f}"
        if odo.residual > cfg.max_residual:
            return odo, None, f"residual {odo.residual * 1e3:.2f} mm > {cfg.max_residual * 1e3:.2f} mm"
        if trans > lim_t or rot > lim_r:
            return (
                odo,
                None,
                (
                    f"pose jump {trans * 1e3:.1f} mm / {np.degrees(rot):.1f} deg in {dt:.3f} s (limits "
                    f"{lim_t * 1e3:.1f} mm / {np.degrees(lim_r):.1f} deg)"
                ),
            )
        if not cond >= cfg.min_condition:
            return odo, None, f"ill-conditioned odometry (eigenvalue ratio {cond:.1e} < {cfg.min_condition:.0e})"
        T_map_cur = T_map_ref @ odo.T_prev_cur
        why = self._check_model(levels, T_map_cur, info)
        return odo, (T_map_cur if why is None else None), why

    def _check_model(self, levels, T_map_cam: np.ndarray, info: dict) -> str | None:
        """Compare the frame with the model rendered at ``T_map_cam``; why it is inconsistent, or None."""
        cfg = self.cfg
        t = time.perf_counter()
        mc = self._model_check(levels, T_map_cam)
        info.update(
            model_overlap=mc.overlap,
            model_agreement=mc.agreement,
            photo_ncc=mc.ncc,
            sharpness=mc.sharpness,
            check_ms=info.get("check_ms", 0.0) + (time.perf_counter() - t) * 1e3,
        )
        if not mc.overlap >= cfg.min_model_overlap:
            return f"the frame sees too little of the model ({100 * mc.overlap:.0f}% of its pixels)"
        if not mc.agreement >= cfg.min_model_agreement:
            return f"depth disagrees with the model ({100 * mc.agreement:.0f}% of the overlap agrees)"
        if self._sharps and mc.sharpness < cfg.min_sharpness_ratio * float(np.median(self._sharps)):
            lim = cfg.min_sharpness_ratio * float(np.median(self._sharps))  # (nan: judged by the NCC below)
            return f"image blurred (texture contrast {mc.sharpness:.2f} of the model's < {lim:.2f})"
        lim = cfg.min_photo_ncc
        if self._nccs:
            lim = max(lim, cfg.photo_ncc_ratio * float(np.median(self._nccs)))
        if not mc.ncc >= lim:
            return f"texture inconsistent with the model (NCC {mc.ncc:.2f} < {lim:.2f})"
        return None

    def _render_model_index(self, T_map_cam: np.ndarray) -> np.ndarray:
        """(H,W) int64 index of the model surfel seen by each pixel at a pose (-1 none); the last render is kept
        so that fusing at the same pose does not render again."""
        key = np.asarray(T_map_cam, np.float64).tobytes()
        if (
            self._render_cache is not None
            and self._render_cache[0] == key
            and self._render_cache[2] == len(self.surfels)
        ):
            return self._render_cache[1]
        cfg, h, w = self.cfg, self.height, self.width
        index = self.kernels.render_index(
            self.surfels, inv_T(T_map_cam), self.K, h, w, cfg.min_depth, cfg.confidence_stable
        )
        self._render_cache = (key, index, len(self.surfels))
        return index

    def _model_check(self, levels, T_map_cam: np.ndarray) -> ModelCheck:
        """Overlap, depth agreement and texture correlation of the frame with the model rendered at a pose, on the
        pixels of every ``check_stride``-th row/column. The texture is compared high-passed (minus its local box
        mean over ~2.5 ``check_highpass`` x image width), at half resolution (the frame's pyramid level 1, the
        model's colours at every 2nd pixel, its local mean by normalised convolution over the splat's holes):
        shading and vignetting vary slowly and correlate at any pose, the tissue's texture only where the
        alignment is right."""
        cfg = self.cfg
        s = cfg.check_stride
        h, w = self.height, self.width
        index = self._render_model_index(T_map_cam)
        lv = levels[0]
        rows, cols = np.arange(0, h, s), np.arange(0, w, s)
        idx = index[::s, ::s]
        valid = lv.valid.cpu().numpy()[::s, ::s]
        n_valid = int(valid.sum())
        # overlap: the model is splatted one surfel per pixel, so a close-up of surfels made from farther away
        # leaves holes between them; a pixel sees the model when its block of ~width/80 px holds a surfel
        b = max(2, int(round(w / 80)))
        hb, wb = -(-h // b), -(-w // b)
        pad = np.zeros((hb * b, wb * b), bool)
        pad[:h, :w] = index >= 0
        block = pad.reshape(hb, b, wb, b).any(axis=(1, 3))
        covered = block[(rows // b)[:, None], (cols // b)[None, :]]
        n_cov = int((valid & covered).sum())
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
        agree = np.abs(zm - zf) <= cfg.check_depth_tolerance * zf
        n_ag = int(agree.sum())
        ncc = float("nan")
        if n_ag >= 16:
            idx2 = index[::2, ::2]
            seen2 = idx2 >= 0
            gm = np.zeros(idx2.shape, np.float32)
            c = f[idx2[seen2], 6:9]
            gm[seen2] = (
                c[:, 0] * np.float32(0.299 / 255)
                + c[:, 1] * np.float32(0.587 / 255)
                + c[:, 2] * np.float32(0.114 / 255)
            )
            k = 2 * max(1, int(round(1.25 * cfg.check_highpass * w))) + 1  # box ~ Gaussian sigma at half res
            wm = cv2.blur(seen2.astype(np.float32), (k, k))
            hm = gm - cv2.blur(gm, (k, k)) / np.maximum(wm, 1e-3)
            gf = levels[1].grad[0].cpu().numpy() if len(levels) > 1 else lv.grad[0].cpu().numpy()[::2, ::2]
            hf = highpass(gf, cfg.check_highpass, w)
            rr, cc = np.nonzero(has)
            rr, cc = rr[agree] * s // 2, cc[agree] * s // 2
            x, y = hm[rr, cc].astype(np.float64), hf[rr, cc].astype(np.float64)
            x -= x.mean()
            y -= y.mean()
            xx, yy = np.einsum("i,i->", x, x), np.einsum("i,i->", y, y)
            den = np.sqrt(xx * yy)
            ncc = float(np.einsum("i,i->", x, y) / den) if den > 0 else 0.0
            sharp = float(np.sqrt(yy / xx)) if xx > 0 else float("nan")
            return ModelCheck(n_cov / n_valid, n_ag / n_has, ncc, sharp)
        return ModelCheck(n_cov / n_valid, n_ag / n_has, ncc)

    def _model_prediction(self, T_map_cam: np.ndarray) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The model's vertex/normal pyramid (camera frame, channel-first) rendered at a pose, without fusing."""
        h, w = self.height, self.width
        index = self._render_model_index(T_map_cam).reshape(-1)
        ok = index >= 0
        a = self.surfels.storage()[0]
        a = a.index_select(0, torch.as_tensor(np.where(ok, index, 0), device=a.device)).cpu().numpy()
        T_cm = inv_T(T_map_cam)
        R, t = T_cm[:3, :3], T_cm[:3, 3]
        vert = np.where(ok[:, None], np.einsum("ij,kj->ik", a[:, :3].astype(np.float64), R) + t, 0.0)
        nrm = np.where(ok[:, None], np.einsum("ij,kj->ik", a[:, 3:6].astype(np.float64), R), 0.0)
        vert, nrm = vert.astype(np.float32), nrm.astype(np.float32)
        vert, nrm = _fill_splat_holes(vert.T.reshape(3, h, w), nrm.T.reshape(3, h, w), passes=2)
        preds = [(torch.from_numpy(vert).to(self.device), torch.from_numpy(nrm).to(self.device))]
        for _ in range(1, self.cfg.pyramid_levels):
            preds.append(self.kernels.downsample(*preds[-1]))
        return preds

    def _verify_relocalized(self, levels, T_reloc: np.ndarray, cluster=()):
        """Refine and verify a relocalized pose: odometry (geometric) against the model rendered there, then the
        full odometry (geometric + photometric) against the cluster's keyframe nearest to it, as if that keyframe
        were the previous frame (its image, the model rendered at its pose), then the model checks at the refined
        pose. (T_map_cur, None, info) when it passes, (None, why, info) otherwise."""
        cfg = self.cfg
        info: dict = {}

        def checked(odo, what):
            if not np.all(np.isfinite(odo.T_prev_cur)):
                return f"{what} diverged"
            if odo.inlier_fraction < cfg.min_inlier_fraction:
                return f"{what}: inlier fraction {odo.inlier_fraction:.2f} < {cfg.min_inlier_fraction:.2f}"
            if odo.residual > cfg.max_residual:
                return f"{what}: residual {odo.residual * 1e3:.2f} mm > {cfg.max_residual * 1e3:.2f} mm"
            info["condition"] = cond = _condition(odo.information, levels)
            if not cond >= cfg.min_condition:
                return f"{what}: ill-conditioned (eigenvalue ratio {cond:.1e})"
            info["inlier_fraction"] = odo.inlier_fraction
            return None

        self._reactivate(levels, T_reloc, require_alignment=False)  # the region may have left the window
        pred = self._model_prediction(T_reloc)
        odo = track(levels, pred, levels, np.eye(4), replace(cfg, w_photo=0.0), self.kernels.odometry_level)
        why = checked(odo, "ICP from the relocalized pose")
        if why is not None:
            return None, why, info
        T = T_reloc @ odo.T_prev_cur
        db = self.reloc_db
        if cluster and db is not None and len(db.gray) == len(db):
            j = min((int(i) for i in cluster), key=lambda i: np.linalg.norm(db.poses[i][:3, 3] - T[:3, 3]))
            T_kf = db.poses[j]
            pred = self._model_prediction(T_kf)
            z = pred[0][0][2]
            d_kf = torch.where(z > 0, z, torch.full_like(z, float("nan")))
            kf_levels = self.pyr.build(d_kf, intensity(db.gray[j]))
            odo = track(levels, pred, kf_levels, inv_T(T_kf) @ T, cfg, self.kernels.odometry_level)
            why = checked(odo, f"odometry against keyframe {j}")
            if why is not None:
                return None, why, info
            T = T_kf @ odo.T_prev_cur
        trans, _ = motion_size(inv_T(T_reloc) @ T)
        if trans > cfg.reloc_max_correction:
            return None, f"odometry moved the relocalized pose by {trans * 1e3:.1f} mm", info
        why = self._check_model(levels, T, info)
        return (T if why is None else None), why, info

    def _resume(self, levels, T_map_cam: np.ndarray, stamp: float) -> None:
        """Continue tracking from a verified relocalized pose: the model's view there becomes the reference. After
        a short loss (the last tracked frame at most a gap away) the motion from that frame to this pose is the new
        velocity, so that tracking with large steps (a live graph dropping frames) does not restart from rest."""
        dt = float(stamp) - self._last_tracked_stamp
        T_prev = self._T_map_prev
        self._velocity = (
            (inv_T(T_prev) @ np.asarray(T_map_cam, dtype=float), dt)
            if T_prev is not None and 0.0 < dt <= self._max_gap()
            else None
        )
        self._T_map_prev = np.array(T_map_cam, dtype=float)
        self._prev_pred = self._model_prediction(T_map_cam)
        self._prev_levels = levels
        self._last_tracked_stamp = float(stamp)
        self._gap_frames = self._lost_frames = 0
        self._state, self._reason = "relocalized", ""
        self._trajectory.append((float(stamp), self._T_map_prev.copy()))
        self._ref_frame = (float(stamp), self._T_map_prev.copy(), self._prev_pred, levels)

    def _integrate(self, new, levels, colors, T_map_cam: np.ndarray, stamp: float, rgb: np.ndarray) -> float:
        """Associate + fuse the frame at pose T_map_cam, prune, and keep the model's view for the next frame;
        offers the frame to the relocalization database (returns the ms that took, 0 when not added)."""
        cfg = self.cfg
        self._frame += 1
        self._reactivate(levels, T_map_cam)
        vert, nrm = self.kernels.integrate(
            self.surfels,
            new,
            colors,
            T_map_cam,
            self.K,
            self._frame,
            cfg,
            lambda: self._render_model_index(T_map_cam),  # the check's render when at this pose
        )
        if self._frame % cfg.prune_period == 0:
            self.kernels.prune(self.surfels, self._frame, cfg)
        preds = [(vert, nrm)]
        for _ in range(1, cfg.pyramid_levels):
            preds.append(self.kernels.downsample(*preds[-1]))
        self._prev_pred = preds
        self._prev_levels = levels
        self._ref_frame = (float(stamp), np.array(T_map_cam, dtype=float), preds, levels)  # one assignment
        self._render_cache = None
        self._trajectory.append((float(stamp), T_map_cam.copy()))
        self.keyframes.offer(stamp, T_map_cam, lambda: self._keyframe_image(rgb))
        if self.reloc_db is not None and self.reloc_db.wants(T_map_cam):
            t = time.perf_counter()
            self.reloc_db.offer(T_map_cam, rgb, vert.cpu().numpy())
            return (time.perf_counter() - t) * 1e3
        return 0.0

    def load_map(self, m: MapData) -> None:
        """Continue a saved map (lapnav.mapdir; a restarted fusion_node): its surfels become the model, its keyframes
        the map's keyframes and the relocalization database (the model rendered at each keyframe pose gives their
        3D points). Until a frame is relocalized in it and verified (``relocalize``), every frame is lost with that
        reason; no new map starts over it. ValueError when the map's camera is not this camera (at its size or,
        for a map that recorded only its grid, the working grid)."""
        cam = m.camera
        own = (cam.width, cam.height) == self.input_size[::-1] and np.allclose(cam.K, self.input_camera.K, rtol=1e-6)
        legacy = m.legacy_camera and (cam.width, cam.height) == (self.width, self.height)
        if not (own or (legacy and np.allclose(cam.K, self.K, rtol=1e-6))):
            raise ValueError(
                f"the map's camera ({cam.width}x{cam.height}, fx {cam.fx:.1f}) is not this camera "
                f"({self.input_size[1]}x{self.input_size[0]}, fx {self.input_camera.fx:.1f})"
            )
        if self.reloc_db is None or not m.keyframes:
            raise ValueError("continuing a saved map needs its keyframes and relocalize: true")
        self.reset()
        n = len(m.positions)
        dev = self.device
        attrs = torch.zeros((11, n), dtype=torch.float32, device=dev)
        attrs[0:3] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.positions, np.float32).T), device=dev)
        attrs[3:6] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.normals, np.float32).T), device=dev)
        attrs[6:9] = torch.as_tensor(np.ascontiguousarray(np.asarray(m.colors, np.float32).T), device=dev)
        attrs[9] = torch.as_tensor(np.ascontiguousarray(m.radius, np.float32), device=dev)
        attrs[10] = torch.as_tensor(np.ascontiguousarray(m.confidence, np.float32), device=dev)
        ts = np.maximum(np.rint(np.asarray(m.timestamp, np.float64)), 0).astype(np.int64)
        frames = torch.as_tensor(np.stack([ts, ts]), device=dev)
        if n:
            self.surfels.append(attrs, frames)
        self._frame = int(ts.max()) + 1 if n else 0
        self.keyframes.restore(m.keyframes)
        for kf in m.keyframes:
            img = kf.image if kf.image.ndim == 3 else np.repeat(kf.image[..., None], 3, 2)
            img = resize_frame(None, img, (self.width, self.height))[1]
            vert = self._model_prediction(kf.T_map_cam)[0][0].cpu().numpy()
            self.reloc_db.offer(kf.T_map_cam, img, vert)
        self.reloc_db.flush()
        self._render_cache = None
        self._continuing = self._loaded = True
        self._find_why = "continuing a saved map"
        self._state, self._reason = "lost", "continuing a saved map: not yet relocalized in it"

    def rewind(self, why: str) -> None:
        """The stamps went back (a replay started again, a restarted clock; as tf2 clears its buffer): forget what
        depends on time (last stamps, velocity, frame rate, the image tracker's reference) and find the camera in
        the map again by relocalization before tracking goes on. The map and its keyframes are kept; without
        relocalization (or before any map) the tracker starts afresh."""
        self._last_stamp = None
        self._velocity = None
        self._dts, self._nccs, self._sharps = [], [], []
        with self._img_lock:
            self._ref_frame, self._ref = None, None
            self._image_nccs, self._image_poses = [], {}
        has_map = self.initialised or self._continuing  # a map being continued has no pose yet, but a map
        if self.reloc_db is None or not has_map or len(self.reloc_db) == 0:
            self.reset()
            return
        self._continuing = True
        self._find_why = why
        self._state, self._reason = "lost", f"{why}: not yet relocalized in the map"

    def _find_in_loaded_map(self, levels, rgb: np.ndarray, stamp: float, t0: float, detail: float) -> TrackResult:
        """A frame of a continued map before the camera was found in it: relocalized against its keyframes and
        verified against its model (as after a gap), else lost."""
        info: dict = {"gap": float("nan")}
        reloc = self.reloc_db.localize(rgb)
        info["relocalization"], info["reloc_ms"] = reloc.message, reloc.ms
        why = f"{self._find_why}: not relocalized in the map ({reloc.message})"
        if reloc.success:
            T_v, why_v, info_v = self._verify_relocalized(levels, reloc.T_map_cam, reloc.cluster)
            if why_v is None:
                self._continuing = False
                self._T_map_prev, self._last_tracked_stamp = None, float(stamp)  # no velocity across a restart
                self._resume(levels, T_v, stamp)
                self._detail.accept(detail)
                inl = info_v.pop("inlier_fraction", 0.0)
                info.update(info_v)
                return self._result(
                    stamp, t0, True, False, f"relocalized: in the saved map ({reloc.message})", inl, **info
                )
            why = f"continuing a saved map: relocalized pose failed verification: {why_v}"
        self._lose(why)
        return self._result(stamp, t0, False, False, f"lost: {why}", reason=why, **info)

    def _keyframe_image(self, rgb: np.ndarray) -> np.ndarray:
        """A new keyframe's image (RGB): the frame as ``process`` received it (else the fused grid's ``rgb``),
        decimated to ``cfg.keyframe_width`` (lapnav.working_resolution) when it is at least twice as wide."""
        src = np.asarray(self._received_image)
        if (
            src.dtype != np.uint8
            or src.ndim not in (2, 3)
            or grid_factor(self.input_size[::-1], src.shape[1::-1]) is None
        ):
            src = rgb
        size = working_size(self.input_size[1], self.input_size[0], self.cfg.keyframe_width)
        if size[0] > src.shape[1]:  # the frames came decimated already (rectify_node publish_width): as they came
            size = (src.shape[1], src.shape[0])
        img = rgb if (rgb.shape[1], rgb.shape[0]) == size else resize_frame(None, src, size)[1]
        return np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img[..., :3]

    def _reactivate(self, levels, T_map_cam: np.ndarray, require_alignment: bool = True) -> int:
        """The revisit (loop-closure) check of the active window: render the INACTIVE surfels near the frame's
        view (the archive batches whose box meets the frame's points in the map frame) at ``T_map_cam``; on the
        pixels where the active model shows nothing but an inactive surfel is seen, compare it with the frame
        (depth within gamma_depth, normal within gamma_theta). When at least ``reactivate_agreement`` of them
        agree (``require_alignment``; a relocalized pose is verified otherwise), the agreeing ones are moved back
        to the working set, so that the frame fuses into them instead of duplicating the surface, and the cached
        render at this pose is patched with them (no re-render). Cost: the archived surfels near the view, not
        the map. Returns how many were re-activated."""
        cfg, s = self.cfg, self.surfels
        if cfg.active_window <= 0 or s.active_start == 0:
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
        h, w = self.height, self.width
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
            h,
            w,
            cfg.min_depth,
            cfg.max_depth,
        )
        active = self._render_model_index(T)
        pix, agree = integrate_numba.revisit_candidates(
            f,
            arch.reshape(-1),
            active.reshape(-1),
            valid,
            vtx,
            lv.normal.cpu().numpy(),
            T_cm[:3, :3].copy(),
            T_cm[:3, 3].copy(),
            cfg.gamma_depth,
            float(np.cos(cfg.gamma_theta)),
        )
        n_cand, n_ag = len(pix), int(agree.sum())
        if n_ag == 0 or (require_alignment and (n_cand < 16 or n_ag < cfg.reactivate_agreement * n_cand)):
            return 0
        pix = pix[agree]
        j = arch.reshape(-1)[pix]
        new_idx = s.reactivate(j if local is rows else rows[j], self._frame).cpu().numpy()
        index = active.copy()
        index.reshape(-1)[pix] = new_idx
        self._render_cache = (T.tobytes(), index, len(s))
        self._reactivated += n_ag
        return n_ag

    # ------------------------------------------------------------------ export
    def surfel_arrays(self, min_confidence: float | None = None) -> dict[str, np.ndarray]:
        """Surfels as NumPy arrays (map frame): positions, normals (float32), colors (uint8 RGB), radius,
        confidence, timestamp (float32: index of the frame of the last update, counted from initialisation)."""
        s = self.surfels
        keep = s.live_mask() if min_confidence is None else s.live_mask() & (s.confidence >= float(min_confidence))

        def np_(t, dt):
            return t[keep].cpu().numpy().astype(dt)

        def rows(t):
            return t[:, keep].T.cpu().numpy()

        return {
            "positions": rows(s.positions).astype(np.float32),
            "normals": rows(s.normals).astype(np.float32),
            "colors": rows(s.colors.round().clamp(0, 255)).astype(np.uint8),
            "radius": np_(s.radius, np.float32),
            "confidence": np_(s.confidence, np.float32),
            "timestamp": np_(s.timestamp, np.float32),
        }

    def to_map_data(self, camera: StereoCamera | None = None) -> MapData:
        """Stable surfels (confidence >= confidence_stable) + keyframes, ready for lapnav.mapdir.write_map. The map
        records ``camera`` (the input camera_info the frames came from: size, K, D, R, P; default the rectified
        camera given to ``set_camera``) and, apart from it, the grid it was fused at (``self.camera``); keyframe
        images are at ``cfg.keyframe_width`` (an integer decimation of the camera's size)."""
        a = self.surfel_arrays(self.cfg.confidence_stable)
        camera = self.input_camera if camera is None else camera
        if (camera.width, camera.height) != self.input_size[::-1]:
            raise ValueError(
                f"to_map_data: camera {camera.width}x{camera.height} is not the fused camera's "
                f"{self.input_size[1]}x{self.input_size[0]}"
            )
        return MapData(
            camera=camera,
            grid=self.camera,
            positions=a["positions"],
            normals=a["normals"],
            colors=a["colors"],
            radius=a["radius"],
            confidence=a["confidence"],
            timestamp=a["timestamp"],
            keyframes=list(self.keyframes.keyframes),
            T_world_map=None,
            meta={
                "fusion": {
                    "frames": self._frame,
                    "tracked_frames": len(self._trajectory),
                    "config": config_to_dict(self.cfg),
                }
            },
        )


def _condition(H: np.ndarray | None, levels) -> float:
    """Smallest / largest eigenvalue of the 6x6 odometry system with the rotation block scaled by the frame's
    median depth (so both blocks are in metres); nan without a system."""
    if H is None:
        return float("nan")
    z = levels[-1].vertex[2][levels[-1].valid]
    return depth_scaled_condition(H, float(z.median()) if z.numel() else 0.05)


def _fill_splat_holes(vert: np.ndarray, nrm: np.ndarray, passes: int = 2) -> tuple[np.ndarray, np.ndarray]:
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
