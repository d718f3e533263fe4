"""Reconstruction RMSE after ICP and localization errors/recall on cases with exact answers."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lapnav.geometry import exp_se3, inv_T, make_T, transform_points
from lapnav.metrics import localization_errors, reconstruction_errors


def bumpy_surface(n=160, half=0.02, z0=0.06):
    """Tissue-like surface patch (40 x 40 mm, a few mm of relief) sampled on a grid, metres."""
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    x, y = x.ravel(), y.ravel()
    z = z0 + 0.003 * np.sin(x * 250) * np.cos(y * 180) + 0.001 * np.cos(x * 90 + y * 60)
    return np.c_[x, y, z]


def test_surface_vs_itself_small_misalignment():
    gt = bumpy_surface()
    D = make_T(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), [0.01, 0.02, -0.03])  # T_world_map
    pts = transform_points(inv_T(D), gt)  # the reconstruction in its own frame
    T_init = exp_se3([0.001, -0.0008, 0.0005, 0.012, -0.01, 0.015]) @ D  # ~1.4 mm, ~1.2 deg off
    r = reconstruction_errors(pts, gt, T_init)
    assert r["rmse_init_mm"] > 0.5
    assert r["rmse_mm"] < 1e-6
    assert np.allclose(np.array(r["T_world_map_refined"]), D, atol=1e-9)
    assert r["points"] == r["gt_points"] == len(gt) and r["inlier_ratio"] == 1.0


def test_parallel_shifted_plane():
    """Without refinement the RMSE is the shift; with ICP the shift (a rigid motion) is removed."""
    x, y = np.meshgrid(np.linspace(-0.02, 0.02, 81), np.linspace(-0.02, 0.02, 81))
    gt = np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.05)]
    shifted = gt + [0, 0, 0.0012]
    r = reconstruction_errors(shifted, gt, np.eye(4), refine=False)
    assert r["rmse_mm"] == pytest.approx(1.2, rel=1e-9) and r["icp_iterations"] == 0
    r = reconstruction_errors(shifted, gt, np.eye(4))
    assert r["rmse_init_mm"] == pytest.approx(1.2, rel=1e-9)
    assert r["rmse_mm"] < 1e-6


def test_non_rigid_error_survives_icp():
    """A reconstruction whose points lie alternately d above and d below a dense plane (checkerboard, so no
    rigid motion helps): RMSE = d after ICP."""
    n, d = 80, 0.0001  # 0.1 mm off a plane sampled every 0.5 mm
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    xy = (np.c_[i.ravel(), j.ravel()] - (n - 1) / 2) * 0.0005
    gt = np.c_[xy, np.full(len(xy), 0.05)]
    sign = np.where((i + j).ravel() % 2 == 0, 1.0, -1.0)
    pts = gt + np.c_[np.zeros((len(xy), 2)), d * sign]
    r = reconstruction_errors(pts, gt, np.eye(4))
    assert r["rmse_mm"] == pytest.approx(0.1, rel=1e-6)
    assert np.allclose(np.array(r["T_world_map_refined"]), np.eye(4), atol=1e-9)


def test_surface_distance_has_no_sampling_floor():
    """Points exactly on the surface but between its samples: the nearest-sample RMSE is a fraction of the
    spacing, the surface RMSE ~0; lifted along the normal by 0.2 mm both see it; a point beyond the cloud's edge
    keeps its point distance."""
    n, half = 160, 0.02
    gt = bumpy_surface(n, half)
    step = 2 * half / (n - 1)
    x, y = np.meshgrid(np.linspace(-half, half, n - 1)[:-1] + 0.5 * step, np.linspace(-half, half, n - 1)[:-1])
    x, y = x.ravel(), y.ravel()

    def f(x, y):
        return 0.06 + 0.003 * np.sin(x * 250) * np.cos(y * 180) + 0.001 * np.cos(x * 90 + y * 60)

    on = np.c_[x, y, f(x, y)]
    r = reconstruction_errors(on, gt, np.eye(4), refine=False, crop_to_gt=False)
    assert r["rmse_mm"] > 0.2 * r["gt_spacing_mm"]
    assert r["surface_rmse_mm"] < 0.03 * r["gt_spacing_mm"] and r["surface_median_mm"] <= r["median_mm"]
    # the unit normal of z = f(x, y): (-f_x, -f_y, 1) normalised
    fx = 0.003 * 250 * np.cos(x * 250) * np.cos(y * 180) - 0.001 * 90 * np.sin(x * 90 + y * 60)
    fy = -0.003 * 180 * np.sin(x * 250) * np.sin(y * 180) - 0.001 * 60 * np.sin(x * 90 + y * 60)
    nrm = np.c_[-fx, -fy, np.ones_like(x)]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    lifted = on + 0.0002 * nrm
    r = reconstruction_errors(lifted, gt, np.eye(4), refine=False, crop_to_gt=False)
    assert r["surface_rmse_mm"] == pytest.approx(0.2, abs=0.01) and r["rmse_mm"] > 0.2
    far = np.array([[half + 0.003, 0.0, f(half, 0.0)]])  # 3 mm beyond the edge, at the surface's height
    r = reconstruction_errors(far, gt, np.eye(4), refine=False, crop_to_gt=False)
    assert r["surface_rmse_mm"] == pytest.approx(r["rmse_mm"]) and r["rmse_mm"] > 2.9


def test_subsampling_and_outliers():
    gt = bumpy_surface(200)
    rng = np.random.default_rng(1)
    pts = gt + rng.normal(size=gt.shape) * 0.0003  # 0.3 mm isotropic noise
    r = reconstruction_errors(pts, gt, np.eye(4), max_points=5000)
    # nearest-point distance to a dense surface ~ the normal component of the noise: 0.3 mm
    assert 0.2 < r["rmse_mm"] < 0.35
    assert r["points"] == len(gt)
    pts2 = np.vstack([gt, [[0.0, 0.0, 0.2]], [[np.nan, 0, 0]]])  # a far outlier is counted, NaN dropped
    r2 = reconstruction_errors(pts2, gt, np.eye(4), refine=False)
    assert r2["rmse_mm"] == pytest.approx(math.sqrt(0.1395**2 / (len(gt) + 1)) * 1e3, rel=0.05)
    with pytest.raises(ValueError):
        reconstruction_errors(np.zeros((0, 3)), gt)


def test_localization_hand_made():
    D = make_T(Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix(), [0.05, -0.02, 0.1])  # T_world_map
    gt = np.array([make_T(Rotation.from_rotvec([0.0, 0.1 * k, 0]).as_matrix(), [0.01 * k, 0, 0.05]) for k in range(5)])
    off = [
        make_T(),  # exact
        make_T(Rotation.from_rotvec([0, 0, math.radians(1.0)]).as_matrix(), [0.001, 0, 0]),  # 1 mm, 1 deg
        make_T(t=[0, 0.003, 0]),  # 3 mm: a miss
        None,  # failure
        make_T(Rotation.from_rotvec([math.radians(2.0), 0, 0]).as_matrix()),
    ]  # 2 deg: a miss
    est = [None if o is None else inv_T(D) @ g @ o for g, o in zip(gt, off)]
    r = localization_errors(est, gt, D, retrieved_n=5)
    assert r["queries"] == 5 and r["success_rate"] == pytest.approx(0.8)
    assert r["recall_2mm_1.5deg"] == pytest.approx(0.4)
    # the translation error is measured between camera centres: an offset in the camera frame keeps its length
    assert r["trans_err_mm_mean"] == pytest.approx((0 + 1 + 3 + 0) / 4)
    assert r["rot_err_deg_mean"] == pytest.approx((0 + 1 + 0 + 2) / 4)
    assert r["trans_err_mm_median"] == pytest.approx(0.5) and r["rot_err_deg_median"] == pytest.approx(0.5)
    assert r["retrieved_n"] == 5 and r["trans_err_mm"][3] is None
    # without the alignment the same estimates are far off
    assert localization_errors(est, gt)["recall_2mm_1.5deg"] == 0
    none = localization_errors([None, None], gt[:2], D)
    assert none["success_rate"] == 0 and none["recall_2mm_1.5deg"] == 0 and math.isnan(none["trans_err_mm_mean"])
    with pytest.raises(ValueError):
        localization_errors(est[:2], gt)


def test_localization_needs_ground_truth_for_every_query():
    gt = np.array([make_T(), np.full((4, 4), np.nan)])
    with pytest.raises(ValueError, match="ground-truth"):
        localization_errors([make_T(), make_T()], gt)


def test_icp_from_a_poor_start():
    """~9 mm / 9 deg off: converges with the default gate on this surface, and with a coarse-to-fine schedule."""
    gt = bumpy_surface(120)
    T0 = exp_se3(np.r_[np.array([6.0, -5.0, 4.0]) * 1e-3, np.radians([5.0, -4.0, 6.0])])
    for schedule in ((1.0,), (4.0, 2.0, 1.0)):
        r = reconstruction_errors(gt, gt, T0, coarse_to_fine=schedule)
        assert r["rmse_init_mm"] > 3 and r["rmse_mm"] < 1e-6, schedule


def test_partial_ground_truth_coverage():
    """The reconstruction covers the whole patch, the ground truth only x < 0 minus a round hole: after ICP the
    covered part scores ~0, the rest is left out (coverage ~ the covered share), rmse_all_mm sees it all.
    (A few points one grid step inside the hole's stair-cased rim stay in: hence ~0, not 0.)"""
    full = bumpy_surface(120)
    x, y = full[:, 0], full[:, 1]
    hole = (x + 0.01) ** 2 + (y - 0.005) ** 2 < 0.004**2
    keep = (x < 0) & ~hole
    gt = full[keep]
    T0 = exp_se3([0.0008, -0.0005, 0.0006, 0.01, -0.008, 0.012])
    r = reconstruction_errors(full, gt, T0)
    assert r["rmse_mm"] < 0.05 * r["gt_spacing_mm"] and r["median_mm"] < 1e-3 and r["rmse_all_mm"] > 3
    assert r["coverage"] == pytest.approx(keep.mean(), abs=0.005)
    assert r["gt_spacing_mm"] == pytest.approx(40 / 119, rel=0.01)
    assert np.allclose(np.array(r["T_world_map_refined"]), np.eye(4), atol=1e-6)
    r_all = reconstruction_errors(full, gt, np.eye(4), crop_to_gt=False, refine=False)
    assert r_all["coverage"] == 1 and r_all["rmse_mm"] == pytest.approx(r["rmse_all_mm"], rel=1e-6)


def test_real_stereo_cloud_bounded_by_per_pixel_error(shared_data):
    """SCARED d1k2: the SGBM cloud against the ground-truth-disparity cloud (a SCARED-like rig, fx 1035 px,
    B 4.2 mm; the pair has no calibration here). Without ICP, each reconstructed point's nearest ground-truth
    distance is at most the distance to the ground-truth point of its own pixel, so the cloud RMSE is bounded
    by the per-pixel 3D RMSE; ICP can only lower it further here."""
    import cv2
    import tifffile

    from lapnav.camera import StereoCamera

    d = shared_data / "scared_d1k2"
    left, right = cv2.imread(str(d / "left.png")), cv2.imread(str(d / "right.png"))
    gt_disp = np.squeeze(tifffile.imread(str(d / "disparity.tiff"))).astype(np.float32)
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=128,
        blockSize=5,
        P1=600,
        P2=2400,
        disp12MaxDiff=1,
        uniquenessRatio=5,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    h, w = gt_disp.shape
    cam = StereoCamera.rectified(w, h, 1035.0, 1035.0, w / 2, h / 2, 0.0042)
    zg, zp = cam.disparity_to_depth(gt_disp), cam.disparity_to_depth(disp)
    v, u = np.nonzero(np.isfinite(zg) & np.isfinite(zp))
    rays = np.c_[(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(u))]
    P, G_same = rays * zp[v, u, None], rays * zg[v, u, None]
    vg, ug = np.nonzero(np.isfinite(zg))
    G = np.c_[(ug - cam.cx) / cam.fx, (vg - cam.cy) / cam.fy, np.ones(len(ug))] * zg[vg, ug, None]
    per_pixel = np.sqrt(np.mean(np.sum((P - G_same) ** 2, axis=1))) * 1e3
    r = reconstruction_errors(P, G, np.eye(4), refine=False, crop_to_gt=False, max_points=len(P) + 1)
    assert 0.1 < r["rmse_mm"] <= per_pixel
    r_icp = reconstruction_errors(P, G, np.eye(4), max_points=40000)
    assert r_icp["rmse_mm"] < r["rmse_mm"] and 0.5 < r_icp["coverage"] <= 1.0


def test_outlier_ratio_and_median_count_floating_points():
    """A plane reconstructed exactly except a share lifted off it (floating surface): the outlier ratios
    count exactly that share, the median stays that of the good points."""
    from lapnav.metrics.reconstruction import reconstruction_errors

    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(np.arange(0, 0.04, 0.0002), np.arange(0, 0.04, 0.0002)), -1).reshape(-1, 2)
    gt = np.c_[g, np.zeros(len(g))]
    pts = gt[rng.choice(len(gt), 20000, replace=False)] + [0.0001, 0.0001, 0.0]
    pts[:, 2] += rng.normal(0, 0.0001, len(pts))
    lift = np.zeros(len(pts), bool)
    lift[rng.choice(len(pts), 600, replace=False)] = True  # 3 %
    pts[lift, 2] -= np.where(np.arange(lift.sum()) % 2, 0.003, 0.006)  # half 3 mm, half 6 mm off
    r = reconstruction_errors(pts, gt, refine=False, crop_to_gt=False)
    assert r["outlier_ratio_2mm"] == pytest.approx(0.03, abs=1e-3)
    assert r["outlier_ratio_5mm"] == pytest.approx(0.015, abs=1e-3)
    assert r["median_mm"] < 0.2
