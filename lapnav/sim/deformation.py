"""Breathing, heartbeat and instrument pushes: a smooth non-rigid motion of the simulated tissue over time
(``SimConfig(breathing_amplitude=..., heartbeat=..., pushes=...)``, ``lapnav sim --breathing-amplitude MM``).

The tissue point at rest position p = (x, y, z) is at p + d(x, y, t) e_z at stamp time t: the displacement is
along the world z axis (the tissue's normal on average, roughly the view axis) and depends only on (x, y) and
t, so the deformed surface is again a height field (procedural scenes: the grid ``height`` + d at every node,
the deformed surface being that grid's bilinear interpolant as at rest; ``--scene-from`` scenes: every mesh
vertex moved by d at its (x, y)), rendered exactly by the same ray caster / rasteriser, and the texture moves
with the tissue (a point keeps its albedo). d is the sum of

* breathing: ``breathing_amplitude`` x sin(2 pi ``breathing_hz`` t + phase) x g_b(x, y), g_b a smooth field of
  spatial scale ``breathing_spatial`` (half a radial bowl about the flight's centre, so the periphery moves more
  than the centre, half three long-wavelength plane waves in random directions);
* heartbeat: ``heartbeat`` x sin(2 pi ``heartbeat_hz`` t + phase) x g_h(x, y), g_h a Gaussian of 15 mm sigma
  about a random point of the seen tissue;
* pushes: ``pushes`` local indentations into the tissue (+z), each a Gaussian of depth 2-10 mm over a footprint
  radius of 10-20 mm (sigma = radius / 2; depth capped so its slope stays <= 0.7) where the camera looks at the
  push's mid time, pressed and released by a raised cosine over 1.5-3 s, spread over the flight;

minus its least-squares plane over the reference points (the rest-shape ground-truth cloud of the flight): the
field's mean translation and its tilt (to first order, a rotation of the anatomy) are removed, so the motion left
is the non-rigid part alone and the camera-to-anatomy pose is the ground-truth pose (``gt_pose``, unchanged; the
tissue's rigid motion is the camera's relative to it). g_b and g_h are normalised over the same points (zero
mean, largest magnitude 1), so ``breathing_amplitude`` is the largest displacement of the seen tissue from its
rest shape by breathing before the tilt is removed (the field spans about +-amplitude between regions of the
view).

Ground truth per frame: ``StereoFrame.gt_surface`` (the rest cloud's points, in the same order, moved to stamp
t: exactly on the rendered surface; bags: a ``/ground_truth/points`` message with the frame's stamp) and
``gt_depth`` (the deformed surface's depth). All amplitudes 0 = no deformation: the rigid flight, bit for bit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .config import SimConfig

RADIAL_SHARE = 0.5  # share of the breathing pattern that is the radial bowl (the rest: plane waves)
HEART_SIGMA = 0.015  # m: spatial sigma of the heartbeat's pattern
PUSH_DEPTH = (0.002, 0.010)  # m
PUSH_RADIUS = (0.010, 0.020)  # m: footprint radius (sigma = radius / 2)
PUSH_DURATION = (1.5, 3.0)  # s
PUSH_MAX_SLOPE = 0.7
REF_POINTS = 20000  # reference points kept for the mean and the normalisation


def deforms(cfg: SimConfig) -> bool:
    """Whether the configuration moves the tissue at all."""
    return bool(cfg.breathing_amplitude > 0 or cfg.heartbeat > 0 or cfg.pushes > 0)


@dataclass(frozen=True)
class Push:
    center: tuple  # (x, y) m world
    depth: float  # m (into the tissue, +z)
    sigma: float  # m
    start: float  # s (stamp time)
    duration: float  # s

    def weight(self, t: float) -> float:
        """0 before and after, raised-cosine in and out, 1 in the middle third."""
        s = (t - self.start) / self.duration
        if s <= 0 or s >= 1:
            return 0.0
        ramp = min(s, 1 - s) * 3.0
        return 1.0 if ramp >= 1 else float(0.5 - 0.5 * np.cos(np.pi * ramp))


@dataclass(frozen=True)
class DeformationPlan:
    """The displacement field of one flight (``plan_deformation``); ``field(x, y, t)`` evaluates it."""

    breathing: float  # m
    breathing_hz: float
    breathing_phase: float
    heartbeat: float  # m
    heartbeat_hz: float
    heartbeat_phase: float
    center: tuple  # (x, y) m: the radial bowl's centre
    radius: float  # m: the bowl's radius (the reference points' 95th percentile distance)
    waves: tuple  # ((kx, ky, phase), ...) rad/m
    heart_center: tuple  # (x, y) m
    b_offset: float  # g_b = (raw - b_offset) * b_scale
    b_scale: float
    h_offset: float
    h_scale: float
    pushes: tuple  # (Push, ...)
    ref: np.ndarray  # (M, 2) float64 reference (x, y) for the per-frame mean

    def _gb_raw(self, x, y):
        dx, dy = x - self.center[0], y - self.center[1]
        g = RADIAL_SHARE * (dx * dx + dy * dy) / (self.radius * self.radius)
        for kx, ky, ph in self.waves:
            g = g + (1 - RADIAL_SHARE) / len(self.waves) * np.cos(kx * x + ky * y + ph)
        return g

    def _gh_raw(self, x, y):
        dx, dy = x - self.heart_center[0], y - self.heart_center[1]
        return np.exp(-0.5 * (dx * dx + dy * dy) / (HEART_SIGMA * HEART_SIGMA))

    def _raw(self, x, y, t: float):
        d = np.zeros(np.broadcast(x, y).shape, np.float64)
        if self.breathing > 0:
            a = self.breathing * np.sin(2 * np.pi * self.breathing_hz * t + self.breathing_phase)
            d += a * self.b_scale * (self._gb_raw(x, y) - self.b_offset)
        if self.heartbeat > 0:
            a = self.heartbeat * np.sin(2 * np.pi * self.heartbeat_hz * t + self.heartbeat_phase)
            d += a * self.h_scale * (self._gh_raw(x, y) - self.h_offset)
        for p in self.pushes:
            w = p.weight(t)
            if w > 0:
                dx, dy = x - p.center[0], y - p.center[1]
                d += w * p.depth * np.exp(-0.5 * (dx * dx + dy * dy) / (p.sigma * p.sigma))
        return d

    def _raw_grid(self, xs: np.ndarray, ys: np.ndarray, t: float) -> np.ndarray:
        """``_raw`` on the grid ys x xs ((len(ys), len(xs))), by separable products (the same function)."""
        X, Y = xs[None, :], ys[:, None]
        d = np.zeros((len(ys), len(xs)), np.float64)
        if self.breathing > 0:
            a = self.breathing * np.sin(2 * np.pi * self.breathing_hz * t + self.breathing_phase) * self.b_scale
            dx2, dy2 = (X - self.center[0]) ** 2, (Y - self.center[1]) ** 2
            d += a * RADIAL_SHARE / (self.radius * self.radius) * dx2
            d += a * RADIAL_SHARE / (self.radius * self.radius) * dy2
            w = a * (1 - RADIAL_SHARE) / len(self.waves)
            for kx, ky, ph in self.waves:  # cos(u + v) = cos u cos v - sin u sin v
                u, v = kx * X + ph, ky * Y
                d += (w * np.cos(v)) * np.cos(u)
                d -= (w * np.sin(v)) * np.sin(u)
            d -= a * self.b_offset
        if self.heartbeat > 0:
            a = self.heartbeat * np.sin(2 * np.pi * self.heartbeat_hz * t + self.heartbeat_phase) * self.h_scale
            s2 = -0.5 / (HEART_SIGMA * HEART_SIGMA)
            gx, gy = np.exp(s2 * (X - self.heart_center[0]) ** 2), np.exp(s2 * (Y - self.heart_center[1]) ** 2)
            d += (a * gy) * gx
            d -= a * self.h_offset
        for p in self.pushes:
            w = p.weight(t)
            if w > 0:
                s2 = -0.5 / (p.sigma * p.sigma)
                gx, gy = np.exp(s2 * (X - p.center[0]) ** 2), np.exp(s2 * (Y - p.center[1]) ** 2)
                d += (w * p.depth * gy) * gx
        return d

    def field_grid(self, xs, ys, t: float) -> np.ndarray:
        """``field`` on the grid of rest points (xs[i], ys[j]) -> (len(ys), len(xs)) float64."""
        xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
        c, a, b = self.rigid_part(t)
        plane = (c + a * (xs[None, :] - self.center[0])) + b * (ys[:, None] - self.center[1])
        return self._raw_grid(xs, ys, t) - plane

    def rigid_part(self, t: float) -> np.ndarray:
        """(c, a, b): the raw field's least-squares plane c + a (x - x0) + b (y - y0) over the reference points
        at t (its mean translation and tilt: the anatomy's rigid motion, which ``field`` removes)."""
        r = self._raw(self.ref[:, 0], self.ref[:, 1], t)
        return self._fit @ r

    def field(self, x, y, t: float) -> np.ndarray:
        """Displacement (m, along world +z, float64) of the rest points at (x, y) at stamp time t."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        c, a, b = self.rigid_part(t)
        return self._raw(x, y, t) - (c + a * (x - self.center[0]) + b * (y - self.center[1]))

    @property
    def _fit(self) -> np.ndarray:
        A = np.stack([np.ones(len(self.ref)), self.ref[:, 0] - self.center[0], self.ref[:, 1] - self.center[1]], -1)
        return np.linalg.pinv(A)

    def move(self, points: np.ndarray, t: float) -> np.ndarray:
        """Rest points (N, 3) -> their positions at t (float32, the dtype of the ground-truth clouds)."""
        p = np.asarray(points, np.float32)
        out = p.copy()
        out[:, 2] = p[:, 2] + self.field(p[:, 0], p[:, 1], t).astype(np.float32)
        return out


def plan_deformation(cfg: SimConfig, rest_points: np.ndarray, poses: np.ndarray) -> DeformationPlan | None:
    """The field of a flight: normalised over ``rest_points`` (the rest-shape ground truth it sees); pushes
    where ``poses`` (T_world_cam) look. None when ``cfg`` does not deform."""
    if not deforms(cfg):
        return None
    rng = np.random.default_rng([int(cfg.seed), int(cfg.deformation_seed), 0xB4EA7])
    pts = np.asarray(rest_points, np.float64).reshape(-1, 3)
    if len(pts) > REF_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, REF_POINTS).astype(np.int64)]
    xy = pts[:, :2]
    center = np.median(xy, axis=0)
    radius = max(float(np.percentile(np.linalg.norm(xy - center, axis=1), 95)), 1e-3)
    k = 2 * np.pi / float(cfg.breathing_spatial)
    waves = []
    for _ in range(3):
        a = rng.uniform(0, 2 * np.pi)
        waves.append((k * np.cos(a), k * np.sin(a), rng.uniform(0, 2 * np.pi)))
    heart_center = xy[rng.integers(len(xy))]
    plan = DeformationPlan(
        breathing=float(cfg.breathing_amplitude),
        breathing_hz=float(cfg.breathing_hz),
        breathing_phase=float(rng.uniform(0, 2 * np.pi)),
        heartbeat=float(cfg.heartbeat),
        heartbeat_hz=float(cfg.heartbeat_hz),
        heartbeat_phase=float(rng.uniform(0, 2 * np.pi)),
        center=(float(center[0]), float(center[1])),
        radius=radius,
        waves=tuple(waves),
        heart_center=(float(heart_center[0]), float(heart_center[1])),
        b_offset=0.0,
        b_scale=1.0,
        h_offset=0.0,
        h_scale=1.0,
        pushes=(),
        ref=xy,
    )
    gb = plan._gb_raw(xy[:, 0], xy[:, 1])
    gh = plan._gh_raw(xy[:, 0], xy[:, 1])
    fit = plan._fit  # largest magnitudes once the plane (mean translation and tilt) is removed
    b_off, h_off = float(gb.mean()), float(gh.mean())
    plane = np.stack([np.ones(len(xy)), xy[:, 0] - center[0], xy[:, 1] - center[1]], -1)
    gb_n = gb - plane @ (fit @ gb)
    gh_n = gh - plane @ (fit @ gh)
    plan = dataclasses.replace(
        plan,
        b_offset=b_off,
        b_scale=1.0 / max(float(np.abs(gb_n).max()), 1e-12),
        h_offset=h_off,
        h_scale=1.0 / max(float(np.abs(gh_n).max()), 1e-12),
        pushes=_plan_pushes(cfg, rng, pts, poses),
    )
    return plan


def _plan_pushes(cfg: SimConfig, rng: np.random.Generator, pts: np.ndarray, poses: np.ndarray) -> tuple:
    n = int(cfg.pushes)
    if n == 0:
        return ()
    span = max(float(cfg.frames) / cfg.fps, 1e-3)
    out = []
    for k in range(n):
        duration = float(min(rng.uniform(*PUSH_DURATION), 0.9 * span))
        slot = span / n
        start = cfg.start_time + k * slot + rng.uniform(0, max(slot - duration, 0.0))
        mid = start + 0.5 * duration
        i = int(np.clip(round((mid - cfg.start_time) * cfg.fps), 0, len(poses) - 1))
        T = np.asarray(poses[i], float)
        # where the camera looks: the reference point nearest its optical axis, pulled a little off it
        rel = (pts - T[:3, 3]) @ T[:3, :3]
        off = np.hypot(rel[:, 0], rel[:, 1]) / np.maximum(rel[:, 2], 1e-6)
        c = pts[int(np.argmin(off)), :2] + rng.normal(0, 0.004, 2)
        radius = rng.uniform(*PUSH_RADIUS)
        sigma = 0.5 * radius
        depth = min(rng.uniform(*PUSH_DEPTH), PUSH_MAX_SLOPE * sigma / np.exp(-0.5))  # slope peaks at d/s e^-.5
        out.append(Push((float(c[0]), float(c[1])), float(depth), float(sigma), float(start), duration))
    return tuple(out)


# ------------------------------------------------------------------------------------------ deformed scenes
def deformed_scene(scene, plan: DeformationPlan | None, t: float):
    """The scene at stamp time t (the same object when ``plan`` is None): a procedural ``TissueScene`` with its
    height grid moved node by node, or a ``KeyframeScene`` with its mesh vertices moved."""
    if plan is None:
        return scene
    from .keyframe import KeyframeScene

    if isinstance(scene, KeyframeScene):
        v = scene.vertices.copy()
        ok = np.isfinite(v).all(axis=1)
        v[ok, 2] += plan.field(v[ok, 0], v[ok, 1], t)
        return dataclasses.replace(scene, vertices=v)
    return _deformed_height(scene, plan, t)


def _deformed_height(scene, plan: DeformationPlan, t: float):
    from .scene import _bilinear_max_slope

    n = scene.n
    g = scene.origin + np.arange(n) * scene.texel  # node x (and y)
    d = plan.field_grid(g, g, t).astype(np.float32)  # (row j = y, column i = x)
    h = (scene.height + d).astype(np.float32)
    gy, gx = np.gradient(h, scene.texel)
    hgrad = np.ascontiguousarray(np.stack([h, gx.astype(np.float32), gy.astype(np.float32)], -1))
    return dataclasses.replace(
        scene,
        height=h,
        hgrad=hgrad,
        max_slope=_bilinear_max_slope(h, scene.texel),
        h_min=float(h.min()),
        h_max=float(h.max()),
    )
