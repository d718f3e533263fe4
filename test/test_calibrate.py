"""lapnav calibrate: real chessboard pairs (shared/data/chessboard_stereo) and a synthetic rig of known geometry."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from lapnav.calibration import board_points, calibrate_stereo, find_corners, parse_board, row_errors
from lapnav.datasets.calibration_io import load_stereo_camera, read_camera_info_pair, read_scared_calibration
from lapnav.errors import InputError
from lapnav_ros.cli.main import main


@pytest.fixture(scope="module")
def calibrated(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("calib")
    rc = main(
        [
            "calibrate",
            str(shared_data / "chessboard_stereo"),
            "-o",
            str(out),
            "--board",
            "9x6",
            "--square",
            "0.025",
            "--quiet",
        ]
    )
    assert rc == 0
    return out


def test_real_pairs_rms_and_outputs(calibrated):
    rep = json.loads((calibrated / "calibration.json").read_text())
    assert rep["rms_px"] < 1.0 and rep["rms_left_px"] < 1.0 and rep["rms_right_px"] < 1.0
    assert len(rep["pairs_used"]) == 13 and rep["pairs_rejected"] == []
    assert rep["image_size"] == [640, 480]
    for name in ("left.yaml", "right.yaml", "endoscope_calibration.yaml"):
        assert (calibrated / name).is_file()


def test_outputs_round_trip_into_stereo_camera(calibrated):
    rep = json.loads((calibrated / "calibration.json").read_text())
    pair = read_camera_info_pair(calibrated / "left.yaml", calibrated / "right.yaml")
    scared = load_stereo_camera(calibrated / "endoscope_calibration.yaml")  # size recorded in the file
    assert (pair.width, pair.height) == (640, 480) == (scared.width, scared.height)
    assert pair.baseline == pytest.approx(rep["baseline_m"], rel=1e-9)
    assert scared.baseline == pytest.approx(rep["baseline_m"], rel=1e-9)
    for a, b in ((pair.left, scared.left), (pair.right, scared.right)):
        np.testing.assert_allclose(a.K, b.K, rtol=1e-9)
        np.testing.assert_allclose(a.D, b.D, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-9)
    calib = read_scared_calibration(calibrated / "endoscope_calibration.yaml")
    np.testing.assert_allclose(calib.T, rep["T_m"], rtol=1e-12)  # mm on disk, metres in memory
    assert (calibrated / "endoscope_calibration.yaml").read_text().startswith("%YAML:1.0")
    assert not pair.is_rectified


def test_rectified_corners_share_rows(calibrated, shared_data):
    cam = read_camera_info_pair(calibrated / "left.yaml", calibrated / "right.yaml")
    maps = cam.rectify_maps()
    dys = []
    for i in ("01", "05", "09", "13"):
        rect = []
        for side, (mx, my) in zip(("left", "right"), maps):
            img = cv2.imread(str(shared_data / "chessboard_stereo" / f"{side}{i}.jpg"), cv2.IMREAD_GRAYSCALE)
            rect.append(find_corners(cv2.remap(img, mx, my, cv2.INTER_LINEAR), (9, 6)))
        assert rect[0] is not None and rect[1] is not None
        dys.append(rect[1][:, 1] - rect[0][:, 1])
        assert np.all(rect[0][:, 0] - rect[1][:, 0] > 0)  # positive disparity
    assert np.mean(np.abs(np.concatenate(dys))) < 0.5


def _synthetic_views(rng, K1, D1, K2, D2, R, T, board, square, size, n=14):
    obj = board_points(board, square).astype(np.float64)
    centre = obj.mean(axis=0)
    left, right = [], []
    while len(left) < n:
        rvec = rng.normal(0, 0.35, 3)
        Rb = cv2.Rodrigues(rvec)[0]
        t = np.array([rng.uniform(-0.015, 0.015), rng.uniform(-0.01, 0.01), rng.uniform(0.06, 0.11)])
        X = (obj - centre) @ Rb.T + t  # board in the left camera frame
        if np.any(X[:, 2] < 0.02):
            continue
        pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K1, D1)[0].reshape(-1, 2)
        pr = cv2.projectPoints(X @ R.T + T, np.zeros(3), np.zeros(3), K2, D2)[0].reshape(-1, 2)
        inside = all(np.all((p >= 5) & (p < np.array(size) - 5)) for p in (pl, pr))
        if inside:
            left.append(pl + rng.normal(0, 0.1, pl.shape))
            right.append(pr + rng.normal(0, 0.1, pr.shape))
    return left, right


def test_synthetic_known_rig_recovered():
    rng = np.random.default_rng(7)
    size, board, square = (640, 480), (9, 6), 0.004
    K1 = np.array([[520.0, 0, 322.0], [0, 518.0, 236.0], [0, 0, 1]])
    K2 = np.array([[525.0, 0, 316.0], [0, 523.0, 243.0], [0, 0, 1]])
    D1 = np.array([-0.25, 0.08, 0.0008, -0.0005, 0.0])
    D2 = np.array([-0.23, 0.06, -0.0006, 0.0004, 0.0])
    R = cv2.Rodrigues(np.array([0.01, -0.03, 0.005]))[0]
    T = np.array([-0.0055, 0.0001, 0.0002])  # 5.5 mm laparoscope baseline
    left, right = _synthetic_views(rng, K1, D1, K2, D2, R, T, board, square, size)
    res = calibrate_stereo(left, right, size, board, square)
    cam = res.camera()
    assert res.rms_stereo_px < 0.3
    assert cam.baseline == pytest.approx(np.linalg.norm(T), rel=0.01)
    np.testing.assert_allclose(res.calibration.T, T, atol=0.0002)
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(res.calibration.R @ R.T)[0])) < 0.2
    np.testing.assert_allclose(res.calibration.M1, K1, rtol=0.02, atol=2.0)
    dy = np.concatenate([row_errors(cam, a, b) for a, b in zip(left, right)])
    assert np.mean(np.abs(dy)) < 0.3


def test_bad_input(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "none"), "-o", str(tmp_path / "o")]) == 2
    assert "none" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path), "-o", str(tmp_path / "o"), "--board", "nine"]) == 2
    assert "board" in capsys.readouterr().err
    with pytest.raises(InputError):
        parse_board("1x6")
    blank = np.full((480, 640), 128, np.uint8)
    for name in ("left1.png", "right1.png", "left2.png", "right2.png"):
        cv2.imwrite(str(tmp_path / name), blank)
    assert main(["calibrate", str(tmp_path), "-o", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "found in both views of only 0" in err[0]


def test_left_right_subfolders(shared_data, tmp_path):
    from lapnav.calibration import calibrate_folder, find_pairs

    src = shared_data / "chessboard_stereo"
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        for p in sorted(src.glob(f"{side}0*.jpg")):
            (tmp_path / side / f"img{p.stem[-2:]}.jpg").write_bytes(p.read_bytes())
    pairs = find_pairs(tmp_path)
    assert [n for n, _l, _r in pairs] == [
        "img01",
        "img02",
        "img03",
        "img04",
        "img05",
        "img06",
        "img07",
        "img08",
        "img09",
    ]
    res, _cl, _cr = calibrate_folder(tmp_path, (9, 6), 0.025)
    assert res.rms_stereo_px < 1.0 and len(res.pairs_used) == 9
