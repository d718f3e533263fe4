"""run-bag's outputs.mcap is a scene (Foxglove/RViz): /tf, /tf_static, camera_info, the rectified left image,
depth, poses and the surfel cloud; it opens with mcap and rosbags. trajectory_gt_tum.txt is the ground truth in
the estimate's (aligned) frame: the ATE recomputed from the two TUM files equals report.json's."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers.ros import lapnav

pytestmark = pytest.mark.timeout(600)

SCENE = {"/tf", "/tf_static", "/stereo/left/camera_info", "/stereo/right/camera_info", "/stereo/left/image_rect",
         "/stereo/depth", "/lapnav/pose", "/lapnav/path", "/lapnav/surfels"}


def read_tum(path):
    rows = np.loadtxt(path, comments="#", ndmin=2)
    return {round(r[0], 6): r[1:4] for r in rows}


def test_outputs_mcap_is_a_scene(sim_bag, tmp_path):
    pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs missing: scripts/setup.sh builds third_party/tf2_msgs")
    import msg_adapters as ma
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from lapnav_ros.bags import rclpy_class
    out = tmp_path / "run"
    r = lapnav(["run-bag", str(sim_bag), "-o", str(out)], tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    msgs: dict[str, list] = {}
    with open(out / "outputs.mcap", "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages(log_time_order=True):
            msgs.setdefault(channel.topic, []).append(deserialize_message(m.data, rclpy_class(schema.name)))
    assert SCENE <= set(msgs), SCENE - set(msgs)
    with AnyReader([out / "outputs.mcap"]) as rd:            # rosbags reads it too (its own CDR decoder)
        assert SCENE <= {c.topic for c in rd.connections}
        n_tf = sum(1 for c, _, raw in rd.messages(connections=[c for c in rd.connections if c.topic == "/tf"])
                   if rd.deserialize(raw, c.msgtype).transforms)
    poses = msgs["/lapnav/pose"]
    assert n_tf == len(msgs["/tf"]) == len(poses) == rep["trajectory"]["tracked_frames"]
    for p, t in zip(poses, msgs["/tf"]):
        (tr,) = t.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("map", "left_camera_optical_frame")
        assert tr.header.stamp == p.header.stamp
        np.testing.assert_allclose(ma.transform_stamped_to_matrix(tr), ma.pose_stamped_to_matrix(p), atol=1e-9)
    static = {(t.header.frame_id, t.child_frame_id): ma.transform_stamped_to_matrix(t)
              for m in msgs["/tf_static"] for t in m.transforms}
    manifest = json.loads((out / "map" / "manifest.json").read_text())
    np.testing.assert_allclose(static[("world", "map")], np.array(manifest["T_world_map"]), atol=1e-9)
    info = msgs["/stereo/right/camera_info"][0]
    baseline = -info.p[3] / info.p[0]
    np.testing.assert_allclose(static[("left_camera_optical_frame", "right_camera_optical_frame")][:3, 3],
                               [baseline, 0, 0], atol=1e-12)
    assert baseline == pytest.approx(0.0043)
    img = msgs["/stereo/left/image_rect"]
    assert 1 <= len(img) < len(poses) and (img[0].width, img[0].height) == (info.width, info.height)
    (cloud,) = msgs["/lapnav/surfels"]
    assert cloud.header.frame_id == "map" and cloud.width * cloud.height == manifest["surfels"]
    assert cloud.width * cloud.height > 1000
    # the ATE from the two TUM files, with no further alignment, is the report's
    est, gt = read_tum(out / "trajectory_tum.txt"), read_tum(out / "trajectory_gt_tum.txt")
    assert set(gt) == set(est)
    ate = np.sqrt(np.mean([np.sum((est[s] - gt[s]) ** 2) for s in est])) * 1e3
    assert ate == pytest.approx(rep["trajectory"]["ate_mm"], rel=1e-4, abs=1e-4)
    md = (out / "report.md").read_text()
    assert "Umeyama" in md and "trajectory_gt_tum.txt" in md
    # what run-bag delivers has the modes open()/mkdir() give (not mkstemp's 0600 / mkdtemp's 0700)
    import os
    um = os.umask(0o022)
    os.umask(um)
    for f in ("report.json", "report.md", "trajectory.png", "trajectory_tum.txt", "trajectory_gt_tum.txt",
              "outputs.mcap", "map/manifest.json"):
        assert (out / f).stat().st_mode & 0o777 == 0o666 & ~um, (f, oct((out / f).stat().st_mode))
    assert (out / "map").stat().st_mode & 0o777 == 0o777 & ~um
