"""Depth (Table III) and disparity metrics: hand-computed cases, pooling, and the shared data's reference
figures (OpenCV SGBM on SCARED d1k2 and Middlebury Motorcycle, ../shared/data/README.md)."""

import math

import cv2
import numpy as np
import pytest

from lapnav.datasets.images import read_pfm
from lapnav.errors import InputError
from lapnav.metrics import DepthAccumulator, depth_errors, disparity_errors
from lapnav.metrics.disparity import nearest_fill

NAN = float("nan")


def test_depth_errors_hand_computed():
    gt = np.array([[0.05, 0.10], [0.08, NAN]])
    pred = np.array([[0.055, 0.075], [NAN, 0.07]])  # pixel (1,0) has no estimate, (1,1) no ground truth
    r = depth_errors(pred, gt)
    # scored pairs (d*, d) = (50 mm, 55 mm), (100 mm, 75 mm)
    assert r["density"] == pytest.approx(2 / 3)
    assert r["abs_rel"] == pytest.approx((5 / 50 + 25 / 100) / 2)
    assert r["sq_rel"] == pytest.approx((25 / 50 + 625 / 100) / 2)  # millimetres, as in the paper
    assert r["rmse_mm"] == pytest.approx(math.sqrt((25 + 625) / 2))
    assert r["rmse_log"] == pytest.approx(math.sqrt((math.log(1.1) ** 2 + math.log(0.75) ** 2) / 2))
    assert (r["delta1"], r["delta2"], r["delta3"]) == pytest.approx((0.5, 1.0, 1.0))


def test_depth_perfect_and_invalid_values():
    gt = np.array([[0.05, 0.0, np.inf, 0.07]])
    pred = np.array([[0.05, 0.06, 0.06, 0.0]])  # 0 estimate = none; 0/inf ground truth = none
    r = depth_errors(pred, gt)
    assert r["density"] == pytest.approx(0.5)
    assert r["abs_rel"] == 0 and r["rmse_mm"] == 0 and r["delta1"] == 1
    r = depth_errors(np.full((2, 2), NAN), np.full((2, 2), 0.05))
    assert r["density"] == 0 and math.isnan(r["abs_rel"])
    assert math.isnan(depth_errors(np.ones((2, 2)), np.full((2, 2), NAN))["density"])
    with pytest.raises(ValueError):
        depth_errors(np.ones((2, 2)), np.ones((2, 3)))


def test_depth_mask_restricts_ground_truth():
    gt = np.array([[0.05, 0.05]])
    pred = np.array([[0.05, 0.10]])
    assert depth_errors(pred, gt, mask=np.array([[True, False]]))["rmse_mm"] == 0
    assert depth_errors(pred, gt)["rmse_mm"] == pytest.approx(math.sqrt(2500 / 2))


def test_accumulator_pools_pixels_over_frames():
    rng = np.random.default_rng(0)
    preds, gts = [], []
    acc = DepthAccumulator()
    assert acc.result() is None
    for n in (10, 200, 37):
        g = rng.uniform(0.03, 0.15, size=(1, n))
        p = g * rng.uniform(0.8, 1.3, size=g.shape)
        p[0, rng.random(n) < 0.2] = NAN
        preds.append(p)
        gts.append(g)
        acc.add(p, g)
    acc.add(np.ones((3, 3)), np.full((3, 3), NAN))  # no ground truth: not a frame
    pooled = depth_errors(np.concatenate(preds, axis=1), np.concatenate(gts, axis=1))
    res = acc.result()
    assert res["frames"] == 3
    for k, v in pooled.items():
        assert res[k] == pytest.approx(v, rel=1e-12)
    # pooling differs from the mean of per-frame values
    per_frame = [depth_errors(p, g)["abs_rel"] for p, g in zip(preds, gts)]
    assert not np.isclose(np.mean(per_frame), res["abs_rel"], rtol=1e-6)


def test_disparity_holes_and_nearest_fill():
    gt = np.array([[10.0, 10.0, 11.0, 12.0, 12.0, 0.0]])  # last pixel: no ground truth
    pred = np.array([[10.0, 10.5, NAN, NAN, 13.5, 40.0]])
    r = disparity_errors(pred, gt, fill=None)  # errors 0, 0.5, 1.5
    assert r == pytest.approx({"epe": 2 / 3, "bad1": 1 / 3, "bad2": 0, "bad3": 0, "density": 3 / 5})
    r = disparity_errors(pred, gt, fill="nearest")  # holes <- 10.5 and 13.5: errors 0 .5 .5 1.5 1.5
    assert r == pytest.approx({"epe": 0.8, "bad1": 0.4, "bad2": 0, "bad3": 0, "density": 3 / 5})
    mask = np.array([[True, True, True, True, False, True]])
    r = disparity_errors(pred, gt, valid_mask=mask, fill="nearest")
    # the mask limits scoring, not filling: pixel 3 still takes 13.5 -> errors 0 .5 .5 1.5
    assert r == pytest.approx({"epe": 2.5 / 4, "bad1": 0.25, "bad2": 0, "bad3": 0, "density": 2 / 4})
    assert np.array_equal(
        nearest_fill(np.array([[1.0, 0, 0, 0, 5]]), np.array([[1, 0, 0, 0, 1]], bool)), [[1, 1, 1, 5, 5]]
    )
    assert math.isnan(disparity_errors(np.full((1, 3), NAN), np.ones((1, 3)))["epe"])
    with pytest.raises(ValueError):
        disparity_errors(pred, gt, fill="bilinear")


def _sgbm(left, right, num_disp):
    s = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=5,
        P1=600,
        P2=2400,
        disp12MaxDiff=1,
        uniquenessRatio=5,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    d = s.compute(left, right).astype(np.float32) / 16.0
    d[d <= 0] = NAN
    return d


def test_read_pfm_middlebury_against_opencv(shared_data, tmp_path):
    """lapnav's PFM reader: same orientation and inf (unknown) pixels as OpenCV's, values as stored in pixels;
    OpenCV 5.1 divides them by the file's |scale| (1/255 here), which is why lapnav does not use it."""
    p = shared_data / "middlebury_motorcycle_q" / "disp0GT.pfm"
    ours, cv = read_pfm(p), cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    scale = abs(float(p.read_bytes().split(b"\n")[2]))
    assert ours.shape == cv.shape == (497, 741) and ours.dtype == np.float32
    assert np.array_equal(np.isinf(ours), np.isinf(cv)) and np.isinf(ours).sum() > 1000
    f = np.isfinite(ours)
    np.testing.assert_allclose(cv[f] * scale, ours[f], rtol=1e-5)
    assert 0 < np.nanmin(ours[f]) and np.max(ours[f]) < 80  # px: the quarter-size pair's search range
    (tmp_path / "x.pfm").write_bytes(b"P6\n1 1\n255\n\0\0\0")
    with pytest.raises(InputError, match="not a PFM"):
        read_pfm(tmp_path / "x.pfm")


@pytest.mark.parametrize(
    "pair,num_disp,ref",
    [
        ("scared_d1k2", 128, (0.350, 0.0029, 0.823, 0.458)),
        ("middlebury_motorcycle_q", 80, (0.657, 0.0298, 0.910, 0.988)),
    ],
)
def test_disparity_reproduces_reference_figures(shared_data, pair, num_disp, ref):
    d = shared_data / pair
    if pair == "scared_d1k2":
        import tifffile

        left, right = cv2.imread(str(d / "left.png")), cv2.imread(str(d / "right.png"))
        gt = np.squeeze(tifffile.imread(str(d / "disparity.tiff"))).astype(np.float32)
        valid = cv2.imread(str(d / "occlusion.png"), cv2.IMREAD_GRAYSCALE) != 128
    else:
        left, right = cv2.imread(str(d / "im0.png")), cv2.imread(str(d / "im1.png"))
        gt = read_pfm(d / "disp0GT.pfm")
        valid = cv2.imread(str(d / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255
    pred = _sgbm(left, right, num_disp)
    answered = disparity_errors(pred, gt, valid, fill=None)
    filled = disparity_errors(pred, gt, valid, fill="nearest")
    epe, bad3, density, epe_fill = ref
    assert answered["epe"] == pytest.approx(epe, abs=0.01)
    assert answered["bad3"] == pytest.approx(bad3, abs=0.001)
    assert answered["density"] == pytest.approx(density, abs=0.005)
    assert filled["epe"] == pytest.approx(epe_fill, abs=0.015)
    assert filled["density"] == answered["density"]
