"""The pose hold (lapnav.fusion.stillness): a still camera reports a still pose, a moving one its estimates, and a
reported pose is never farther from the estimate than the bounds; and through Fusion on a rendered still flight
over breathing tissue, against the exact poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lapnav.fusion.config import StillnessConfig
from lapnav.fusion.stillness import PoseHold
from lapnav.geometry import rotation_angle

FPS = 20.0


def pose(p, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = p
    return T


def path_length(Ts) -> float:
    p = np.array([T[:3, 3] for T in Ts])
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def run(positions, seed=0, jitter=3e-5, angle_jitter=0.01, cfg=None):
    """Estimates = ``positions`` (N,3 m) plus Gaussian jitter (m, degrees) at FPS; (estimates, reported)."""
    rng = np.random.default_rng(seed)
    hold = PoseHold(cfg or StillnessConfig())
    est, rep = [], []
    for i, p in enumerate(positions):
        T = pose(p + rng.normal(0, jitter, 3), np.radians(rng.normal(0, angle_jitter, 3)))
        est.append(T)
        rep.append(hold.report(i / FPS, T))
    return est, rep


def offsets_within_bounds(est, rep) -> None:
    cfg = StillnessConfig()
    for e, r in zip(est, rep):
        assert np.linalg.norm(e[:3, 3] - r[:3, 3]) <= cfg.hold_radius + 1e-12
        assert np.degrees(rotation_angle(e[:3, :3].T @ r[:3, :3])) <= cfg.hold_angle + 1e-9


def test_still_camera_reports_no_motion():
    est, rep = run(np.zeros((160, 3)))
    assert path_length(est) > 5e-3  # 8 s of 30 um jitter: a 5+ mm path for a camera that stood still
    first_held = int(FPS)  # the first window is 1 s: reported as estimated, then held
    assert path_length(rep) <= path_length(est[: first_held + 1]) + 1e-12
    assert all(np.array_equal(rep[first_held], r) for r in rep[first_held:])
    offsets_within_bounds(est, rep)


def test_moving_camera_is_reported_as_estimated():
    t = np.arange(160) / FPS
    est, rep = run(np.stack([5e-3 * t, 0 * t, 0 * t], 1))  # 5 mm/s
    assert all(np.array_equal(e, r) for e, r in zip(est, rep))


def test_slow_rotation_is_not_held():
    """A camera that only turns (0.5 deg/s) is moving."""
    hold = PoseHold(StillnessConfig())
    Ts = [pose((0, 0, 0), (0.0, np.radians(0.5 * i / FPS), 0.0)) for i in range(100)]
    rep = [hold.report(i / FPS, T) for i, T in enumerate(Ts)]
    assert sum(np.array_equal(T, r) for T, r in zip(Ts, rep)) >= 95


def test_hold_then_move_is_released_within_a_window():
    t = np.arange(200) / FPS
    x = np.where(t < 4.0, 0.0, 10e-3 * (t - 4.0))  # still for 4 s, then 10 mm/s
    est, rep = run(np.stack([x, 0 * x, 0 * x], 1))
    offsets_within_bounds(est, rep)
    start = int(4.0 * FPS)
    assert not np.array_equal(est[start - 1], rep[start - 1])  # held before the move
    released = next(i for i in range(start, len(est)) if np.array_equal(est[i], rep[i]))
    assert released - start <= FPS  # at most a window late
    assert all(np.array_equal(e, r) for e, r in zip(est[released:], rep[released:]))


def test_slow_periodic_drift_is_followed_without_its_wobble():
    """A breathing leak (0.2 mm at 0.25 Hz) plus jitter: the held pose is dragged along, its path a fraction of
    the estimates'."""
    t = np.arange(240) / FPS
    x = 0.2e-3 * np.sin(2 * np.pi * 0.25 * t)
    est, rep = run(np.stack([x, 0 * x, 0 * x], 1), jitter=2e-5)
    offsets_within_bounds(est, rep)
    assert path_length(rep) < 0.25 * path_length(est)


def test_out_of_order_and_disabled():
    hold = PoseHold(StillnessConfig())
    for i in range(30):
        hold.report(i / FPS, pose((0, 0, 0)))
    assert hold.held
    near, far = pose((1e-4, 0, 0)), pose((1e-2, 0, 0))
    assert np.array_equal(hold.report(0.5, near), hold.anchor)  # older stamp: against the hold, not in the window
    assert np.array_equal(hold.report(0.5, far), far)  # ... and never moved farther than the bounds
    cfg = StillnessConfig(hold_window=0.0)
    off = PoseHold(cfg)
    Ts = [pose((0, 0, 0)) for _ in range(40)]
    assert all(off.report(i / FPS, T) is T for i, T in enumerate(Ts))


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError):
        StillnessConfig(hold_radius=-1e-3)
    with pytest.raises(ValueError):
        StillnessConfig(hold_window=float("nan"))


def test_fusion_still_flight_over_breathing_tissue():
    """A rendered still camera over breathing tissue (exact depth): the reported camera path is a fraction of the
    estimates', each reported pose within the bounds of the estimate, and the map keeps the estimates."""
    from lapnav.fusion import Fusion, FusionConfig
    from lapnav.sim import SimConfig, simulate

    seq = simulate(
        SimConfig(width=320, height=256, frames=60, motion="still", seed=2, breathing_amplitude=8e-4, heartbeat=2e-4)
    )
    out = {}
    for name, window in (("held", 1.0), ("estimates", 0.0)):
        f = Fusion(FusionConfig(hold_window=window), seq.camera)
        res = [f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp) for fr in seq.frames]
        assert all(r.tracked for r in res)
        out[name] = (res, f.trajectory)
    held, est = out["held"][0], out["estimates"][0]
    assert any(r.held for r in held) and not any(r.held for r in est)
    cfg = StillnessConfig()
    for h, e in zip(held, est):
        assert h.hold_offset <= cfg.hold_radius + 1e-12
        assert np.allclose(h.T_map_cam, e.T_map_cam, atol=cfg.hold_radius + 1e-9) or h.held
    # the truth is a camera that does not move (the sim's pose is relative to the anatomy)
    assert path_length([r.T_map_cam for r in held]) < 0.3 * path_length([r.T_map_cam for r in est])
    assert path_length([T for _, T in out["held"][1]]) == pytest.approx(
        path_length([T for _, T in out["estimates"][1]])
    )
