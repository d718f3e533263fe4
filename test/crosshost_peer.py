"""The camera side of test_crosshost: publishes a rectified stereo pair (camera_info + image_raw, each frame its
own content and stamp) and collects what rectify_node on the other "host" sends back on image_rect.

    python crosshost_peer.py SECONDS WANT   ->  prints one JSON line, exit 0 when WANT frames came back intact
Discovery comes from the environment, as for a node (lapnav_ros.discovery.apply before rclpy.init)."""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from lapnav_ros.discovery import apply


def main() -> int:
    seconds, want = float(sys.argv[1]), int(sys.argv[2])
    apply()
    import rclpy
    from sensor_msgs.msg import CameraInfo, Image

    import msg_adapters as ma
    from lapnav.camera import StereoCamera
    from lapnav_ros.qos import SENSOR_QOS

    cam = StereoCamera.rectified(96, 64, 80.0, 80.0, 47.5, 31.5, 0.004)
    rclpy.init()
    node = rclpy.create_node("crosshost_peer")
    pubs = {
        k: node.create_publisher(t, f"stereo/{k}", SENSOR_QOS)
        for k, t in (
            ("left/image_raw", Image),
            ("right/image_raw", Image),
            ("left/camera_info", CameraInfo),
            ("right/camera_info", CameraInfo),
        )
    }
    sent: dict[int, bytes] = {}
    back: dict[int, bool] = {}

    def on_rect(msg: Image) -> None:
        k = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if k in sent:
            back[k] = bytes(msg.data) == sent[k] and (msg.width, msg.height) == (cam.left.width, cam.left.height)

    node.create_subscription(Image, "stereo/left/image_rect", on_rect, SENSOR_QOS)
    rng = np.random.default_rng(7)
    t_end = time.monotonic() + seconds
    i = 0
    t_first = None
    while time.monotonic() < t_end and sum(back.values()) < want:
        i += 1
        stamp = 1.0 + 0.1 * i
        left = rng.integers(0, 256, (cam.left.height, cam.left.width, 3), dtype=np.uint8)
        right = np.roll(left, -3, axis=1)
        pubs["left/camera_info"].publish(ma.model_to_camera_info(cam.left, stamp))
        pubs["right/camera_info"].publish(ma.model_to_camera_info(cam.right, stamp))
        msg_l = ma.array_to_image(left, "rgb8", stamp, "left_camera_optical_frame")
        sent[msg_l.header.stamp.sec * 10**9 + msg_l.header.stamp.nanosec] = bytes(msg_l.data)
        pubs["left/image_raw"].publish(msg_l)
        pubs["right/image_raw"].publish(ma.array_to_image(right, "rgb8", stamp, "right_camera_optical_frame"))
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.02)
        if back and t_first is None:
            t_first = seconds - (t_end - time.monotonic())
    out = {
        "sent": len(sent),
        "back": len(back),
        "intact": int(sum(back.values())),
        "first_back_s": t_first,
        "profile": os.path.basename(os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE", "")),
        "range": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"),
        "peers": os.environ.get("ROS_STATIC_PEERS", ""),
    }
    print(json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0 if out["intact"] >= want else 1


if __name__ == "__main__":
    sys.exit(main())
