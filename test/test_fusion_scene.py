"""Tests of the analytic fusion test scene (helpers/fusion_scene.py) itself."""

from __future__ import annotations

import numpy as np

from helpers.fusion_scene import PLANE_Z, SPHERES, camera, raycast, surface_distance, surface_points, trajectory
from lapnav.geometry import make_T


def test_raycast_depth_matches_plane():
    cam = camera(64, 48)
    depth, img = raycast(cam, make_T(t=[0.03, 0.03, 0.0]))  # over the plane, away from the spheres
    assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
    np.testing.assert_allclose(depth[20:28, 28:36], PLANE_Z, rtol=1e-6)


def test_surface_distance_zero_on_hits():
    cam = camera(64, 48)
    T = trajectory(1)[0]
    depth, _ = raycast(cam, T)
    v, u = np.mgrid[0:48, 0:64]
    p = np.stack([(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, depth], -1).reshape(-1, 3)
    p = p[np.isfinite(p[:, 2])] @ T[:3, :3].T + T[:3, 3]
    assert surface_distance(p).max() < 1e-6


def test_surface_points_on_surface():
    pts = surface_points(0.002)
    on_plane = np.isclose(pts[:, 2], PLANE_Z)
    on_sphere = np.zeros(len(pts), bool)
    for c, r in SPHERES:
        on_sphere |= np.isclose(np.linalg.norm(pts - np.asarray(c), axis=1), r)
    assert np.all(on_plane | on_sphere)
