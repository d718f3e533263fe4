"""The rerun recording: written without a viewer, non-empty, and its entities readable back."""

import numpy as np

from lapnav.camera import StereoCamera
from lapnav.geometry import make_T


def _entities(path):
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).store()
    return set(store.schema().entity_paths()), store


def _fill(rec, n_frames=4):
    cam = StereoCamera.rectified(64, 48, 50.0, 50.0, 32.0, 24.0, 0.005)
    rec.log_camera(cam)
    rng = np.random.default_rng(0)
    for i in range(n_frames):
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        depth = np.full((48, 64), 0.06, np.float32)
        depth[:5] = np.nan
        T = make_T(t=[0.001 * i, 0, 0])
        rec.log_frame(i, 1.0 + 0.1 * i, rgb, depth=depth, T_map_cam=T if i != 2 else None, gt_T=T)
    pts = rng.normal(size=(500, 3)) * 0.01
    rec.log_map(pts, colors=rng.integers(0, 255, (500, 3)), normals=np.tile([0, 0, -1.0], (500, 1)))
    rec.log_gt_points(pts)
    rec.set_alignment(np.eye(4))
    rec.log_query(0, make_T(t=[0.001, 0, 0]), make_T(t=[0.001, 0, 0]), True)
    rec.log_query(1, None, make_T(t=[0.002, 0, 0]), False)


def test_rrd_written_and_readable(tmp_path):
    from lapnav.viz import RerunRecorder

    path = tmp_path / "run.rrd"
    with RerunRecorder(path) as rec:
        _fill(rec)
    assert path.stat().st_size > 10_000
    ents, store = _entities(path)
    for e in (
        "/map/camera",
        "/map/camera/left",
        "/map/camera/left/image",
        "/map/camera/left/depth",
        "/map/trajectory",
        "/map/surfels",
        "/map/surfels/normals",
        "/map/gt/points",
        "/map/gt/trajectory",
        "/map/queries",
        "/map/gt/queries",
        "/map/gt",
    ):
        assert e in ents, e
    rows = {}
    for line in str(store.summary()).splitlines():
        name, _, rest = line.partition(" rows=")
        rows[name] = rows.get(name, 0) + int(rest.split()[0])
    assert rows["/map/camera/left/image"] == 4 and rows["/map/camera/left/depth"] == 4
    assert rows["/map/camera"] == 3  # frame 2 had no pose
    assert rows["/map/gt/queries"] == 2 and rows["/map/queries"] == 1


def test_two_recorders_coexist(tmp_path):
    from lapnav.viz import RerunRecorder

    a, b = RerunRecorder(tmp_path / "a.rrd"), RerunRecorder(tmp_path / "b.rrd", app_id="other", jpeg_quality=None)
    a.log_frame(0, 0.0, np.zeros((8, 8, 3), np.uint8))
    b.log_map(np.zeros((3, 3)))
    a.close()
    b.close()
    b.close()
    ea, _ = _entities(tmp_path / "a.rrd")
    eb, _ = _entities(tmp_path / "b.rrd")
    assert "/map/camera/left/image" in ea and "/map/surfels" not in ea
    assert "/map/surfels" in eb and "/map/camera/left/image" not in eb
