"""Small random map directories' contents (MapData) for the map-writing tests."""

from __future__ import annotations

import numpy as np

from lapnav.camera import StereoCamera
from lapnav.mapdir import Keyframe, MapData


def small_map(n: int, seed: int = 0, kf: int = 2) -> MapData:
    rng = np.random.default_rng(seed)
    cam = StereoCamera.rectified(32, 24, 30.0, 30.0, 16, 12, 0.0043)
    kfs = [Keyframe(1.0 + i, np.eye(4), (rng.random((24, 32, 3)) * 255).astype(np.uint8)) for i in range(kf)]
    return MapData(
        cam,
        rng.random((n, 3)).astype(np.float32),
        np.tile([0, 0, -1.0], (n, 1)).astype(np.float32),
        (rng.random((n, 3)) * 255).astype(np.uint8),
        np.ones(n, np.float32),
        np.ones(n, np.float32),
        np.zeros(n, np.float32),
        kfs,
    )
