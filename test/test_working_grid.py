"""Frames on a decimated grid (rectify_node publish_width): lapnav.working_resolution.grid_factor /
grid_camera, and fusion given the camera's frames decimated by 2 tracks as it does given them at full size."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.fusion_scene import camera, raycast, trajectory
from lapnav.fusion import Fusion, FusionConfig
from lapnav.working_resolution import grid_camera, grid_factor, resize_frame, working_size


def test_grid_factor_is_the_integer_decimation_or_none():
    assert grid_factor((1280, 1024), (1280, 1024)) == 1
    assert grid_factor((1280, 1024), (640, 512)) == 2
    assert grid_factor((1280, 1024), (320, 256)) == 4
    assert grid_factor((1279, 1023), working_size(1279, 1023, 640)) == 1  # 1279 // 640 = 1: not decimated
    assert grid_factor((1919, 1079), working_size(1919, 1079, 640)) == 2  # floor sizes: 959 x 539
    assert grid_factor((1280, 1024), (640, 511)) is None  # not the same k in both directions
    assert grid_factor((1280, 1024), (700, 560)) is None  # no integer factor
    assert grid_factor((1280, 1024), (2560, 2048)) is None  # larger than the camera
    assert grid_factor((1280, 1024), (0, 0)) is None


def test_grid_camera_projects_like_the_decimated_image():
    full = camera(320, 256)
    grid = grid_camera(full, 160, 128)
    assert grid is not None and (grid.width, grid.height) == (160, 128)
    assert grid.baseline == pytest.approx(full.baseline)
    # a point's pixel on the grid = its full-size pixel mapped by OpenCV's resize convention
    X = np.array([0.004, -0.003, 0.07])
    u_full = full.fx * X[0] / X[2] + full.cx
    u_grid = grid.fx * X[0] / X[2] + grid.cx
    assert u_grid == pytest.approx((u_full + 0.5) * 0.5 - 0.5, abs=1e-9)
    assert grid_camera(full, 320, 256) is full
    assert grid_camera(full, 150, 128) is None


def _track(frames, cam):
    f = Fusion(FusionConfig(working_width=160, device="cpu"), cam)  # both work at 160 x 128
    poses = []
    for i, (d, im) in enumerate(frames):
        r = f.process(d, im, 0.05 * i)
        assert r.tracked, r.status
        poses.append(r.T_map_cam)
    return np.array(poses)


def test_fusion_tracks_a_decimated_grid_as_its_own_camera():
    """Fusion of the full camera (640 px, working at 160) given its frames decimated by 2 (the grid rectify_node
    publishes) tracks as a fusion of the decimated camera given them: the same working grid and camera, the same
    poses."""
    full = camera(640, 512)
    Ts = trajectory(8, "follow", seed=3)
    frames = [resize_frame(*raycast(full, T), (320, 256)) for T in Ts]
    on_full = _track(frames, full)  # decimated inputs, camera_info of the full size
    on_grid = _track(frames, grid_camera(full, 320, 256))
    np.testing.assert_allclose(on_full, on_grid, atol=1e-6)
    # and it is tracking, not only agreeing: within 0.5 mm of the truth (relative to the first frame)
    gt = [np.linalg.inv(Ts[0]) @ T for T in Ts]
    err = max(np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(on_full, gt, strict=True))
    assert err < 5e-4, err
