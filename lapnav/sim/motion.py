"""Laparoscope trajectories over the simulated tissue (the paper's localization motions, plus ``loop``).

All trajectories of a seed look at the same tissue around the world origin, from 40-120 mm, with the optical
axis within ~12 deg of the surface normal direction (+z); per-frame steps are bounded by cfg.max_step_m /
cfg.max_step_deg (frame-to-frame tracking at the frame rate). Poses are T_world_cam of the left optical frame.

* zoom_in / zoom_out: along a (slightly oblique) view axis towards / away from a point of the tissue,
  110 <-> 45 mm (a short sequence covers the part of that range around 77 mm that its steps allow);
* follow: lateral translation along a gently curving path across the tissue (as following an instrument), with
  slow small changes of height and attitude;
* random: smooth random 6-DoF motion (sums of random low-frequency sinusoids), rotations of a few degrees;
* loop: out along a curving path and back over the same tissue (slightly higher, slightly turned), ending
  near the start, for map-growth / revisit tests;
* still: the camera held at the middle pose of the seed's ``follow`` flight (breathing tissue under a still
  camera: lapnav.sim.deformation).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .config import MOTIONS, SimConfig

Z_NEAR, Z_FAR = 0.045, 0.110  # m: working distances used by the zooms


def _rng(cfg: SimConfig) -> np.random.Generator:
    return np.random.default_rng([int(cfg.seed), 0x7AC, MOTIONS.index(cfg.motion)])


def _poses(pos: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(pos), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:, :3, 3] = pos
    return T


def steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (m) and rotation (rad) between consecutive poses."""
    if len(poses) < 2:
        return np.zeros(0), np.zeros(0)
    dt = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    ang = Rotation.from_matrix(rel).magnitude()
    return dt, ang


def _smooth_signal(
    rng: np.random.Generator, tau: np.ndarray, amp: float, k: int = 3, cycles: tuple[float, float] = (0.3, 1.5)
) -> np.ndarray:
    """Sum of k random sinusoids over tau in [0, 1], amplitude ~amp."""
    out = np.zeros_like(tau)
    for _ in range(k):
        f = rng.uniform(*cycles)
        out += rng.uniform(0.4, 1.0) * np.sin(2 * np.pi * f * tau + rng.uniform(0, 2 * np.pi))
    return out * (amp / k**0.5)


def _base_attitude(rng: np.random.Generator, tilt_max: float) -> np.ndarray:
    """Rotation vector of a camera looking along +z, tilted by <= tilt_max, any roll."""
    roll = Rotation.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)])
    az = rng.uniform(0, 2 * np.pi)
    tilt = Rotation.from_rotvec(rng.uniform(0.3, 1.0) * tilt_max * np.array([np.cos(az), np.sin(az), 0.0]))
    return (tilt * roll).as_rotvec()


def _compose(base_rv: np.ndarray, wobble_rv: np.ndarray) -> np.ndarray:
    """base * wobble (wobble in the camera frame) for each row of wobble_rv."""
    return (Rotation.from_rotvec(base_rv) * Rotation.from_rotvec(wobble_rv)).as_rotvec()


def _zoom(cfg: SimConfig, rng, inward: bool) -> np.ndarray:
    n = cfg.frames
    rv0 = _base_attitude(rng, np.deg2rad(8.0))
    axis = Rotation.from_rotvec(rv0).as_matrix()[:, 2]
    target = np.array([*rng.uniform(-0.005, 0.005, 2), 0.0])
    span = min(Z_FAR - Z_NEAR, cfg.max_step_m * 0.9 * max(n - 1, 1))
    tau = np.linspace(0, 1, n)
    ease = tau - 0.08 * np.sin(2 * np.pi * tau) / np.pi  # gentle start and stop (speed 0.84-1.16)
    mid = 0.5 * (Z_FAR + Z_NEAR)  # short zooms stay around 77 mm
    dist = (mid + span * (0.5 - ease)) if inward else (mid + span * (ease - 0.5))
    dist = dist / axis[2]  # along the axis, z-distance as stated
    pos = target[None] - dist[:, None] * axis[None]
    wob = np.stack([_smooth_signal(rng, tau, np.deg2rad(0.5)) for _ in range(3)], -1)
    return _poses(pos, _compose(rv0, wob))


def _follow(cfg: SimConfig, rng) -> np.ndarray:
    n = cfg.frames
    tau = np.linspace(0, 1, n)
    z = rng.uniform(0.060, 0.075)
    length = min(0.085, 0.6e-3 * max(n - 1, 1))
    heading = rng.uniform(0, 2 * np.pi)
    e = np.array([np.cos(heading), np.sin(heading), 0.0])
    side = np.array([-e[1], e[0], 0.0])
    along = (tau - 0.5) * length
    lateral = _smooth_signal(rng, tau, 0.05 * length + 0.002, k=2, cycles=(0.3, 0.9))
    dz = _smooth_signal(rng, tau, 0.004, k=2, cycles=(0.2, 0.8))
    pos = along[:, None] * e + lateral[:, None] * side
    pos[:, 2] = -(z + dz)
    rv0 = _base_attitude(rng, np.deg2rad(6.0))
    wob = np.stack([_smooth_signal(rng, tau, np.deg2rad(a), cycles=(0.2, 1.0)) for a in (2.0, 2.0, 4.0)], -1)
    return _poses(pos, _compose(rv0, wob))


def _random(cfg: SimConfig, rng) -> np.ndarray:
    n = cfg.frames
    tau = np.linspace(0, 1, n)
    scale = min(1.0, (n - 1) / 149.0) if n > 1 else 0.0  # short sequences move less far
    cyc = (0.4, 1.6)
    z0 = rng.uniform(0.065, 0.080)
    pos = np.stack(
        [
            _smooth_signal(rng, tau, 0.012 * scale, 4, cyc),
            _smooth_signal(rng, tau, 0.012 * scale, 4, cyc),
            -z0 + _smooth_signal(rng, tau, 0.012 * scale, 4, cyc),
        ],
        -1,
    )
    rv0 = _base_attitude(rng, np.deg2rad(5.0))
    wob = np.stack([_smooth_signal(rng, tau, np.deg2rad(a) * scale, 4, cyc) for a in (4.0, 4.0, 8.0)], -1)
    return _poses(pos, _compose(rv0, wob))


def _loop(cfg: SimConfig, rng) -> np.ndarray:
    n = cfg.frames
    tau = np.linspace(0, 1, n)
    s = 0.5 * (1 - np.cos(2 * np.pi * tau))  # 0 -> 1 -> 0, smooth turn-around
    back = (tau > 0.5).astype(float) * np.sin(np.pi * np.clip(2 * tau - 1, 0, 1)) ** 2  # 0 out, bump on return
    length = min(0.05, 0.8e-3 * max(n - 1, 1) / np.pi)  # peak speed pi * length per sequence
    heading = rng.uniform(0, 2 * np.pi)
    e = np.array([np.cos(heading), np.sin(heading), 0.0])
    side = np.array([-e[1], e[0], 0.0])
    bend = rng.uniform(-0.15, 0.15) * length
    z = rng.uniform(0.060, 0.072)
    along = (s - 0.5) * length
    pos = along[:, None] * e + (bend * 4 * s * (1 - s) + 0.002 * back)[:, None] * side
    pos[:, 2] = -(z + 0.004 * back)
    rv0 = _base_attitude(rng, np.deg2rad(5.0))
    wob = np.stack([np.deg2rad(a) * back for a in (1.0, -1.0, 3.0)], -1)
    return _poses(pos, _compose(rv0, wob))


def trajectory(cfg: SimConfig) -> np.ndarray:
    """(frames, 4, 4) T_world_cam (left optical frame) of cfg.motion, deterministic in (motion, seed, frames)."""
    gen = {
        "zoom_in": lambda c, r: _zoom(c, r, True),
        "zoom_out": lambda c, r: _zoom(c, r, False),
        "follow": _follow,
        "random": _random,
        "loop": _loop,
        "still": _still,
    }[cfg.motion]
    poses = gen(cfg, _rng(cfg))
    dt, ang = steps(poses)
    worst = max(dt.max(initial=0) / cfg.max_step_m, np.rad2deg(ang.max(initial=0)) / cfg.max_step_deg)
    if worst > 1.0:  # too fast for this frame count: the same path around its middle, slowed down
        poses = _slow_down(poses, worst)
    return poses


def _still(cfg: SimConfig, rng: np.random.Generator) -> np.ndarray:
    import dataclasses

    follow = dataclasses.replace(cfg, motion="follow")
    poses = trajectory(follow)
    return np.repeat(poses[len(poses) // 2][None], len(poses), axis=0)


def _slow_down(poses: np.ndarray, factor: float) -> np.ndarray:
    """Resample the path around its middle frame at 1/factor of the speed (same number of frames)."""
    n = len(poses)
    mid = (n - 1) / 2
    q = mid + (np.arange(n) - mid) / (factor * 1.02)
    i0 = np.clip(np.floor(q).astype(int), 0, n - 2)
    w = (q - i0)[:, None]
    pos = poses[i0, :3, 3] * (1 - w) + poses[i0 + 1, :3, 3] * w
    r0 = Rotation.from_matrix(poses[i0, :3, :3])
    r1 = Rotation.from_matrix(poses[i0 + 1, :3, :3])
    rel = (r0.inv() * r1).as_rotvec() * w
    rv = (r0 * Rotation.from_rotvec(rel)).as_rotvec()
    return _poses(pos, rv)
