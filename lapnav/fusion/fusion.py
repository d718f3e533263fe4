"""The fusion pipeline: per frame, odometry against the surfel model, then association and fusion.

``Fusion.process(depth, image, stamp)`` returns a ``TrackResult`` (lapnav.fusion.result); the map frame is the
first tracked left camera pose (T_map_cam of the first frame = I). A frame's ``Status`` is

* ``skipped``     : unusable input (wrong size, stamp not after the previous one, too little valid depth);
                    nothing changes;
* ``initialised`` : first usable frame (after construction, reset() or set_camera()): all valid pixels become
                    surfels; ``restarted``: the same, when a young map lost the camera and starts again;
* ``lost``        : odometry failed its checks; the map is not touched, no pose is reported as tracked;
* ``relocalized`` : the pose comes from relocalization against the keyframes of the map built so far, verified
                    by odometry against the model from that pose; reported as tracked, not fused (the next frames
                    are tracked from it and fused);
* ``ok``          : tracked and fused.

``TrackResult.state`` is the tracker's ``State`` after the frame: ``initialising`` (no map yet), ``tracking``,
``relocalized`` (this frame), ``lost`` (``reason`` says why). A frame is ``lost`` when the odometry diverged, has
too few correspondences or too large a residual, jumped further than the speed limits allow for the stamp gap, or
is inconsistent with the model rendered at the estimate (lapnav.fusion.model_check: the share of the frame that
sees the model, the share of it that agrees in depth, the normalised cross-correlation of the frame's intensity
with the model's colour) or ill-conditioned. After a gap (a stamp gap > ``max_gap`` or any lost / depth-less frame
since the last tracked one) the odometry's pose is only accepted when relocalization confirms it; while lost,
relocalization runs every ``reloc_period`` frames and tracking resumes from its (verified) pose. The
constant-velocity motion prior (lapnav.fusion.motion_prior) is the last relative motion scaled to the stamp gap on
SE(3). Images whose depth has not come are posed from the image alone (``track_image``, lapnav.fusion.image_only).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from ..camera import StereoCamera
from ..config import config_to_dict
from ..frames import as_rgb
from ..geometry import inv_T
from ..mapdir import MapData
from ..torch_threads import torch_threads
from ..working_resolution import resize_frame, working_camera
from .config import FusionConfig
from .deformation import DeformationGraph
from .frame import Frame, FrameBuilder
from .image_only import ImageTracker
from .image_quality import DetailMonitor
from .kernels import pick_kernels
from .keyframes import KeyframeSelector, mask_at
from .map_upkeep import fuse_frame, keyframe_image, restore_surfels, surfel_arrays
from .model_check import ModelView, condition, odometry_failure
from .motion_prior import max_gap, motion_prior
from .odometry import apparent_motion, median_depth, motion_size, track
from .pyramid import PyramidBuilder
from .relocalization import KeyframeDatabase
from .result import Check, State, Status, TrackMetrics, TrackResult
from .segments import Segment, join_surfels, move_map
from .state import TrackerState
from .stillness import PoseHold
from .surfel_init import confidence_map
from .surfel_map import SurfelMap

__all__ = ["Check", "Frame", "Fusion", "State", "Status", "TrackMetrics", "TrackResult"]


class Fusion:
    def __init__(self, cfg: FusionConfig, camera: StereoCamera):
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        # the per-pixel / per-surfel work: numba loops on CPU (cfg.compiled), torch ops otherwise; chosen once here
        self.kernels = pick_kernels(bool(cfg.compiled), self.device)
        self.surfels = SurfelMap(self.device)
        self.keyframes = self._keyframe_selector()
        self.reloc_db: KeyframeDatabase | None = None
        self.restarts = 0  # young maps restarted (cfg.checks.restart_within)
        self._detail = DetailMonitor(cfg.checks.min_detail_ratio, rebase_after=cfg.checks.detail_rebase_after)
        self._received_image = None  # the last frame as process received it (a new keyframe's source)
        # deforming tissue (cfg.deform): the map stays in its rest shape, the graph says where the tissue is now
        self.deformation = DeformationGraph(cfg.deformation) if cfg.deform else None
        # the reported poses of a still camera (lapnav.fusion.stillness); track_image reports from another thread
        self.hold, self._hold_lock = PoseHold(cfg.stillness), threading.Lock()
        self.set_camera(camera)

    # ------------------------------------------------------------------ state
    def set_camera(self, camera: StereoCamera) -> None:
        """Use a new (rectified) camera; the map is re-initialised (the next usable frame starts a new map).
        Frames of a camera at least twice ``working_width`` wide are fused decimated (``self.camera`` is the working
        camera; ``process`` accepts frames of either size)."""
        cfg = self.cfg
        self.input_size = (int(camera.height), int(camera.width))
        self.input_camera = camera  # what maps record as their camera (to_map_data); self.camera is the grid's
        camera = working_camera(camera, cfg.working_width)
        self.camera = camera
        self.width, self.height = int(camera.width), int(camera.height)
        self.K = np.asarray(camera.K, dtype=float)
        sf, size = cfg.surfels, (self.width, self.height)
        levels, jump, smooth = cfg.odometry.pyramid_levels, sf.max_depth_jump, sf.normal_smoothing
        self.pyr = PyramidBuilder(self.K, *size, levels, jump, self.device, smooth, self.kernels.normal_map)
        self._conf0 = confidence_map(self.pyr.K[0], self.height, self.width, sf.confidence_sigma)
        self.frames = FrameBuilder(cfg, self.kernels, self.pyr, self._conf0, *size, self.input_size, self.device)
        self.model = ModelView(cfg, self.surfels, self.kernels, self.K, *size, self.pyr, self.device)
        self.images = ImageTracker(cfg, self.K, *size, self.input_size)
        descriptor = self.reloc_db._descriptor if self.reloc_db is not None else None  # keep a loaded network
        if self.reloc_db is not None:
            self.reloc_db.close()
        self._close_segments()
        self.reloc_db = self._new_reloc_db(descriptor)
        self.reset()

    def _keyframe_selector(self) -> KeyframeSelector:
        k = self.cfg.keyframes
        return KeyframeSelector(
            k.keyframe_translation,
            k.keyframe_rotation,
            k.max_keyframes,
            k.keyframe_revisit_after,
            k.keyframe_revisit_scale,
        )

    def _new_reloc_db(self, descriptor=None) -> KeyframeDatabase | None:
        r = self.cfg.relocalization
        if not r.relocalize:
            return None
        kf = (r.reloc_keyframe_translation, r.reloc_keyframe_rotation, r.reloc_max_keyframes)
        bg = r.reloc_keyframes_background
        return KeyframeDatabase(self.K, self.width, self.height, *kf, descriptor=descriptor, background=bg)

    def _close_segments(self) -> None:
        for seg in getattr(self, "segments", {}).values():
            if seg.reloc_db is not None:
                seg.reloc_db.close()
        self.segments: dict[int, Segment] = {}  # the segments tracking has left (unmerged), by index

    def reset(self) -> None:
        """Forget the map, trajectory and keyframes, and every map segment; the next usable frame re-initialises
        (segment 0)."""
        self._close_segments()
        self.segment = 0  # the segment tracked in (lapnav.fusion.segments)
        self.segment_verified = True  # its start was verified (segment 0: always)
        self.segments_started = 0  # new segments started since the reset
        self.segments_merged = 0  # ... and merged into an older one
        self.segment_links: dict[int, tuple[int, np.ndarray]] = {}  # merged k -> (segment, T_segment_k)
        self._next_segment = 1
        self._segment_tracked = 0  # frames tracked by odometry in the current segment since its start
        self._segment_start = float("nan")
        with self._hold_lock:
            self.hold.reset()
        self._hold_segment = 0
        self._reset_map()

    def _reset_map(self) -> None:
        """Forget the current segment's map, trajectory and keyframes (the other segments are kept)."""
        self.surfels.clear()
        self.keyframes.reset()
        self._trajectory: list[tuple[float, np.ndarray]] = []
        self._frame = 0  # updates of the map (a surfel's timestamp counts them)
        self.t = TrackerState()
        self._detail.reset()
        self.model.invalidate()
        self.images.clear()
        if self.reloc_db is not None:
            self.reloc_db.reset()
        if self.deformation is not None:
            self.deformation.reset()

    @property
    def last_stamp(self) -> float | None:
        """Stamp (s) of the last frame processed since the map started (None before the first)."""
        return self.t.last_stamp

    @property
    def initialised(self) -> bool:
        return self.t.initialised

    @property
    def state(self) -> State:
        """The tracker's state: initialising | tracking | relocalized | lost."""
        return self.t.state

    @property
    def trajectory(self) -> list[tuple[float, np.ndarray]]:
        """(stamp, T_map_cam) of every tracked (or initialising) frame, in order."""
        return [(s, T.copy()) for s, T in self._trajectory]

    @property
    def num_surfels(self) -> int:
        """Live surfels, active and inactive."""
        return self.surfels.num_surfels

    @property
    def radial_confidence(self) -> torch.Tensor:
        """(H,W) the radial weight of a new surfel at each pixel of the working grid (paper Eq. 11)."""
        return self._conf0

    @property
    def reference(self):
        """(prediction, levels): the model's vertex/normal pyramid at the last tracked pose and that frame's own
        pyramid, the next frame's odometry reference (None, None before a map)."""
        return self.t.prediction, self.t.levels

    # ------------------------------------------------------------------ per frame
    def process(self, depth: np.ndarray, image: np.ndarray, stamp: float, confidence=None, mask=None) -> TrackResult:
        return self._reported(self._process(depth, image, stamp, confidence, mask))

    def _reported(self, res: TrackResult) -> TrackResult:
        """The result as reported: a still camera's pose held (lapnav.fusion.stillness; the tracker, the map and
        its keyframes keep the estimate). A relocalization, a new map or segment, a merge or a lost frame starts
        the hold's window again. Serialised: track_image reports from another thread than process."""
        if res.status is Status.SKIPPED or res.status is Status.NOT_TRACKED:
            return res
        with self._hold_lock:
            return self._hold_result(res)

    def _hold_result(self, res: TrackResult) -> TrackResult:
        starts = (Status.INITIALISED, Status.RESTARTED, Status.NEW_SEGMENT, Status.RELOCALIZED, Status.LOST)
        if res.status in starts or res.merged is not None or res.segment != self._hold_segment:
            self.hold.reset()
            self._hold_segment = res.segment
        if not res.tracked:
            return res
        T = self.hold.report(res.stamp, res.T_map_cam)
        if T is not res.T_map_cam and not np.array_equal(T, res.T_map_cam):
            res.hold_offset = float(np.linalg.norm(T[:3, 3] - res.T_map_cam[:3, 3]))
            res.held, res.T_map_cam = True, T
        return res

    def _process(self, depth, image, stamp, confidence=None, mask=None) -> TrackResult:
        """Track and fuse one frame: depth (H,W) float32 metres (NaN = invalid), image (H,W,3) uint8 RGB (or
        (H,W) mono) rectified left, at the camera's size or an integer decimation of it
        (lapnav.working_resolution.grid_factor), stamp seconds (strictly increasing). ``confidence`` (optional,
        (H,W) float in [0, 1], e.g. ``DepthResult.confidence`` / /stereo/confidence): a new surfel's confidence
        is the radial weight times it (paper Eq. 11 x the depth stage's confidence), and every measurement is
        weighted by it when fused, so a surfel from a low-confidence pixel needs more (or more confident) later
        observations to become stable (exported, preferred by the model prediction). ``mask`` (optional, (H,W)
        bool or mono8, nonzero = instrument / overlay, e.g. /stereo/instrument_mask): those pixels are ignored by
        every term (ICP, photometric, the model checks, new keyframes' features) and never fused; the tissue
        behind them stays in the map."""
        t0 = time.perf_counter()
        self.model.begin_frame()
        if self.deformation is not None:
            self.deformation.begin_frame()
        self._received_image = image  # a new keyframe's source (keyframe_width), before any decimation here
        try:
            depth, image, conf, mask = self.frames.on_grid(depth, image, confidence, mask)
        except ValueError as e:
            return self._result(stamp, t0, Status.SKIPPED, str(e), check=Check.INPUT)
        why = self._stamp_problem(stamp)
        if why is not None:
            return self._result(stamp, t0, Status.SKIPPED, why, check=Check.STAMP)
        self.t.last_stamp = float(stamp)
        with torch_threads(self.cfg.cpu_threads if self.device.type == "cpu" else 0), torch.no_grad():
            d, frac = self.frames.depth_in_range(depth)
            if frac < self.cfg.checks.min_valid_fraction:
                why = f"{'no' if frac == 0 else 'too little'} valid depth ({100 * frac:.1f}% of pixels)"
                if self.initialised:  # the view is blocked: a gap, no pose is known until it is found again
                    self.t.lost(None, self._max_gap())
                return self._result(stamp, t0, Status.SKIPPED, why, check=Check.DEPTH)
            frame = self.frames.build(d, image, conf, frac, mask)
            if self.t.finding:  # a saved map: the camera must be found in it, never a new map over it
                return self._find_in_map(frame, stamp, t0)
            if not self.initialised:
                self._detail.accept(frame.detail)
                return self._start_map(frame, stamp, t0, Status.INITIALISED)
            return self._track(frame, stamp, t0)

    def prepare_frame(self, depth: np.ndarray, image: np.ndarray, confidence=None, mask=None) -> Frame:
        """The frame on the working grid as fusion uses it: its new surfels (depth outside [min_depth, max_depth]
        invalid, the radial weight times ``confidence``), pyramid, colours and detail. ValueError (why) for
        unusable input."""
        with torch.no_grad():
            return self.frames(depth, image, confidence, mask)

    def _stamp_problem(self, stamp: float) -> str | None:
        if not np.isfinite(stamp):
            return "stamp is not finite"
        last = self.t.last_stamp
        if last is not None and stamp <= last:
            return f"stamp {stamp:.6f} not after the previous {last:.6f} (out of order)"
        return None

    def _result(
        self, stamp, t0, status: Status, reason="", inl=0.0, res=float("nan"), check=None, merged=None, **info
    ) -> TrackResult:
        T = np.eye(4) if self.t.T_map_prev is None else self.t.T_map_prev.copy()
        relocalization = info.pop("relocalization", "")
        metrics = TrackMetrics(float(inl), float(res), (time.perf_counter() - t0) * 1e3, **info)
        counts = (self.surfels.num_surfels, self.surfels.num_active, self.model.reactivated)
        return TrackResult(
            float(stamp),
            T,
            status,
            self.t.state,
            reason,
            check,
            *counts,
            relocalization,
            metrics=metrics,
            segment=self.segment,
            segment_verified=self.segment_verified,
            merged=merged,
        )

    def _track(self, fr: Frame, stamp: float, t0: float) -> TrackResult:
        """A frame of a map being tracked: odometry from the motion prior and its checks; after a gap confirmed by
        relocalization (or replaced by its verified pose); a young map restarts on a loss after a gap."""
        cfg, t = self.cfg, self.t
        dt = float(stamp) - t.last_tracked_stamp
        info = {"gap": dt}
        info["detail"], why = self._detail.judge(fr.detail)
        if why is not None:  # a degraded image (blur burst): neither tracked nor fused, no relocalization on it
            t.lost(dt, self._max_gap())
            return self._result(stamp, t0, Status.LOST, why, check=Check.IMAGE_QUALITY, **info)
        gap_s = self._max_gap()
        gap = t.gap_frames > 0 or (bool(t.dts) and dt > gap_s)  # no stamp gap before a rate is known
        img = self.images.pop_pose(stamp)
        blind = False  # the odometry starts from the last pose itself: no velocity, no image pose
        if t.velocity is None and img is not None and img[0] == t.last_tracked_stamp:
            # no velocity (the map's start, after a gap) but its image was posed against the last fused frame:
            # the odometry starts there (a velocity, where known, is the better start: unchanged)
            T_init = inv_T(t.T_map_prev) @ img[1]
        else:
            T_init = motion_prior(t.velocity, dt, gap_s, cfg.odometry.constant_velocity)
            blind = t.velocity is None
        odo, T_map_cur, why, check = self._track_from(fr.levels, T_init, dt, info)
        # a young map restarts when the frame it lost follows a gap or comes before any frame rate is known (a live
        # start); a frame of a steady stream that does not fit (another scene, a glitch) is lost, never fused.
        # Before that, and for any of its frames tracked blind, relocalization against its first keyframes: a
        # feature match has no basin of convergence to stay within (a live start's first depth frames come
        # several camera frames apart, and odometry from a pose without velocity may settle in a wrong minimum)
        young = not t.loaded and len(self._trajectory) <= cfg.checks.restart_within
        restart = why is not None and young and (gap or not t.dts)
        confirm = young and blind and why is None and 0 < cfg.checks.young_confirm_motion < self._moved(odo, fr.levels)
        if restart or confirm:
            res = self._young_relocalized(fr, stamp, t0, info)
            if res is not None:
                return res
        if restart:
            res = self._restart(why, check, fr, stamp, t0)
            self._detail.accept(fr.detail)
            return res
        # after a gap: relocalize to confirm an odometry that passed (always) or to find the way back (throttled)
        if gap and self.reloc_db is not None and (why is None or t.lost_frames % cfg.relocalization.reloc_period == 0):
            why, check, res = self._after_gap(fr, stamp, t0, dt, T_map_cur, why, check, info)
            if res is not None:
                return res
        if why is not None:
            t.lost(dt, gap_s)
            if "reloc_ms" in info:  # relocalization ran on this frame and did not bring the camera back
                t.reloc_failed(stamp)
                if self.segments and (t.reloc_failures - 1) % cfg.relocalization.segment_reloc_period == 0:
                    res = self._find_in_segments(fr, stamp, t0, info)
                    if res is not None:
                        return res
                if self._segment_due(stamp):
                    return self._new_segment(fr, stamp, t0, why, check, info)
            return self._result(stamp, t0, Status.LOST, why, odo.inlier_fraction, odo.residual, check, **info)
        t.velocity = (odo.T_prev_cur, dt) if not gap else None
        t.remember(None if gap else dt, info.get("photo_ncc", float("nan")), info.get("sharpness", float("nan")))
        t.tracked(T_map_cur, stamp)
        self._detail.accept(fr.detail)
        info["keyframe_ms"] = self._integrate(fr, T_map_cur, stamp)
        merged = self._segment_tracked_frame(fr, stamp, info)
        return self._result(stamp, t0, Status.OK, "", odo.inlier_fraction, odo.residual, merged=merged, **info)

    def _after_gap(self, fr: Frame, stamp, t0, dt: float, T_map_cur, why: str | None, check, info: dict):
        """Relocalization after a gap: it must confirm an odometry that passed, and where the odometry failed (or
        disagrees) its verified pose resumes tracking. (why lost or None, its check, the result when relocalized
        or None)."""
        cfg = self.cfg
        reloc = self.reloc_db.localize(fr.rgb, mask=fr.mask)
        info["relocalization"], info["reloc_ms"] = reloc.message, reloc.ms
        if why is None:
            if reloc.success:
                dtr, drot = motion_size(inv_T(reloc.T_map_cam) @ T_map_cur)
                if dtr > cfg.relocalization.reloc_agree_translation or drot > cfg.relocalization.reloc_agree_rotation:
                    check, why = (
                        Check.GAP,
                        (
                            f"odometry after a {dt:.2f} s gap disagrees with relocalization by {dtr * 1e3:.1f} mm "
                            f"/ {np.degrees(drot):.1f} deg"
                        ),
                    )
            elif cfg.relocalization.gap_requires_relocalization:
                check, why = Check.GAP, f"odometry after a {dt:.2f} s gap not confirmed ({reloc.message})"
        if why is not None and reloc.success:  # resume from the relocalized pose once it is verified
            res = self._relocalized(fr, reloc, stamp, t0, reloc.message, info)
            if isinstance(res, TrackResult):
                return None, None, res
            why = f"{why}; relocalized pose failed verification: {res}"
        return why, check, None

    def _relocalized(self, fr: Frame, reloc, stamp, t0, how: str, info: dict, fresh: bool = False):
        """Verify a relocalized pose and resume from it (``fresh``: with no velocity from the last pose, as in a
        map continued after a restart): the result, or why the verification failed."""
        t = self.t
        T_v, why_v, info_v = self.model.verify_relocalized(
            fr.levels, reloc.T_map_cam, reloc.cluster, self.reloc_db, self._frame, t.nccs, t.sharps
        )
        if why_v is not None:
            return why_v
        if fresh:
            t.finding = ""
            t.T_map_prev, t.last_tracked_stamp = None, float(stamp)  # no velocity across a restart
        self._resume(fr.levels, T_v, stamp)
        self._detail.accept(fr.detail)
        inl = info_v.pop("inlier_fraction", 0.0)
        info.update(info_v)
        return self._result(stamp, t0, Status.RELOCALIZED, how, inl, **info)

    def _track_from(self, levels, T_init: np.ndarray, dt: float, info: dict):
        """Odometry against the last good frame's prediction from ``T_init`` and every check; (odometry,
        T_map_cur, why-lost or None, the check that failed); the check figures go into ``info``."""
        cfg, t = self.cfg, self.t
        if self.deformation is not None and self.deformation.num_nodes:
            return self._track_deforming(levels, T_init, dt, info)
        odo = track(levels, t.prediction, t.levels, T_init, cfg, self.kernels.odometry_level)
        info["condition"] = cond = condition(odo.information, levels)
        why = odometry_failure(odo, cfg, dt, cond)
        if why is not None:
            return odo, None, why, Check.ODOMETRY
        T_map_cur = t.T_map_prev @ odo.T_prev_cur
        why = self.model.judge(levels, T_map_cur, info, t.nccs, t.sharps)
        return odo, (T_map_cur if why is None else None), why, (None if why is None else Check.MODEL)

    def _track_deforming(self, levels, T_init: np.ndarray, dt: float, info: dict):
        """``_track_from`` with the deformation graph (lapnav.fusion.deformation): odometry against the model moved
        by the last frame's displacements, the frame moved back by the change since (predicted at constant velocity,
        then solved at the odometry's pose: the photometric term then compares each point with where it was in the
        last frame), the odometry again (``deform_refine_pose``), the model checks on the frame moved back to the
        rest shape."""
        cfg, t, g = self.cfg, self.t, self.deformation
        d_last, d_before = g.d.copy(), g.d_last.copy()
        pred = g.move_prediction(t.prediction, t.T_map_prev, self.K, d_last)
        T_guess = t.T_map_prev @ T_init

        def odometry(d_cur, T0):
            cur = g.rest_levels(levels, T_guess, self.K, d_cur - d_last, key="frame")
            return track(cur, pred, t.levels, T0, cfg, self.kernels.odometry_level)

        g.d = d_last + (d_last - d_before)  # constant velocity: the prediction and the temporal term's prior
        odo = odometry(g.d, T_init)
        info["condition"] = cond = condition(odo.information, levels)
        why = odometry_failure(odo, cfg, dt, cond)
        if why is not None:
            g.d = d_last
            return odo, None, why, Check.ODOMETRY
        t0 = time.perf_counter()
        T_guess = t.T_map_prev @ odo.T_prev_cur
        g.solve(levels[0].vertex, T_guess, t.prediction[0], t.T_map_prev, self.K)
        if cfg.deform_refine_pose:
            odo2 = odometry(g.d, odo.T_prev_cur)
            cond2 = condition(odo2.information, levels)
            if odometry_failure(odo2, cfg, dt, cond2) is None:
                odo, info["condition"] = odo2, cond2
        T_map_cur = t.T_map_prev @ odo.T_prev_cur
        info["deform_ms"] = (time.perf_counter() - t0) * 1e3
        why = self.model.judge(g.rest_levels(levels, T_map_cur, self.K, key="frame"), T_map_cur, info, t.nccs, t.sharps)
        if why is not None:  # a frame that is not tracked does not move the tissue
            g.d = d_last
        else:
            g.d_last = d_last
        return odo, (T_map_cur if why is None else None), why, (None if why is None else Check.MODEL)

    def _max_gap(self) -> float:
        return max_gap(self.cfg, self.t.dts)

    @staticmethod
    def _moved(odo, levels) -> float:
        """The odometry's motion as the image sees it (odometry.apparent_motion at the frame's median depth)."""
        return apparent_motion(odo.T_prev_cur, median_depth(levels))

    def _young_relocalized(self, fr: Frame, stamp, t0, info: dict) -> TrackResult | None:
        """A young map's frame (lost, or tracked blind) relocalized against the map's first keyframes and
        verified (refined by ICP and odometry against the nearest keyframe, then the model checks); None when it
        cannot be (a lost frame then restarts the map, a tracked one keeps its odometry)."""
        db = self.reloc_db
        if db is None or not len(db):  # (len waits for the keyframes in flight, as localize would)
            return None
        reloc = db.localize(fr.rgb, mask=fr.mask)
        info["relocalization"], info["reloc_ms"] = reloc.message, reloc.ms
        if not reloc.success:
            return None
        res = self._relocalized(fr, reloc, stamp, t0, f"young map: {reloc.message}", info)
        return res if isinstance(res, TrackResult) else None

    def _restart(self, why: str, check, fr: Frame, stamp: float, t0: float) -> TrackResult:
        """A young map (``cfg.checks.restart_within``) that lost the camera starts again on this frame: the map so far,
        its trajectory and keyframes are forgotten, this frame is the new map's origin (of the same segment: the
        other segments are kept; a restarted segment k > 0 must verify its new start)."""
        self._reset_map()
        self.segment_verified = self.segment == 0
        self._segment_tracked = 0
        self.restarts += 1
        self.t.last_stamp = float(stamp)
        return self._start_map(fr, stamp, t0, Status.RESTARTED, why, check)

    def _start_map(self, fr: Frame, stamp: float, t0: float, status: Status, reason="", check=None) -> TrackResult:
        """This frame is the map's origin: fused at the identity pose, tracking from it."""
        self.t.tracked(np.eye(4), stamp)
        kf_ms = self._integrate(fr, np.eye(4), stamp)
        return self._result(stamp, t0, status, reason, 1.0, 0.0, check, keyframe_ms=kf_ms)

    # ------------------------------------------------------------------ map segments (lapnav.fusion.segments)
    def _segment_due(self, stamp: float) -> bool:
        """Lost for ``new_segment_after`` seconds of stamps (from the first frame relocalization failed on) with
        relocalization failing on at least ``new_segment_frames`` frames: a new segment starts."""
        r, t = self.cfg.relocalization, self.t
        if r.new_segment_after <= 0 or self.reloc_db is None or t.failing_since is None:
            return False
        return t.reloc_failures >= r.new_segment_frames and float(stamp) - t.failing_since >= r.new_segment_after

    def _archive_current(self) -> None:
        """The current segment joins ``segments`` as it is (tracking leaves it; its relocalization keyframes
        without their insertion thread)."""
        if self.reloc_db is not None:
            self.reloc_db.set_background(False)
        self.segments[self.segment] = Segment(
            self.segment,
            self.surfels,
            self.keyframes,
            self.reloc_db,
            self.model,
            self._trajectory,
            self._frame,
            self.segment_verified,
            self._segment_start,
        )

    def _fresh_tracker(self, stamp: float) -> None:
        """A tracker with no map state (the frame rate kept: it is the camera's, not the map's)."""
        dts = list(self.t.dts)
        self.t = TrackerState()
        self.t.dts = dts
        self.t.last_stamp = float(stamp)
        self._detail.reset()
        self.model.invalidate()
        self.images.clear()
        if self.deformation is not None:
            self.deformation.reset()

    def _new_segment(self, fr: Frame, stamp: float, t0: float, why: str, check, info: dict) -> TrackResult:
        """Keep the current map as a segment (surfels, keyframes, relocalization keyframes, trajectory) and start a
        new one, with its own frame, on this frame (its origin)."""
        cfg = self.cfg
        lost_s = float(stamp) - self.t.failing_since
        tries = self.t.reloc_failures
        self._archive_current()
        descriptor = self.reloc_db._descriptor if self.reloc_db is not None else None
        self.surfels = SurfelMap(self.device)
        self.keyframes = self._keyframe_selector()
        self.model = ModelView(cfg, self.surfels, self.kernels, self.K, self.width, self.height, self.pyr, self.device)
        self.reloc_db = self._new_reloc_db(descriptor)
        dts = list(self.t.dts)  # the frame rate is the camera's, not the map's
        self._reset_map()
        self.t.dts = dts
        self.t.last_stamp = float(stamp)
        self.segment, self._next_segment = self._next_segment, self._next_segment + 1
        self.segments_started += 1
        self.segment_verified, self._segment_tracked, self._segment_start = False, 0, float(stamp)
        self._detail.accept(fr.detail)
        reason = f"lost {lost_s:.2f} s, relocalization failed on {tries} frames: {why}"
        res = self._start_map(fr, stamp, t0, Status.NEW_SEGMENT, reason, check)
        res.relocalization = info.get("relocalization", "")
        res.metrics.reloc_ms = info.get("reloc_ms", 0.0)
        return res

    def _relocalize_in_segments(self, fr: Frame):
        """Relocalize this frame in every other segment, oldest first, verified as any relocalization
        (lapnav.fusion.model_check.ModelView.verify_relocalized against that segment's model and keyframes).
        ((segment, Segment, relocalization, verified T_seg_cam, verification figures) of the first that verifies
        it, or None; relocalization ms; why each other segment did not)."""
        t = self.t
        ms, said = 0.0, []
        for j in sorted(self.segments):
            seg = self.segments[j]
            if seg.reloc_db is None or len(seg.reloc_db) == 0:
                continue
            reloc = seg.reloc_db.localize(fr.rgb, mask=fr.mask)
            ms += reloc.ms
            if not reloc.success:
                said.append(f"segment {j}: {reloc.message}")
                continue
            T_v, why, info_v = seg.model.verify_relocalized(
                fr.levels, reloc.T_map_cam, reloc.cluster, seg.reloc_db, seg.frame, t.nccs, t.sharps
            )
            if why is not None:
                said.append(f"segment {j}: relocalized, failed verification: {why}")
                continue
            return (j, seg, reloc, T_v, info_v), ms, said
        return None, ms, said

    def _find_in_segments(self, fr: Frame, stamp: float, t0: float, info: dict) -> TrackResult | None:
        """A frame lost in the current segment (relocalization failed there): relocalized in the other segments,
        oldest first, verified as any relocalization; tracking goes on in the first that verifies it (the current
        segment is kept as it is). The result, or None."""
        found, ms, _ = self._relocalize_in_segments(fr)
        if found is not None:
            j, seg, reloc, T_v, info_v = found
            self._archive_current()
            del self.segments[j]
            self.surfels, self.keyframes, self.model = seg.surfels, seg.keyframes, seg.model
            self.reloc_db = seg.reloc_db
            if self.reloc_db is not None:
                self.reloc_db.set_background(self.cfg.relocalization.reloc_keyframes_background)
            self._trajectory, self._frame = seg.trajectory, seg.frame
            self.segment, self.segment_verified, self._segment_start = seg.index, seg.verified, seg.start_stamp
            self._segment_tracked = 0
            self._fresh_tracker(stamp)
            self.t.last_tracked_stamp = float(stamp)  # no velocity across segments
            self._resume(fr.levels, T_v, stamp)
            self._detail.accept(fr.detail)
            inl = info_v.pop("inlier_fraction", 0.0)
            info.update(info_v)
            info["relocalization"] = f"in segment {j}: {reloc.message}"
            info["reloc_ms"] = info.get("reloc_ms", 0.0) + ms
            return self._result(stamp, t0, Status.RELOCALIZED, f"in segment {j} ({reloc.message})", inl, **info)
        info["reloc_ms"] = info.get("reloc_ms", 0.0) + ms
        return None

    def _segment_tracked_frame(self, fr: Frame, stamp: float, info: dict) -> int | None:
        """A frame tracked (odometry) and fused in the current segment: it counts towards verifying a new
        segment's start; in a verified segment, every ``segment_reloc_period``-th one is relocalized in the other
        segments and merges the first that verifies it. The segment merged away, or None."""
        r = self.cfg.relocalization
        self._segment_tracked += 1
        if not self.segment_verified and self._segment_tracked >= r.segment_verify_frames:
            self.segment_verified = True
        if not self.segments or not self.segment_verified or self._segment_tracked % r.segment_reloc_period:
            return None
        return self._try_merge(fr, stamp, info)

    def _try_merge(self, fr: Frame, stamp: float, info: dict) -> int | None:
        """Relocalize this (tracked, fused) frame in every other segment, oldest first, verified as any
        relocalization (lapnav.fusion.model_check.ModelView.verify_relocalized against that segment's model and
        keyframes); merge the first that verifies it. The segment merged away, or None."""
        found, ms, said = self._relocalize_in_segments(fr)
        if found is not None:
            _j, seg, reloc, T_v, _ = found
            gone, into = self._merge(seg, T_v, stamp)
            info["relocalization"] = f"merged segment {gone} into segment {into} ({reloc.message})"
            info["reloc_ms"] = info.get("reloc_ms", 0.0) + ms
            return gone
        info["relocalization"] = "not in another segment: " + "; ".join(said) if said else ""
        info["reloc_ms"] = info.get("reloc_ms", 0.0) + ms
        return None

    def _merge(self, seg: Segment, T_seg_cam: np.ndarray, stamp: float) -> tuple[int, int]:
        """Join the current segment and ``seg`` in the frame of the older one (the lower index), given this frame's
        verified pose in ``seg``; tracking goes on in the merged map. (segment merged away, segment kept)."""
        t = self.t
        cur = self.segment
        if seg.index < cur:  # the current segment moves into seg's frame
            T = T_seg_cam @ inv_T(t.T_map_prev)
            self._trajectory = move_map(self.surfels, self.reloc_db, self.keyframes, self._trajectory, T)
            t.T_map_prev = T @ t.T_map_prev
            gone, into = cur, seg.index
            self._segment_start = seg.start_stamp
        else:  # seg moves into the current segment's frame
            T = t.T_map_prev @ inv_T(T_seg_cam)
            seg.trajectory = move_map(seg.surfels, seg.reloc_db, seg.keyframes, seg.trajectory, T)
            gone, into = seg.index, cur
        stale = max(0, self._frame - self.cfg.window.active_window - 1)  # archived by the next window pass
        join_surfels(self.surfels, seg.surfels, stale)
        if self.reloc_db is not None and seg.reloc_db is not None:
            self.reloc_db.absorb(seg.reloc_db)
        if seg.reloc_db is not None:
            seg.reloc_db.close()
        self.keyframes.absorb(list(seg.keyframes.keyframes))
        self._trajectory = sorted(seg.trajectory + self._trajectory, key=lambda p: p[0])
        del self.segments[seg.index]
        for k, (j, T_jk) in list(self.segment_links.items()):  # frames merged into the one that went
            if j == gone:
                self.segment_links[k] = (into, T @ T_jk)
        self.segment_links[gone] = (into, T)
        self.segment, self.segment_verified = into, True
        self.segments_merged += 1
        self.model.invalidate()
        if self.deformation is not None:
            self.deformation.reset()
        self.images.set_reference(stamp, t.T_map_prev, t.prediction, t.levels)
        return gone, into

    def segment_indices(self) -> list[int]:
        """The map segments there are now (the current one and the unmerged others), in order."""
        return sorted({self.segment, *self.segments})

    def segment_map_data(self, segment: int, camera: StereoCamera | None = None) -> MapData:
        """Segment ``segment``'s map as ``to_map_data`` makes it (its own frame, ``map_<k>``). KeyError when
        there is no such segment (now)."""
        if segment == self.segment:
            return self._map_data(
                self.surfels, self.keyframes, self._frame, self._trajectory, camera, segment, self.segment_verified
            )
        seg = self.segments[segment]
        return self._map_data(seg.surfels, seg.keyframes, seg.frame, seg.trajectory, camera, segment, seg.verified)

    def _resume(self, levels, T_map_cam: np.ndarray, stamp: float) -> None:
        """Continue tracking from a verified relocalized pose: the model's view there becomes the reference. After
        a short loss (the last tracked frame at most a gap away) the motion from that frame to this pose is the new
        velocity, so that tracking with large steps (a live graph dropping frames) does not restart from rest;
        unless it disagrees with the velocity before the loss, extrapolated over the same gap, by more than
        relocalization may disagree with odometry (``reloc_agree_translation``, ``reloc_agree_rotation``): then
        the camera jumped while unseen (it was moved, a recording looped), and extrapolating that jump would put
        the next frame's prior as far again; it starts from this pose at rest. With no velocity before (a young
        map's second frame) there is nothing to disagree with and the motion is taken."""
        t, r = self.t, self.cfg.relocalization
        dt = float(stamp) - t.last_tracked_stamp
        T_prev, old = t.T_map_prev, t.velocity
        t.velocity = None
        if T_prev is not None and 0.0 < dt <= self._max_gap():
            step = inv_T(T_prev) @ np.asarray(T_map_cam, dtype=float)
            agrees = True
            if old is not None:
                pred = motion_prior(old, dt, self._max_gap(), self.cfg.odometry.constant_velocity)
                off_t, off_r = motion_size(inv_T(pred) @ step)
                agrees = off_t <= r.reloc_agree_translation and off_r <= r.reloc_agree_rotation
            if agrees:
                t.velocity = (step, dt)
        t.tracked(T_map_cam, stamp, State.RELOCALIZED)
        t.prediction, t.levels = self.model.prediction(T_map_cam), levels
        self._trajectory.append((float(stamp), t.T_map_prev.copy()))
        self.images.set_reference(stamp, t.T_map_prev, t.prediction, levels)

    def _integrate(self, fr: Frame, T_map_cam: np.ndarray, stamp: float) -> float:
        """Associate + fuse the frame at pose T_map_cam, prune, and keep the model's view for the next frame;
        offers the frame to the keyframes and the relocalization database (returns the ms that took, 0 when not
        added)."""
        self._frame += 1
        self.model.reactivate(fr.levels, T_map_cam, self._frame)
        render = lambda: self.model.render_index(T_map_cam)  # noqa: E731 - the check's render when at this pose
        new = fr.new if self.deformation is None else self._rest_surfels(fr, T_map_cam)
        preds = fuse_frame(self.kernels, self.surfels, new, fr.colors, T_map_cam, self.K, self._frame, self.cfg, render)
        self.t.prediction, self.t.levels = preds, fr.levels
        self.images.set_reference(stamp, T_map_cam, preds, fr.levels)
        self.model.invalidate()
        self._trajectory.append((float(stamp), T_map_cam.copy()))
        received = self._received_image
        width = self.cfg.keyframes.keyframe_width
        kf_image = lambda: keyframe_image(received, fr.rgb, self.input_size, width)  # noqa: E731 - made when kept
        self.keyframes.offer(stamp, T_map_cam, kf_image, mask=fr.mask)
        if self.reloc_db is not None and self.reloc_db.wants(T_map_cam):
            t = time.perf_counter()
            self.reloc_db.offer(T_map_cam, fr.rgb, preds[0][0].cpu().numpy(), mask=fr.mask)
            return (time.perf_counter() - t) * 1e3
        return 0.0

    def _rest_surfels(self, fr: Frame, T_map_cam: np.ndarray):
        """The frame's new surfels moved back to the rest shape (the map's), and the graph's nodes grown over
        what the frame adds (every 5th update)."""
        import dataclasses

        g = self.deformation
        new = fr.new
        if g.num_nodes:
            new = dataclasses.replace(new, vertex=g.rest_vertex(new.vertex, T_map_cam, self.K, key="frame"))
        if g.num_nodes == 0 or self._frame % 5 == 0:
            s = 4
            v = new.vertex[:, ::s, ::s].cpu().numpy().reshape(3, -1).T.astype(np.float64)
            n = new.normal[:, ::s, ::s].cpu().numpy().reshape(3, -1).T.astype(np.float64)
            ok = new.valid[::s, ::s].cpu().numpy().reshape(-1)
            R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
            g.add_nodes(v[ok] @ R.T + t, n[ok] @ R.T)
        return new

    def fuse_at(self, depth, image, T_map_cam: np.ndarray, stamp: float, confidence=None, mask=None) -> TrackResult:
        """Fuse a frame at a known pose (e.g. the ground truth, or a robot's kinematics) without tracking it; the
        tracker goes on from that pose (``confidence``, ``mask`` as in ``process``). ValueError for unusable
        input."""
        t0 = time.perf_counter()
        self.model.begin_frame()
        if self.deformation is not None:
            self.deformation.begin_frame()
        self._received_image = image
        with torch_threads(self.cfg.cpu_threads if self.device.type == "cpu" else 0), torch.no_grad():
            fr = self.prepare_frame(depth, image, confidence, mask)
            T = np.array(T_map_cam, dtype=float)
            status = Status.OK if self.initialised else Status.INITIALISED
            self.t.last_stamp = float(stamp)
            self.t.tracked(T, stamp)
            kf_ms = self._integrate(fr, T, stamp)
        return self._result(stamp, t0, status, "pose given", float("nan"), keyframe_ms=kf_ms)

    # ------------------------------------------------------------------ image-only tracking
    def track_image(self, image: np.ndarray, stamp: float, mask=None) -> TrackResult:
        """The pose of an image whose depth has not come (a live graph's images between depth maps), from the
        image alone (lapnav.fusion.image_only). Nothing is fused and the tracker's state does not change;
        status ``not tracked`` (with the reason) when there is no recent reference or a check fails: such an image
        has no pose until its depth (or a later one) comes. Without a depth velocity (the map's start, after a
        gap) a tracked image's pose starts the odometry of its depth. Safe to call while ``process`` runs on
        another thread. ``mask``: the image's pixels to ignore (instruments), as in ``process``."""
        segment, verified = self.segment, self.segment_verified
        res = self.images.track(image, stamp, self.t, self._max_gap(), self.surfels.num_surfels, mask)
        res.segment, res.segment_verified = segment, verified  # the segment of the reference it was posed against
        return self._reported(res)

    # ------------------------------------------------------------------ saved maps, time jumps
    def load_map(self, m: MapData) -> None:
        """Continue a saved map (lapnav.mapdir; a restarted fusion_node): its surfels become the model, its keyframes
        the map's keyframes and the relocalization database (the model rendered at each keyframe pose gives their
        3D points). Until a frame is relocalized in it (or in a segment given to ``load_segments``) and verified
        (``relocalize``), every frame is lost with that reason; no new map starts over it. ValueError when the
        map's camera is not this camera (at its size or, for a map that recorded only its grid, the working
        grid)."""
        self._check_map_camera(m)
        if self.reloc_db is None or not m.keyframes:
            raise ValueError("continuing a saved map needs its keyframes and relocalize: true")
        self.reset()
        self._frame = self._fill(self.surfels, self.keyframes, self.reloc_db, self.model, m)
        self.t.loaded = True
        self._find("continuing a saved map")

    def load_segments(self, maps: dict[int, MapData]) -> list[int]:
        """The unmerged map segments of a continued map (``MAP_DIR/segments/<k>/``, after ``load_map``): each
        becomes a segment tracking has left, searched when the camera is not found in the map, merged when seen
        with it, and written again at the next save; its start counts as verified only if it was when saved. A
        segment whose camera is not this one, or without keyframes, is refused (ValueError, nothing loaded).
        Returns the segments loaded."""
        if not self.t.finding:
            raise ValueError("load_segments: continue the map first (load_map)")
        for k, m in maps.items():
            self._check_map_camera(m)
            if not m.keyframes or int(k) < 1:
                raise ValueError(f"segment {k}: a segment needs an index >= 1 and keyframes")
        descriptor = self.reloc_db._descriptor
        for k, m in sorted(maps.items()):
            surfels = SurfelMap(self.device)
            keyframes = self._keyframe_selector()
            model = ModelView(self.cfg, surfels, self.kernels, self.K, self.width, self.height, self.pyr, self.device)
            db = self._new_reloc_db(descriptor)
            db.set_background(False)
            frame = self._fill(surfels, keyframes, db, model, m)
            # verified as saved; a segment saved without its verdict is verified again by tracking in it
            verified = bool(m.meta.get("fusion", {}).get("segment_verified", False))
            self.segments[int(k)] = Segment(int(k), surfels, keyframes, db, model, [], frame, verified)
        self._next_segment = max([self._next_segment, *(int(k) + 1 for k in maps)])
        return sorted(int(k) for k in maps)

    def _check_map_camera(self, m: MapData) -> None:
        cam = m.camera
        own = (cam.width, cam.height) == self.input_size[::-1] and np.allclose(cam.K, self.input_camera.K, rtol=1e-6)
        legacy = m.legacy_camera and (cam.width, cam.height) == (self.width, self.height)
        if not (own or (legacy and np.allclose(cam.K, self.K, rtol=1e-6))):
            raise ValueError(
                f"the map's camera ({cam.width}x{cam.height}, fx {cam.fx:.1f}) is not this camera "
                f"({self.input_size[1]}x{self.input_size[0]}, fx {self.input_camera.fx:.1f})"
            )

    def _fill(self, surfels: SurfelMap, keyframes: KeyframeSelector, db, model: ModelView, m: MapData) -> int:
        """A saved map into empty containers: its surfels, its keyframes, and the relocalization database of
        them (3D points from the model rendered at each keyframe pose); the next map update's frame index."""
        frame = restore_surfels(surfels, m, self.device)
        keyframes.restore(m.keyframes)
        for kf in m.keyframes:
            img = as_rgb(kf.image)
            img = resize_frame(None, img, (self.width, self.height))[1]
            vert = model.prediction(kf.T_map_cam)[0][0].cpu().numpy()
            db.offer(kf.T_map_cam, img, vert, mask=mask_at(kf.mask, (self.height, self.width)))
        db.flush()
        model.invalidate()
        return frame

    def rewind(self, why: str) -> None:
        """The stamps went back (a replay started again, a restarted clock; as tf2 clears its buffer): forget what
        depends on time (last stamps, velocity, frame rate, the image tracker's reference) and find the camera in
        the map again by relocalization before tracking goes on. The map and its keyframes are kept; without
        relocalization (or before any map) the tracker starts afresh."""
        self.t.forget_time()
        self.images.clear()
        with self._hold_lock:
            self.hold.reset()
        has_map = self.initialised or bool(self.t.finding)  # a map being continued has no pose yet
        if self.reloc_db is None or not has_map or len(self.reloc_db) == 0:
            self.reset()
            return
        self._find(why)

    def _find(self, why: str) -> None:
        """The camera must be found in the map (relocalized and verified) before tracking goes on."""
        self.t.finding = why
        self.t.state = State.LOST

    def _find_in_map(self, fr: Frame, stamp: float, t0: float) -> TrackResult:
        """A frame of a continued (or rewound) map before the camera was found in it: relocalized against its
        keyframes and verified against its model (as after a gap), else lost."""
        info: dict = {"gap": float("nan")}
        reloc = self.reloc_db.localize(fr.rgb, mask=fr.mask)
        info["relocalization"], info["reloc_ms"] = reloc.message, reloc.ms
        why = f"{self.t.finding}: not relocalized in the map ({reloc.message})"
        if reloc.success:
            res = self._relocalized(fr, reloc, stamp, t0, f"in the saved map ({reloc.message})", info, fresh=True)
            if isinstance(res, TrackResult):
                return res
            why = f"continuing a saved map: relocalized pose failed verification: {res}"
        if self.segments:  # a continued map's segments (load_segments): the camera may be over one of them
            res = self._find_in_segments(fr, stamp, t0, info)
            if res is not None:
                self.t.loaded = True  # a saved segment: never restarted as a young map either
                return res
        self.t.lost(None, self._max_gap())
        return self._result(stamp, t0, Status.LOST, why, check=Check.RELOCALIZATION, **info)

    # ------------------------------------------------------------------ export
    def surfel_arrays(self, min_confidence: float | None = None) -> dict[str, np.ndarray]:
        """Surfels as NumPy arrays (map frame): positions, normals (float32), colors (uint8 RGB), radius,
        confidence, timestamp (float32: index of the frame of the last update, counted from initialisation).
        With ``deform``: the CURRENT surface (positions moved by the deformation graph; the map, ``to_map_data``,
        keeps the rest shape)."""
        a = surfel_arrays(self.surfels, min_confidence)
        g = self.deformation
        if g is not None and g.num_nodes and len(a["positions"]):
            p = a["positions"].astype(np.float64)
            a["positions"] = (p + g.displacement(p)).astype(np.float32)
        return a

    def to_map_data(self, camera: StereoCamera | None = None) -> MapData:
        """Stable surfels (confidence >= confidence_stable) + keyframes, ready for lapnav.mapdir.write_map. The map
        records ``camera`` (the input camera_info the frames came from: size, K, D, R, P; default the rectified
        camera given to ``set_camera``) and, apart from it, the grid it was fused at (``self.camera``); keyframe
        images are at ``cfg.keyframes.keyframe_width`` (an integer decimation of the camera's size). With map
        segments: segment 0 (frame ``map``, with every segment merged into it); the others: ``segment_map_data``."""
        if self.segment != 0 and 0 in self.segments:
            return self.segment_map_data(0, camera)
        return self._map_data(
            self.surfels, self.keyframes, self._frame, self._trajectory, camera, self.segment, self.segment_verified
        )

    def _map_data(self, surfels, keyframes, frame, trajectory, camera, segment: int, verified: bool) -> MapData:
        a = surfel_arrays(surfels, self.cfg.association.confidence_stable)  # the rest shape (deform)
        camera = self.input_camera if camera is None else camera
        if (camera.width, camera.height) != self.input_size[::-1]:
            raise ValueError(
                f"to_map_data: camera {camera.width}x{camera.height} is not the fused camera's "
                f"{self.input_size[1]}x{self.input_size[0]}"
            )
        meta = {"frames": frame, "tracked_frames": len(trajectory), "config": config_to_dict(self.cfg)}
        if segment:
            meta["segment"] = int(segment)
            meta["segment_verified"] = bool(verified)  # a continued segment (load_segments) keeps its verdict
        kf = list(keyframes.keyframes)
        return MapData(camera=camera, grid=self.camera, keyframes=kf, T_world_map=None, meta={"fusion": meta}, **a)
