"""Rectifier: distortion + rotation round trip, pass-through without copy, remap-table cache, bad input."""

import cv2
import numpy as np
import pytest

from lapnav.camera import StereoCamera
from lapnav.errors import InputError
from lapnav.stereo.rectify import Rectifier, RectifyConfig

W, H = 320, 256


def _rig(k1=-0.25, yaw_deg=1.5):
    M1 = np.array([[300.0, 0, 158], [0, 302, 131], [0, 0, 1]])
    M2 = np.array([[305.0, 0, 163], [0, 303, 126], [0, 0, 1]])
    D1 = np.array([k1, 0.08, 0.001, -0.0005, 0.0])
    D2 = np.array([k1 * 0.9, 0.06, -0.001, 0.0008, 0.0])
    R = cv2.Rodrigues(np.deg2rad([0.8, yaw_deg, -0.6]))[0]
    T = np.array([-0.005, 0.0002, 0.0001])
    return StereoCamera.from_calibration(M1, D1, M2, D2, R, T, (W, H))


def _texture(seed=1):
    rng = np.random.default_rng(seed)
    im = rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(im, (W, H), interpolation=cv2.INTER_CUBIC), (0, 0), 2.0)


def _raw_from_rectified(rect_img, cam_model):
    """The raw (distorted, unrotated) image whose rectification is ``rect_img``: every raw pixel looks up
    where it lands in the rectified view (cv2.undistortPoints with the rectification R and P)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    pts = np.stack([xs.ravel(), ys.ravel()], 1)[:, None, :]
    rect = cv2.undistortPoints(pts, cam_model.K, cam_model.D, R=cam_model.R, P=cam_model.P).reshape(H, W, 2)
    return cv2.remap(
        rect_img,
        rect[..., 0].astype(np.float32),
        rect[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
    )


def test_round_trip_distortion_and_rotation():
    cam = _rig()
    assert not cam.is_rectified
    tex_l, tex_r = _texture(1), _texture(2)
    raw_l, raw_r = _raw_from_rectified(tex_l, cam.left), _raw_from_rectified(tex_r, cam.right)
    assert np.abs(raw_l.astype(float) - tex_l).mean() > 10  # the warp is far from the identity
    rl, rr, rcam = Rectifier().rectify(raw_l, raw_r, cam)
    assert rl.shape == raw_l.shape and rl.dtype == np.uint8
    inner = (slice(40, H - 40), slice(50, W - 50))  # away from the border the warp leaves empty
    for got, want in ((rl, tex_l), (rr, tex_r)):
        err = np.abs(got[inner].astype(float) - want[inner].astype(float))
        assert err.mean() < 2.0, err.mean()
        assert np.percentile(err, 99) < 10
    # the rectified camera: D = 0, R = I, K = P[:3,:3], baseline kept
    for c in (rcam.left, rcam.right):
        assert np.allclose(c.D, 0) and np.allclose(c.R, np.eye(3)) and np.allclose(c.K, c.P[:3, :3])
    assert rcam.is_rectified
    assert rcam.baseline == pytest.approx(np.linalg.norm([-0.005, 0.0002, 0.0001]), rel=1e-6)
    assert rcam.fx == pytest.approx(cam.fx)


def test_pass_through_without_copy():
    cam = StereoCamera.rectified(W, H, 300, 300, W / 2, H / 2, 0.004)
    a, b = _texture(3), _texture(4)
    r = Rectifier()
    la, lb, c = r.rectify(a, b, cam)
    assert la is a and lb is b
    assert c.is_rectified and c.baseline == pytest.approx(0.004)
    assert r.misses == 0  # no tables built for a rectified pair


def test_cache_hit_per_calibration():
    r = Rectifier(RectifyConfig(cache_size=2))
    cam, img = _rig(), _texture(5)
    first = r.rectify(img, img, cam)
    again = r.rectify(img, img, _rig())  # equal calibration, new objects: cache hit
    assert (r.misses, r.hits) == (1, 1)
    assert np.array_equal(first[0], again[0])
    r.rectify(img, img, _rig(k1=-0.2))  # another calibration: new tables
    assert (r.misses, r.hits) == (2, 1)
    r.rectify(img, img, _rig(yaw_deg=0.5))
    r.rectify(img, img, cam)  # evicted by cache_size=2
    assert r.misses == 4


def test_bad_input():
    r = Rectifier()
    cam, img = _rig(), _texture(6)
    with pytest.raises(InputError, match="right camera_info"):
        r.rectify(img, img, StereoCamera(cam.left, None))
    with pytest.raises(InputError, match="camera_info says"):
        r.rectify(img[:-2], img[:-2], cam)
    with pytest.raises(InputError, match="differ"):
        r.rectify(img, img[..., 0], cam)
    with pytest.raises(ValueError):  # load_config turns it into InputError
        RectifyConfig(interpolation="bicubic-ish")


def test_rectify_real_chessboard_pairs(shared_data):
    """Calibrate the 13 real chessboard pairs of shared/data (cv2.stereoCalibrate), rectify them with the
    Rectifier: corresponding corners then lie on the same row (epipolar lines horizontal)."""
    folder = shared_data / "chessboard_stereo"
    pattern = (9, 6)
    obj = np.zeros((54, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 0.025
    pairs, pts_l, pts_r = [], [], []
    for lp in sorted(folder.glob("left*.jpg")):
        rp = folder / lp.name.replace("left", "right")
        gl, gr = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        ok_l, cl = cv2.findChessboardCorners(gl, pattern)
        ok_r, cr = cv2.findChessboardCorners(gr, pattern)
        if not (ok_l and ok_r):
            continue
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
        pts_l.append(cv2.cornerSubPix(gl, cl, (11, 11), (-1, -1), crit))
        pts_r.append(cv2.cornerSubPix(gr, cr, (11, 11), (-1, -1), crit))
        pairs.append((gl, gr))
    assert len(pairs) >= 10
    h, w = pairs[0][0].shape
    objs = [obj] * len(pairs)
    _, M1, D1, _, _ = cv2.calibrateCamera(objs, pts_l, (w, h), None, None)
    _, M2, D2, _, _ = cv2.calibrateCamera(objs, pts_r, (w, h), None, None)
    rms, M1, D1, M2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs, pts_l, pts_r, M1, D1, M2, D2, (w, h), flags=cv2.CALIB_FIX_INTRINSIC
    )
    assert rms < 1.0
    cam = StereoCamera.from_calibration(M1, D1, M2, D2, R, T, (w, h))
    rect = Rectifier()
    dy_raw, dy_rect = [], []
    for (gl, gr), cl, cr in zip(pairs[:4], pts_l, pts_r):
        rl, rr, rcam = rect.rectify(gl, gr, cam)
        ok_l, ql = cv2.findChessboardCorners(rl, pattern)
        ok_r, qr = cv2.findChessboardCorners(rr, pattern)
        if ok_l and ok_r:
            dy_rect.append(np.abs(ql.reshape(-1, 2)[:, 1] - qr.reshape(-1, 2)[:, 1]))
            dy_raw.append(np.abs(cl.reshape(-1, 2)[:, 1] - cr.reshape(-1, 2)[:, 1]))
    assert len(dy_rect) >= 3 and rect.misses == 1 and rect.hits == 3
    print("median |dy| raw", np.median(np.concatenate(dy_raw)), "rectified", np.median(np.concatenate(dy_rect)))
    assert np.median(np.concatenate(dy_rect)) < 0.5  # rows agree to sub-pixel
    assert np.median(np.concatenate(dy_rect)) < 0.3 * np.median(np.concatenate(dy_raw))
    assert rcam.baseline == pytest.approx(float(np.linalg.norm(T)), rel=1e-6)
