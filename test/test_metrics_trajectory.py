"""Trajectory metrics (Umeyama, ATE/RTE/RRE) against exact answers and against evo's APE/RPE."""

import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from lapnav.geometry import exp_se3, inv_T, make_T, transform_points
from lapnav.metrics import align_trajectory, trajectory_errors, umeyama
from lapnav.metrics.alignment import rotation_angle


def random_T(rng, t_scale=0.2):
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * t_scale)


def curvy_trajectory(n=40, seed=0):
    """A non-degenerate laparoscope-like path (tens of mm, rotating), T_world_cam."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = i / n
        t = [0.03 * np.sin(2 * s), 0.02 * np.cos(3 * s), 0.01 * s]
        R = Rotation.from_rotvec([0.3 * s, -0.2 * np.sin(s), 0.1]).as_matrix()
        out.append(make_T(R, t) @ exp_se3(rng.normal(size=6) * 1e-4))
    return np.array(out)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 60), with_scale=st.booleans())
def test_umeyama_recovers_random_transform(seed, n, with_scale):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3))
    T = random_T(rng)
    s = float(rng.uniform(0.5, 2.0)) if with_scale else 1.0
    dst = s * src @ T[:3, :3].T + T[:3, 3]
    est = umeyama(src, dst, with_scale=with_scale)
    assert np.allclose(est[:3, :3], s * T[:3, :3], atol=1e-8)
    assert np.allclose(est[:3, 3], T[:3, 3], atol=1e-8)
    assert np.allclose(est[3], [0, 0, 0, 1])


def test_umeyama_least_squares_on_noise():
    """With noise the result is a proper rotation and no nearby transform does better."""
    rng = np.random.default_rng(5)
    src = rng.normal(size=(100, 3))
    dst = transform_points(random_T(rng), src) + rng.normal(size=(100, 3)) * 0.01
    T = umeyama(src, dst)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    cost = lambda M: np.sum((transform_points(M, src) - dst) ** 2)  # noqa: E731
    for _ in range(20):
        assert cost(exp_se3(rng.normal(size=6) * 1e-3) @ T) >= cost(T)


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError):
        umeyama(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError):
        umeyama(np.zeros((3, 3)), np.zeros((4, 3)))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_ate_of_rigidly_moved_copy_is_zero(seed):
    """est = any SE(3) applied to gt (the map frame is arbitrary): ATE, RTE, RRE = 0 and Δ is recovered."""
    rng = np.random.default_rng(seed)
    gt = curvy_trajectory(30, seed=seed % 1000)
    D = random_T(rng, t_scale=1.0)
    est = inv_T(D)[None] @ gt  # T_map_cam = T_map_world T_world_cam
    r = trajectory_errors(est, gt)
    assert r["ate_mm"] < 1e-6 and r["rte_mm"] < 1e-6 and r["rre_deg"] < 1e-5
    assert np.allclose(np.array(r["T_world_map"]), D, atol=1e-9)
    assert r["frames"] == r["tracked_frames"] == 30


def test_ate_of_known_offset():
    """Each ground-truth pose appears twice; the estimate puts the first copy d ahead along u and the second d
    behind. The cross-covariance is then symmetric positive semi-definite, so the best alignment is the
    identity and ATE = d exactly."""
    gt1 = curvy_trajectory(30)
    gt = np.repeat(gt1, 2, axis=0)
    d, u = 0.0015, np.array([0.6, -0.8, 0.0])
    est = gt.copy()
    est[0::2, :3, 3] += d * u
    est[1::2, :3, 3] -= d * u
    r = trajectory_errors(est, gt)
    assert r["ate_mm"] == pytest.approx(d * 1e3, rel=1e-9)
    assert np.allclose(np.array(r["T_world_map"]), np.eye(4), atol=1e-12)
    t = gt1[:, :3, 3]
    assert r["length_mm"] == pytest.approx(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1)) * 1e3)


def test_rte_rre_known_per_step_error():
    """Each estimated step carries the same extra motion E (rotation 0.2° about x, 0.3 mm along y):
    RTE = 0.3 mm and RRE = 0.2° exactly (E_t = E by construction)."""
    gt = curvy_trajectory(25)
    E = make_T(Rotation.from_rotvec([np.radians(0.2), 0, 0]).as_matrix(), [0, 0.0003, 0])
    est = [gt[0]]
    for i in range(1, len(gt)):
        est.append(est[-1] @ (inv_T(gt[i - 1]) @ gt[i]) @ E)
    r = trajectory_errors(np.array(est), gt)
    assert r["rte_mm"] == pytest.approx(0.3, rel=1e-6)
    assert r["rre_deg"] == pytest.approx(0.2, rel=1e-6)
    assert r["ate_mm"] > 0


def test_lost_frames_are_skipped():
    gt = curvy_trajectory(20)
    est = [T.copy() for T in gt]
    est[5] = None
    est[6] = np.full((4, 4), np.nan)
    r = trajectory_errors(est, gt)
    assert r["tracked_frames"] == 18 and r["frames"] == 20
    assert r["ate_mm"] < 1e-9 and r["rte_mm"] < 1e-9
    with pytest.raises(ValueError):
        trajectory_errors(est[:10], gt)
    with pytest.raises(ValueError):
        trajectory_errors([None] * 20, gt)


def test_straight_zoom_uses_orientations():
    """A pure zoom (collinear positions) leaves the rotation about the path free; the alignment must then
    use the orientations and still recover Δ."""
    n = 20
    R0 = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    gt = np.array([make_T(R0, R0 @ [0, 0, 0.002 * i]) for i in range(n)])
    D = random_T(np.random.default_rng(2))
    T, how = align_trajectory(inv_T(D)[None] @ gt, gt)
    assert how == "poses"
    assert np.allclose(T, D, atol=1e-9)


def _evo_trajs(est, gt):
    from evo.core.trajectory import PoseTrajectory3D

    stamps = np.arange(len(gt), dtype=float)
    return (
        PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps),
        PoseTrajectory3D(poses_se3=list(est), timestamps=stamps),
    )


def test_against_evo():
    """ATE equals evo's APE (translation part, RMSE, --align); RTE/RRE equal evo's RPE with delta 1 frame
    (translation RMSE, rotation-angle mean), on a noisy drifting estimate."""
    evo_metrics = pytest.importorskip("evo.core.metrics")
    gt = curvy_trajectory(60, seed=1)
    rng = np.random.default_rng(3)
    D = random_T(rng)
    sigma = np.array([3e-4] * 3 + [4e-3] * 3)  # per-step noise: 0.3 mm, 0.23 deg
    est = [inv_T(D) @ gt[0]]
    for i in range(1, len(gt)):
        est.append(est[-1] @ (inv_T(gt[i - 1]) @ gt[i]) @ exp_se3(rng.normal(size=6) * sigma))
    est = np.array(est)
    r = trajectory_errors(est, gt)

    ref, e = _evo_trajs(est, gt)
    e = copy.deepcopy(e)
    e.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    assert r["ate_mm"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse) * 1e3, rel=1e-6)

    ref, e = _evo_trajs(est, gt)
    U = evo_metrics.Unit.frames
    rpe_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=U, all_pairs=False)
    rpe_t.process_data((ref, e))
    rpe_r = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=U, all_pairs=False)
    rpe_r.process_data((ref, e))
    assert r["rte_mm"] == pytest.approx(rpe_t.get_statistic(evo_metrics.StatisticsType.rmse) * 1e3, rel=1e-6)
    assert r["rre_deg"] == pytest.approx(rpe_r.get_statistic(evo_metrics.StatisticsType.mean), rel=1e-6)
    assert r["ate_mm"] > 0.1


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 3.0, np.pi])
def test_rotation_angle_precise(angle):
    R = Rotation.from_rotvec(angle * np.array([0.48, -0.6, 0.64])).as_matrix()
    assert rotation_angle(R) == pytest.approx(angle, rel=1e-7, abs=1e-15)
