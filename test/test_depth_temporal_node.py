"""depth_node with the ``temporal`` backend (lapnav.stereo.temporal): it publishes depth like any backend, and
fusion_node's lapnav/tracking saying lost makes it drop the temporal prior (the next pairs are searched in full)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.ros import RosTestNode, log_text, node_process
from helpers.stereo import node_camera, textured_pair

pytestmark = [pytest.mark.ros]

DROPPED = "tracking lost: the depth backend's temporal prior dropped"


def _tracking(stamp, state: str):
    import msg_adapters as ma

    return ma.make_diagnostics(stamp, "fusion_node: tracking", "/fusion_node", 2, f"{state}: test", {"state": state})


@pytest.mark.timeout(120)
def test_temporal_depth_node_drops_its_prior_when_tracking_is_lost(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image

    import msg_adapters as ma
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS

    left, right = textured_pair()
    cam = node_camera()
    ros = RosTestNode()
    try:
        depth = {}
        n = ros.node
        n.create_subscription(
            Image, "/stereo/depth", lambda m: depth.__setitem__(ma.stamp_to_sec(m.header.stamp), m), SENSOR_QOS
        )
        tracking = n.create_publisher(DiagnosticArray, "/lapnav/tracking", RELIABLE_QOS)
        pl, pr, il, ir = ros.stereo_publishers("image_rect")
        cmd = ["depth_node", "--ros-args", "-p", "backend:=temporal", "-p", "search_track:=false"]
        with node_process(cmd, tmp_path, "depth") as proc:
            assert ros.spin_until(lambda: pl.get_subscription_count() > 0, 60, proc), log_text(tmp_path, "depth")
            assert ros.spin_until(lambda: tracking.get_subscription_count() > 0, 10, proc)
            for _ in range(3):
                il.publish(ma.model_to_camera_info(cam.left, 1.0))
                ir.publish(ma.model_to_camera_info(cam.right, 1.0))
                ros.spin_until(lambda: False, 0.2)
            for stamp in (1.0, 1.1, 1.2):  # a full search, then propagated frames
                for _ in range(5):
                    pl.publish(ma.array_to_image(left, "rgb8", stamp, "l"))
                    pr.publish(ma.array_to_image(right, "rgb8", stamp, "r"))
                    if ros.spin_until(lambda s=stamp: s in depth, 10, proc):
                        break
                assert stamp in depth, log_text(tmp_path, "depth")[-3000:]
            d = ma.image_to_array(depth[1.2])
            assert np.isfinite(d).mean() > 0.3  # 12 px over f B = 0.602 px m: 5 cm
            assert np.nanmedian(np.abs(d - 140.0 * 0.0043 / 12)) < 1e-3
            assert DROPPED not in log_text(tmp_path, "depth")
            tracking.publish(_tracking(depth[1.2].header.stamp, "lost"))
            assert ros.spin_until(lambda: DROPPED in log_text(tmp_path, "depth"), 10, proc), log_text(
                tmp_path, "depth"
            )[-3000:]
    finally:
        ros.close()
