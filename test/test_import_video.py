"""lapnav import-video (issue 30): stereo video as recorders write it -> input bag. A rendered flight written as a
side-by-side, a top-bottom and a two-file video comes back frame for frame (images within the codec's error,
stamps from the container, --start/--end/--step); the real SurgT da Vinci clip (../shared/data) imports with its
calibration and rectifies with rows that agree to <= 0.5 px; bad input is exit 2 naming the file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from helpers.ros import lapnav
from lapnav_ros.bags import read_messages

pytestmark = pytest.mark.ros

FPS = 10.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from lapnav.datasets.calibration_io import write_camera_info_yaml
    from lapnav.sim import SimConfig, simulate

    seq = simulate(SimConfig(width=320, height=256, frames=8, motion="follow", seed=2))
    d = tmp_path_factory.mktemp("video")
    write_camera_info_yaml(d / "left.yaml", seq.camera.left, "left")
    write_camera_info_yaml(d / "right.yaml", seq.camera.right, "right")
    frames = list(seq.frames)

    def write(name, views):
        h, w = views[0].shape[:2]
        vw = cv2.VideoWriter(str(d / name), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
        assert vw.isOpened()
        for v in views:
            vw.write(cv2.cvtColor(v, cv2.COLOR_RGB2BGR))
        vw.release()

    write("sbs.avi", [np.hstack([f.left, f.right]) for f in frames])
    write("tb.avi", [np.vstack([f.left, f.right]) for f in frames])
    write("l.avi", [f.left for f in frames])
    write("r.avi", [f.right for f in frames])
    return d, frames


def _bag_images(bag):
    import msg_adapters as ma

    out = {}
    for topic, t, msg in read_messages(bag, ["/stereo/left/image_raw", "/stereo/right/image_raw"]):
        out.setdefault(topic, []).append((t / 1e9, ma.image_to_rgb(msg)))
    return out


@pytest.mark.parametrize("layout", ["side-by-side", "top-bottom", "two-files"])
def test_every_layout_comes_back_frame_for_frame(flight, tmp_path, layout):
    d, frames = flight
    video = {"side-by-side": ["sbs.avi"], "top-bottom": ["tb.avi"], "two-files": ["l.avi", "r.avi"]}[layout]
    args = ["import-video", *[str(d / v) for v in video], "-o", str(tmp_path / "bag"), "--layout", layout]
    r = lapnav(args + ["--calibration", str(d / "left.yaml"), str(d / "right.yaml"), "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    got = _bag_images(tmp_path / "bag")
    left, right = got["/stereo/left/image_raw"], got["/stereo/right/image_raw"]
    assert len(left) == len(right) == len(frames)
    np.testing.assert_allclose([t for t, _ in left], np.arange(len(frames)) / FPS, atol=1e-3)
    for (_, a), (_, b), f in zip(left, right, frames, strict=True):
        assert np.mean(np.abs(a.astype(float) - f.left)) < 4.0  # MJPG's error, not another view or frame
        assert np.mean(np.abs(b.astype(float) - f.right)) < 4.0
    assert np.mean(np.abs(left[0][1].astype(float) - frames[1].left)) > np.mean(
        np.abs(left[0][1].astype(float) - frames[0].left)
    )


def test_range_and_step(flight, tmp_path):
    d, frames = flight
    args = ["import-video", str(d / "sbs.avi"), "-o", str(tmp_path / "bag"), "--start", "0.15", "--end", "0.65"]
    r = lapnav(
        args + ["--step", "2", "--calibration", str(d / "left.yaml"), str(d / "right.yaml"), "--quiet"], tmp_path
    )
    assert r.returncode == 0, r.stderr[-2000:]
    stamps = [t for t, _ in _bag_images(tmp_path / "bag")["/stereo/left/image_raw"]]
    np.testing.assert_allclose(stamps, [0.2, 0.4, 0.6], atol=1e-3)  # frames 2..6 of 0.15 <= t < 0.65, every 2nd


@pytest.mark.parametrize(
    "args,needle",
    [
        (["/nonexistent/v.mp4"], "/nonexistent/v.mp4: no such video file"),
        (["__DIR__/sbs.avi", "--layout", "two-files"], "takes 2 video files"),
        (["__DIR__/sbs.avi", "--step", "0"], "--step must be >= 1"),
        (["__DIR__/sbs.avi", "--calibration", "/nonexistent/c.yaml"], "/nonexistent/c.yaml: no such calibration"),
        (["__DIR__/left.yaml"], "left.yaml: not a video"),
    ],
)
def test_bad_input_is_exit_2_naming_the_file(flight, tmp_path, args, needle):
    d, _ = flight
    args = [a.replace("__DIR__", str(d)) for a in args]
    r = lapnav(["import-video", *args, "-o", str(tmp_path / "bag"), "--quiet"], tmp_path)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and needle in err[0], r.stderr[-2000:]
    assert not (tmp_path / "bag").exists()


def test_overlay_mask_goes_into_the_bag_and_run_bag_ignores_it(flight, tmp_path):
    """--overlay-mask: a recorder's fixed overlays (a status bar and a date stamp burned into both views) are
    stored rectified in the bag (overlay_mask.png) and run-bag ignores them in every frame: no depth there in the
    outputs; a mask of another size is exit 2 naming the file."""
    import json

    from lapnav.sim.overlays import burn_overlays
    from lapnav_ros.bags import read_messages as read

    d, frames = flight
    views, gt = [], None
    for f in frames:
        left, gt = burn_overlays(f.left, 0.0, warning=False)
        right, _ = burn_overlays(f.right, 0.0, warning=False)
        views.append(np.hstack([left, right]))
    h, w = views[0].shape[:2]
    vw = cv2.VideoWriter(str(tmp_path / "ov.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    for v in views:
        vw.write(cv2.cvtColor(v, cv2.COLOR_RGB2BGR))
    vw.release()
    cv2.imwrite(str(tmp_path / "ov.png"), np.where(gt, 255, 0).astype(np.uint8))
    calib = ["--calibration", str(d / "left.yaml"), str(d / "right.yaml")]
    bag = tmp_path / "bag"
    r = lapnav(
        [
            "import-video",
            str(tmp_path / "ov.avi"),
            "-o",
            str(bag),
            *calib,
            "--overlay-mask",
            str(tmp_path / "ov.png"),
            "--quiet",
        ],
        tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    stored = cv2.imread(str(bag / "overlay_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert stored[gt].all() and stored.mean() <= gt.mean() * 1.3  # rectified (here: nearly the identity)
    out = tmp_path / "run"
    r = lapnav(["run-bag", str(bag), "-o", str(out), "--no-rerun", "--quiet", "--detect-overlays"], tmp_path)
    assert r.returncode == 0 and "overlay_mask.png is ignored" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    pipeline = json.loads((out / "report.json").read_text())["config"]["pipeline"]
    assert pipeline["static_mask"].endswith("overlay_mask.png") and pipeline["detect_overlays"] is True
    import msg_adapters as ma

    depths = [ma.image_to_array(m) for _, _, m in read(out / "outputs.mcap", ["/stereo/depth"])]
    assert depths and all(np.isnan(dm[stored]).all() and np.isfinite(dm[~stored]).mean() > 0.5 for dm in depths)
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 10), np.uint8))
    r = lapnav(
        [
            "import-video",
            str(tmp_path / "ov.avi"),
            "-o",
            str(tmp_path / "bag2"),
            *calib,
            "--overlay-mask",
            str(tmp_path / "small.png"),
            "--quiet",
        ],
        tmp_path,
    )
    assert r.returncode == 2 and "small.png: overlay mask is 10x10" in r.stderr, r.stderr[-2000:]


def test_the_surgt_da_vinci_clip_rectifies(shared_data, tmp_path):
    """The real SurgT side-by-side mp4 (H.264, 2560x1024) with its SCARED-style calibration: 10 raw 1280x1024
    frames at 25 fps; rectified with the calibration, matched features lie on the same row to <= 0.5 px."""
    from lapnav.datasets.calibration_io import load_stereo_camera
    from lapnav.datasets.video import row_error
    from lapnav_ros.sequence import sequence_info

    src = shared_data / "surgt_davinci_1280x1024"
    r = lapnav(["import-video", str(src / "video.mp4"), "-o", str(tmp_path / "bag"), "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    info = sequence_info(tmp_path / "bag")
    assert info.num_frames == 10 and (info.camera.width, info.camera.height) == (1280, 1024)
    assert not info.camera.is_rectified  # raw, with the calibration's D, R, P: rectified downstream
    got = _bag_images(tmp_path / "bag")["/stereo/left/image_raw"]
    np.testing.assert_allclose([t for t, _ in got], np.arange(10) * 0.04, atol=1e-3)
    right = _bag_images(tmp_path / "bag")["/stereo/right/image_raw"]
    cam = load_stereo_camera([src / "calibration.yaml"], (1280, 1024))
    errs = [row_error(cam, got[i][1], right[i][1]) for i in (0, 9)]
    for dy, n in errs:
        assert n >= 50 and dy <= 0.5, errs
    assert "rectified rows agree to" in r.stdout
