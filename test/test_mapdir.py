"""The map directory is replaced atomically: a failed or interrupted write leaves the previous map whole."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.camera import StereoCamera
from lapnav.errors import MapFormatError
from lapnav.mapdir import Keyframe, MapData, building_directory, read_map, write_map


def small_map(n: int, seed: int = 0) -> MapData:
    rng = np.random.default_rng(seed)
    cam = StereoCamera.rectified(32, 24, 30.0, 30.0, 16, 12, 0.0043)
    kf = [Keyframe(1.0 + i, np.eye(4), (rng.random((24, 32, 3)) * 255).astype(np.uint8)) for i in range(2)]
    return MapData(
        cam,
        rng.random((n, 3)).astype(np.float32),
        np.tile([0, 0, -1.0], (n, 1)).astype(np.float32),
        (rng.random((n, 3)) * 255).astype(np.uint8),
        np.ones(n, np.float32),
        np.ones(n, np.float32),
        np.zeros(n, np.float32),
        kf,
    )


def test_round_trip_and_failed_rewrite_keeps_previous(tmp_path):
    path = tmp_path / "map"
    write_map(path, small_map(50))
    m = read_map(path)
    assert m.num_surfels == 50 and len(m.keyframes) == 2
    np.testing.assert_array_equal(m.keyframes[1].image, small_map(50).keyframes[1].image)
    with pytest.raises(RuntimeError):
        with building_directory(path) as tmp:
            (tmp / "manifest.json").write_text("{half written")
            raise RuntimeError("killed while writing")
    assert read_map(path).num_surfels == 50  # the previous map is untouched
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    write_map(path, small_map(80, seed=1))
    assert read_map(path).num_surfels == 80


def test_keyframe_masks_round_trip(tmp_path):
    """A keyframe's ignore mask (instruments when it was fused) is written beside its image and read back; a
    keyframe without one reads None; a mask file of another size is a clear error."""
    import cv2

    m = small_map(20)
    mask = np.zeros((24, 32), bool)
    mask[5:9, 3:30] = True
    m.keyframes[0].mask = mask
    path = write_map(tmp_path / "map", m)
    back = read_map(path)
    np.testing.assert_array_equal(back.keyframes[0].mask, mask)
    assert back.keyframes[1].mask is None
    cv2.imwrite(str(path / "keyframes" / "000000_mask.png"), np.zeros((12, 16), np.uint8))
    with pytest.raises(MapFormatError, match="000000_mask.png"):
        read_map(path)


def test_corrupt_or_foreign_map_is_a_clear_error(tmp_path):
    path = tmp_path / "map"
    write_map(path, small_map(10))
    (path / "manifest.json").write_text('{"format": "something-else", "version": 1}')
    with pytest.raises(MapFormatError, match="foreign"):
        read_map(path)
    with pytest.raises(MapFormatError, match="not a lapnav map"):
        read_map(tmp_path / "nothing")
