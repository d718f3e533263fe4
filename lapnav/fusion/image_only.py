"""Posing an image whose depth has not come yet, from the image alone (``Fusion.track_image``).

Photometric alignment (lapnav.fusion.image_tracking) against the last fused frame (the reference), checked:
reference age, distance from the reference, speed limits, correction of the prediction, overlap, conditioning,
texture correlation at the estimate. Nothing is fused. Runs on another thread than ``Fusion.process`` in a live
node: its own state sits behind one lock, and the reference is replaced in one assignment.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..frames import as_rgb
from ..geometry import inv_T
from ..working_resolution import grid_factor, resize_frame
from .frame import mask_on_grid
from .image_tracking import image_levels, make_reference, track_image
from .motion_prior import motion_prior
from .odometry import apparent_motion, motion_size
from .pyramid import intensity
from .result import Check, State, Status, TrackMetrics, TrackResult

MAX_POSES = 64  # image poses kept for their depth frames (bounded: the oldest go first)


class _NotTracked(Exception):
    def __init__(self, why: str, info: dict | None = None):
        super().__init__(why)
        self.why, self.info = why, info or {}


class ImageTracker:
    def __init__(self, cfg, K: np.ndarray, width: int, height: int, input_size: tuple[int, int]):
        self.cfg, self.K, self.width, self.height = cfg, K, int(width), int(height)
        self.input_size = input_size  # (H, W) of the camera: images at an integer decimation of it are accepted
        self._lock = threading.Lock()
        self.clear()

    def clear(self) -> None:
        """Forget the reference and the image poses (a new map, stamps that went back)."""
        with self._lock:
            self._frame = None  # (stamp, T_map_cam, prediction, levels) of the last fused frame
            self._ref = None  # ... its image_tracking.Reference (built on first use)
            self._nccs: list[float] = []  # texture correlation of the last image-tracked frames
            self._poses: dict = {}  # stamp -> (reference stamp, T_map_cam) of the recent image-tracked frames

    def set_reference(self, stamp: float, T_map_cam: np.ndarray, prediction, levels) -> None:
        """The last fused (or relocalized) frame: what the next images are aligned to (one assignment)."""
        self._frame = (float(stamp), np.array(T_map_cam, dtype=float), prediction, levels)

    def pop_pose(self, stamp: float):
        """(reference stamp, T_map_cam) of the image of ``stamp`` if it was posed from the image alone, else None."""
        with self._lock:
            return self._poses.pop(float(stamp), None)

    def track(self, image, stamp: float, tracker, max_gap: float, num_surfels: int, mask=None) -> TrackResult:
        """The pose of ``image`` (status ``tracked`` or ``not tracked`` with the reason); ``tracker`` is the depth
        tracker's TrackerState (read only: its state, last pose and velocity); ``mask``: the image's pixels to
        ignore (instruments; lapnav.fusion.frame.mask_on_grid)."""
        t0 = time.perf_counter()
        state = tracker.state
        T_last = np.eye(4) if tracker.T_map_prev is None else tracker.T_map_prev.copy()
        try:
            T, info = self._track(image, float(stamp), tracker, state, max_gap, mask)
            status, reason = Status.IMAGE_TRACKED, ""
        except _NotTracked as e:
            T, info, status, reason = T_last, e.info, Status.NOT_TRACKED, e.why
        check = Check.IMAGE_ALIGNMENT if status is Status.NOT_TRACKED else None
        metrics = TrackMetrics(
            inlier_fraction=float(info.pop("overlap", 0.0)), ms=(time.perf_counter() - t0) * 1e3, **info
        )
        return TrackResult(
            float(stamp), T, status, state, reason, check, int(num_surfels), source="image", metrics=metrics
        )

    def _track(self, image, stamp: float, tracker, state: State, max_gap: float, mask=None):
        cfg = self.cfg
        ic = cfg.image_tracking
        ref_frame = self._frame
        if ref_frame is None or state not in (State.TRACKING, State.RELOCALIZED):
            raise _NotTracked(f"no tracked frame to align the image to (tracker {state})")
        s_ref, T_map_ref, pred, levels = ref_frame
        dt_ref = stamp - s_ref
        if not np.isfinite(dt_ref) or dt_ref <= 0:
            raise _NotTracked("the image is not newer than the last fused frame")
        if dt_ref > ic.image_max_age:
            raise _NotTracked(f"the last fused frame is {dt_ref:.2f} s old (> {ic.image_max_age} s)")
        rgb = self._rgb(image)
        with self._lock:
            ref = self._ref
            if ref is None or ref.stamp != s_ref:
                ref = self._ref = make_reference(
                    s_ref,
                    T_map_ref,
                    pred,
                    levels,
                    self.K,
                    cfg.odometry.strides,
                    cfg.checks.check_highpass,
                    self.width,
                    ic.image_band,
                    ic.image_coarse_band,
                )
            same = [(t, T) for t, (r, T) in self._poses.items() if r == s_ref and t < stamp]
        # the prior: the depth odometry's velocity from the reference, never a velocity from image poses (the
        # photometric fit is weakly constrained along rotation-translation couplings: fed back, its error would
        # drift); without a velocity, the newest image posed against this reference, as it is
        velocity = tracker.velocity
        if velocity is not None or not same:
            T_prior = T_map_ref @ motion_prior(velocity, dt_ref, max_gap, cfg.odometry.constant_velocity)
        else:
            T_prior = max(same, key=lambda x: x[0])[1]
        a = apparent_motion(inv_T(T_map_ref) @ T_prior, ref.median_z)
        if a > ic.image_max_motion:  # beyond the fit's basin of convergence: no answer rather than a wrong one
            raise _NotTracked(f"predicted too far from the last fused frame ({a:.3f} of the depth)")
        cur = self._levels(rgb, mask)
        it = track_image(
            ref,
            cur,
            self.K,
            inv_T(T_prior) @ T_map_ref,
            ic.image_iterations,
            cfg.odometry.huber_k,
            cfg.odometry.stop_translation,
            cfg.odometry.stop_rotation,
            cfg.checks.check_highpass,
            self.width,
        )
        info = {"gap": dt_ref, "photo_ncc": it.ncc, "condition": it.condition, "overlap": it.overlap}
        if not np.all(np.isfinite(it.T_cur_ref)):
            raise _NotTracked("image alignment diverged", info)
        T_ref_cur = inv_T(it.T_cur_ref)
        T_map_cur = T_map_ref @ T_ref_cur
        self._check(it, T_ref_cur, T_prior, T_map_cur, dt_ref, ref.median_z, info)
        self._accept(it.ncc, stamp, s_ref, T_map_cur, info)
        return T_map_cur.copy(), info

    def _levels(self, rgb: np.ndarray, mask) -> list[np.ndarray]:
        """The new image's levels (image_tracking.image_levels), its masked pixels NaN: no term samples them."""
        ic = self.cfg.image_tracking
        gray = intensity(rgb)
        try:
            m = mask_on_grid(mask, (self.width, self.height))
        except ValueError as e:
            raise _NotTracked(str(e)) from None
        if m is not None:
            gray[m] = np.nan
        return image_levels(gray, self.cfg.odometry.pyramid_levels, ic.image_band, ic.image_coarse_band)

    def _accept(self, ncc: float, stamp: float, s_ref: float, T_map_cur: np.ndarray, info: dict) -> None:
        """The texture check against the recent image poses' correlation; the pose kept for its depth frame."""
        ic = self.cfg.image_tracking
        with self._lock:
            lim = ic.image_min_ncc
            if self._nccs:
                lim = max(lim, ic.image_ncc_ratio * float(np.median(self._nccs)))
            if not ncc >= lim:
                raise _NotTracked(f"texture inconsistent (NCC {ncc:.2f} < {lim:.2f})", info)
            self._nccs.append(ncc)
            del self._nccs[:-10]
            self._poses[stamp] = (s_ref, T_map_cur)
            while len(self._poses) > MAX_POSES:
                self._poses.pop(next(iter(self._poses)))

    def _rgb(self, image) -> np.ndarray:
        image = np.asarray(image)
        grid = tuple(image.shape[:2])
        if grid != (self.height, self.width):
            if grid_factor(self.input_size[::-1], grid[::-1]) is None or image.dtype != np.uint8:
                raise _NotTracked(f"image of shape {image.shape} is not the camera's")
            image = resize_frame(None, image, (self.width, self.height))[1]
        return as_rgb(image)

    def _check(self, it, T_ref_cur, T_prior, T_map_cur, dt_ref: float, median_z: float, info: dict) -> None:
        """The checks of an image pose (raises _NotTracked with the reason)."""
        cfg = self.cfg
        ic = cfg.image_tracking
        trans, rot = motion_size(T_ref_cur)
        a = apparent_motion(T_ref_cur, median_z)
        if a > ic.image_max_motion:
            raise _NotTracked(f"too far from the last fused frame ({a:.3f} of the depth)", info)
        lim_t, lim_r = cfg.checks.max_speed * dt_ref, cfg.checks.max_angular_speed * dt_ref
        if trans > lim_t or rot > lim_r:
            raise _NotTracked(f"pose jump {trans * 1e3:.1f} mm / {np.degrees(rot):.1f} deg in {dt_ref:.3f} s", info)
        dtr, _ = motion_size(inv_T(T_prior) @ T_map_cur)
        if dtr > ic.image_max_correction:  # a refinement of the prediction, not a search: far from it, unsure
            why = f"the fit moved {dtr * 1e3:.1f} mm from the prediction (> {ic.image_max_correction * 1e3:.1f} mm)"
            raise _NotTracked(why, info)
        if not it.overlap >= ic.image_min_overlap:
            raise _NotTracked(f"{100 * it.overlap:.0f}% of the reference in the image", info)
        if not it.condition >= cfg.checks.min_condition:
            raise _NotTracked(f"ill-conditioned alignment ({it.condition:.1e})", info)
