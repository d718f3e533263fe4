"""The fusion pipeline: per frame, odometry against the surfel model, then association and fusion.

``Fusion.process(depth, image, stamp)`` returns a ``TrackResult``; the map frame is the first tracked left camera
pose (T_map_cam of the first frame = I). A frame is

* ``skipped: <why>``     : unusable input (wrong size, stamp not after the previous one, too little valid depth);
                           nothing changes;
* ``initialised``        : first usable frame (after construction, reset() or set_camera()): all valid pixels
                           become surfels;
* ``lost: <why>``        : odometry failed its checks (inlier fraction, residual, pose jump); the map is not
                           touched and the next frame is tracked against the last good frame's prediction;
* ``ok``                 : tracked and fused.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import StereoCamera
from ..config import config_to_dict
from ..geometry import inv_T
from ..mapdir import MapData
from ..torch_threads import torch_threads
from . import integrate_numba
from .association import associate, fuse, remove_unstable
from .config import FusionConfig
from .keyframes import KeyframeSelector
from .odometry import motion_size, track
from .prediction import downsample, render
from .pyramid import PyramidBuilder, intensity
from .surfel_init import confidence_map, surfels_from_depth
from .surfel_map import SurfelMap


@dataclass
class TrackResult:
    stamp: float
    T_map_cam: np.ndarray        # 4x4: the estimate (for a lost/skipped frame: the last tracked pose)
    tracked: bool
    fused: bool
    status: str                  # "ok" | "initialised" | "lost: <why>" | "skipped: <why>"
    num_surfels: int
    inlier_fraction: float       # geometric correspondences / valid pixels (1.0 on initialisation)
    residual: float              # m: robust std of the inliers' point-to-plane residuals (0 on initialisation)
    ms: float                    # wall time of process()


class Fusion:
    def __init__(self, cfg: FusionConfig, camera: StereoCamera):
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.compiled = bool(cfg.compiled) and self.device.type == "cpu"
        self.surfels = SurfelMap(self.device)
        self.keyframes = KeyframeSelector(cfg.keyframe_translation, cfg.keyframe_rotation, cfg.max_keyframes)
        self.set_camera(camera)

    # ------------------------------------------------------------------ state
    def set_camera(self, camera: StereoCamera) -> None:
        """Use a new (rectified) camera; the map is re-initialised (the next usable frame starts a new map)."""
        self.camera = camera
        self.width, self.height = int(camera.width), int(camera.height)
        self.K = np.asarray(camera.K, dtype=float)
        self.pyr = PyramidBuilder(self.K, self.width, self.height, self.cfg.pyramid_levels,
                                  self.cfg.max_depth_jump, self.device, self.cfg.normal_smoothing, self.compiled)
        self._conf0 = confidence_map(self.pyr.K[0], self.height, self.width, self.cfg.confidence_sigma)
        self.reset()

    def reset(self) -> None:
        """Forget the map, trajectory and keyframes; the next usable frame re-initialises."""
        self.surfels.clear()
        self.keyframes.reset()
        self._trajectory: list[tuple[float, np.ndarray]] = []
        self._last_stamp: float | None = None
        self._frame = 0
        self._T_map_prev: np.ndarray | None = None
        self._velocity = np.eye(4)
        self._prev_levels = None
        self._prev_pred = None

    @property
    def initialised(self) -> bool:
        return self._T_map_prev is not None

    @property
    def trajectory(self) -> list[tuple[float, np.ndarray]]:
        """(stamp, T_map_cam) of every tracked (or initialising) frame, in order."""
        return [(s, T.copy()) for s, T in self._trajectory]

    @property
    def num_surfels(self) -> int:
        return len(self.surfels)

    # ------------------------------------------------------------------ per frame
    def _result(self, stamp, t0, tracked, fused, status, inl=0.0, res=float("nan")) -> TrackResult:
        T = np.eye(4) if self._T_map_prev is None else self._T_map_prev.copy()
        return TrackResult(float(stamp), T, tracked, fused, status, len(self.surfels), float(inl), float(res),
                           (time.perf_counter() - t0) * 1e3)

    def process(self, depth: np.ndarray, image: np.ndarray, stamp: float,
                confidence: np.ndarray | None = None) -> TrackResult:
        """Track and fuse one frame: depth (H,W) float32 metres (NaN = invalid), image (H,W,3) uint8 RGB (or
        (H,W) mono) rectified left, stamp seconds (strictly increasing). ``confidence`` (optional, (H,W) float
        in [0, 1], e.g. ``DepthResult.confidence`` / /stereo/confidence): a new surfel's confidence is the radial
        weight times it (paper Eq. 11 x the depth stage's confidence), and every measurement is weighted by it
        when fused, so a surfel from a low-confidence pixel needs more (or more confident) later observations
        to become stable (exported, preferred by the model prediction)."""
        t0 = time.perf_counter()
        conf = None
        if confidence is not None:
            c = np.asarray(confidence)
            if c.shape != (self.height, self.width) or not np.issubdtype(c.dtype, np.number):
                return self._result(stamp, t0, False, False, f"skipped: confidence of shape {c.shape} does not "
                                    f"match the camera's {self.width}x{self.height}")
            c = np.clip(np.nan_to_num(c.astype(np.float32), nan=0.0), 0.0, 1.0)
            if not np.all(c > 0):                            # a pixel of zero confidence is no measurement
                depth = np.where(c > 0, np.asarray(depth, np.float32), np.float32(np.nan)) \
                    if np.shape(depth) == c.shape else depth
            conf = torch.as_tensor(c, device=self.device)
        with torch_threads(self.cfg.cpu_threads if self.device.type == "cpu" else 0), torch.no_grad():
            return self._process(depth, image, stamp, t0, confidence=conf)

    def _process(self, depth: np.ndarray, image: np.ndarray, stamp: float, t0: float,
                 confidence: torch.Tensor | None = None) -> TrackResult:
        cfg = self.cfg
        depth = np.asarray(depth)
        image = np.asarray(image)
        size = (self.height, self.width)
        if depth.shape != size:
            got = f"{depth.shape[1]}x{depth.shape[0]}" if depth.ndim == 2 else f"of shape {depth.shape}"
            return self._result(stamp, t0, False, False, f"skipped: depth is {got}, camera is "
                                f"{self.width}x{self.height}")
        if image.shape[:2] != size or image.dtype != np.uint8 or not (image.ndim == 2 or image.shape[2:] == (3,)):
            return self._result(stamp, t0, False, False, "skipped: image is not a uint8 RGB/mono image of the "
                                f"camera's size ({self.width}x{self.height})")
        if not np.isfinite(stamp):
            return self._result(stamp, t0, False, False, "skipped: stamp is not finite")
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return self._result(stamp, t0, False, False, f"skipped: stamp {stamp:.6f} not after the previous "
                                f"{self._last_stamp:.6f} (out of order)")
        self._last_stamp = float(stamp)
        rgb = np.repeat(image[..., None], 3, 2) if image.ndim == 2 else image
        d = torch.as_tensor(np.ascontiguousarray(depth, dtype=np.float32), device=self.device)
        d = torch.where((d >= cfg.min_depth) & (d <= cfg.max_depth), d, torch.full_like(d, float("nan")))
        frac = float(torch.isfinite(d).float().mean())
        if frac < cfg.min_valid_fraction:
            return self._result(stamp, t0, False, False, f"skipped: {'no' if frac == 0 else 'too little'} valid "
                                f"depth ({100 * frac:.1f}% of pixels)")
        new = surfels_from_depth(d, self.pyr.K[0], self.pyr.rays[0], self._conf0, cfg.max_depth_jump,
                                 cfg.min_normal_z, cfg.normal_radius, cfg.normal_smoothing, self.compiled)
        if confidence is not None:
            new.confidence = new.confidence * confidence        # radial weight x depth confidence
        levels = self.pyr.build(d, intensity(rgb), new.vertex, new.normal, new.valid)
        colors = torch.as_tensor(rgb, device=self.device).permute(2, 0, 1).float().contiguous()

        if not self.initialised:
            self._T_map_prev = np.eye(4)
            self._integrate(new, levels, colors, np.eye(4), stamp, rgb)
            return self._result(stamp, t0, True, True, "initialised", 1.0, 0.0)

        T_init = self._velocity if cfg.constant_velocity else np.eye(4)
        odo = track(levels, self._prev_pred, self._prev_levels, T_init, cfg)
        trans, rot = motion_size(odo.T_prev_cur)
        why = None
        if not np.all(np.isfinite(odo.T_prev_cur)):
            why = "odometry diverged"
        elif odo.inlier_fraction < cfg.min_inlier_fraction:
            why = f"inlier fraction {odo.inlier_fraction:.2f} < {cfg.min_inlier_fraction:.2f}"
        elif odo.residual > cfg.max_residual:
            why = f"residual {odo.residual * 1e3:.2f} mm > {cfg.max_residual * 1e3:.2f} mm"
        elif trans > cfg.max_translation or rot > cfg.max_rotation:
            why = f"pose jump {trans * 1e3:.1f} mm / {np.degrees(rot):.1f} deg"
        if why is not None:
            self._velocity = np.eye(4)
            return self._result(stamp, t0, False, False, f"lost: {why}", odo.inlier_fraction, odo.residual)
        T_map_cur = self._T_map_prev @ odo.T_prev_cur
        self._velocity = odo.T_prev_cur
        self._T_map_prev = T_map_cur
        self._integrate(new, levels, colors, T_map_cur, stamp, rgb)
        return self._result(stamp, t0, True, True, "ok", odo.inlier_fraction, odo.residual)

    def _integrate(self, new, levels, colors, T_map_cam: np.ndarray, stamp: float, rgb: np.ndarray) -> None:
        """Associate + fuse the frame at pose T_map_cam, prune, and keep the model's view for the next frame."""
        cfg = self.cfg
        self._frame += 1
        if self.compiled:
            vert, nrm = self._integrate_compiled(new, colors, T_map_cam)
        else:
            T_mc = torch.as_tensor(T_map_cam, dtype=torch.float32, device=self.device)
            T_cm = torch.as_tensor(inv_T(T_map_cam), dtype=torch.float32, device=self.device)
            pred = render(self.surfels, T_cm, self.pyr.K[0], self.height, self.width, cfg.min_depth,
                          cfg.confidence_stable)
            assoc = associate(new, pred, cfg.gamma_depth, cfg.gamma_theta)
            vert, nrm = fuse(self.surfels, new, colors, assoc, pred, T_mc, self._frame,
                             cfg.gamma_depth if cfg.free_space else None)
        if self._frame % cfg.prune_period == 0:
            remove_unstable(self.surfels, self._frame, cfg.confidence_stable, cfg.unstable_window,
                            compiled=self.compiled)
        preds = [(vert, nrm)]
        for _ in range(1, cfg.pyramid_levels):
            preds.append(downsample(*preds[-1], compiled=self.compiled))
        self._prev_pred = preds
        self._prev_levels = levels
        self._trajectory.append((float(stamp), T_map_cam.copy()))
        self.keyframes.offer(stamp, T_map_cam, rgb)

    def _integrate_compiled(self, new, colors, T_map_cam: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The numba twin of render -> associate -> fuse (lapnav.fusion.integrate_numba), in place on the store."""
        cfg = self.cfg
        h, w = self.height, self.width
        s = self.surfels
        s.reserve(h * w)
        f, fi = (x.numpy() for x in s.storage())
        T_cm = inv_T(T_map_cam)
        K = self.K
        index = integrate_numba.render_index(f, len(s), T_cm[:3, :3].copy(), T_cm[:3, 3].copy(), K[0, 0], K[1, 1],
                                             K[0, 2], K[1, 2], h, w, cfg.min_depth, cfg.confidence_stable)
        vert = np.empty((3, h, w), np.float32)
        nrm = np.empty((3, h, w), np.float32)
        n = integrate_numba.integrate(
            f, fi, len(s), index, new.vertex.numpy(), new.normal.numpy(), new.valid.numpy(), new.radius.numpy(),
            new.confidence.numpy(), colors.numpy(), np.ascontiguousarray(T_map_cam[:3, :3]),
            np.ascontiguousarray(T_map_cam[:3, 3]), cfg.gamma_depth, float(np.cos(cfg.gamma_theta)),
            self._frame, vert, nrm, bool(cfg.free_space))
        s.set_length(n)
        return torch.from_numpy(vert), torch.from_numpy(nrm)

    # ------------------------------------------------------------------ export
    def surfel_arrays(self, min_confidence: float | None = None) -> dict[str, np.ndarray]:
        """Surfels as NumPy arrays (map frame): positions, normals (float32), colors (uint8 RGB), radius,
        confidence, timestamp (float32: index of the frame of the last update, counted from initialisation)."""
        s = self.surfels
        keep = torch.ones(len(s), dtype=torch.bool, device=self.device) if min_confidence is None \
            else s.confidence >= float(min_confidence)

        def np_(t, dt):
            return t[keep].cpu().numpy().astype(dt)

        def rows(t):
            return t[:, keep].T.cpu().numpy()

        return {"positions": rows(s.positions).astype(np.float32), "normals": rows(s.normals).astype(np.float32),
                "colors": rows(s.colors.round().clamp(0, 255)).astype(np.uint8),
                "radius": np_(s.radius, np.float32), "confidence": np_(s.confidence, np.float32),
                "timestamp": np_(s.timestamp, np.float32)}

    def to_map_data(self) -> MapData:
        """Stable surfels (confidence >= confidence_stable) + keyframes, ready for lapnav.mapdir.write_map."""
        a = self.surfel_arrays(self.cfg.confidence_stable)
        return MapData(camera=self.camera, positions=a["positions"], normals=a["normals"], colors=a["colors"],
                       radius=a["radius"], confidence=a["confidence"], timestamp=a["timestamp"],
                       keyframes=list(self.keyframes.keyframes), T_world_map=None,
                       meta={"fusion": {"frames": self._frame, "tracked_frames": len(self._trajectory),
                                        "config": config_to_dict(self.cfg)}})
