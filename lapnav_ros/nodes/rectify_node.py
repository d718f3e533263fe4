"""rectify_node: /stereo/{left,right}/image_raw + camera_info -> /stereo/{left,right}/image_rect.

Maps are computed once per calibration (lapnav.stereo.rectify.Rectifier caches them); an already rectified pair
(D=0, R=I) passes through unchanged.
"""
from __future__ import annotations

from sensor_msgs.msg import CameraInfo, Image

import msg_adapters as ma
from lapnav.stereo.rectify import Rectifier, RectifyConfig
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.qos import SENSOR_QOS
from lapnav_ros.sync import StampSynchronizer

from .camera_cache import CameraInfoCache
from lapnav.node_params import StereoNodeConfig


class RectifyNode(LapnavNode):
    def __init__(self):
        super().__init__("rectify_node")
        self.sync_slop = self.declare_config(StereoNodeConfig).sync_slop
        self.rectifier = Rectifier(self.declare_config(RectifyConfig))
        self.cams = CameraInfoCache(need_right=True)
        self.pub_l = self.create_publisher(Image, "/stereo/left/image_rect", SENSOR_QOS)
        self.pub_r = self.create_publisher(Image, "/stereo/right/image_rect", SENSOR_QOS)
        self.sync = StampSynchronizer(2, slop=self.sync_slop, queue=5, callback=self.guarded("stereo pair", self.on_pair))
        self.create_subscription(Image, "/stereo/left/image_raw", lambda m: self.sync.add(0, m), SENSOR_QOS)
        self.create_subscription(Image, "/stereo/right/image_raw", lambda m: self.sync.add(1, m), SENSOR_QOS)
        self.create_subscription(CameraInfo, "/stereo/left/camera_info", self.cams.set_left, SENSOR_QOS)
        self.create_subscription(CameraInfo, "/stereo/right/camera_info", self.cams.set_right, SENSOR_QOS)
        self.get_logger().info("rectify_node ready")

    def on_pair(self, left_msg: Image, right_msg: Image) -> None:
        cam = self.cams.camera()
        if cam is None:
            self.drop("stereo pair", self.cams.missing())
            return
        if cam.is_rectified:  # pass-through: forward the very same messages
            self.pub_l.publish(left_msg)
            self.pub_r.publish(right_msg)
            return
        left, right = ma.image_to_array(left_msg), ma.image_to_array(right_msg)
        lr, rr, _ = self.rectifier.rectify(left, right, cam)
        self.pub_l.publish(ma.array_to_image(lr, left_msg.encoding, left_msg.header.stamp, left_msg.header.frame_id))
        self.pub_r.publish(ma.array_to_image(rr, right_msg.encoding, right_msg.header.stamp, right_msg.header.frame_id))


def main(args=None):
    return run_node(RectifyNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
