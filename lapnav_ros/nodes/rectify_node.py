"""rectify_node: /stereo/{left,right}/image_raw + camera_info -> /stereo/{left,right}/image_rect.

Maps are computed once per calibration (lapnav.stereo.rectify.Rectifier caches them). An already rectified pair
(D=0, R=I) passes through: each image's serialized bytes are forwarded as they came (the images are subscribed
raw, so nothing is deserialised, converted or copied in Python). Otherwise a worker thread rectifies the newest
complete pair (older pairs still waiting are dropped and counted on /diagnostics). A camera at least twice as wide
as ``publish_width`` (default 640) is published decimated by the integer k = floor(width / publish_width) (area
average; 1280x1024 -> 640x512, a quarter of the bytes for every node downstream): camera_info stays the camera's,
and depth_node and fusion_node find k from the image size.
"""

from __future__ import annotations

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image

import msg_adapters as ma
from lapnav.stereo.rectify import Rectifier, RectifyConfig
from lapnav.working_resolution import resize_frame, working_size
from lapnav_ros.diagnostics import OK
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.node_params import RectifyNodeConfig
from lapnav_ros.qos import SENSOR_QOS
from lapnav_ros.sync import StampSynchronizer

from .camera_cache import CameraInfoCache


class RectifyNode(LapnavNode):
    def __init__(self):
        super().__init__("rectify_node")
        self.node_cfg = self.declare_config(RectifyNodeConfig)
        self.use_opencv_threads(self.node_cfg.opencv_threads)
        self.rectifier = Rectifier(self.declare_config(RectifyConfig))
        self.cams = CameraInfoCache(need_right=True, on_drop=self.drop, log=self.get_logger().info)
        self.pub_l = self.create_publisher(Image, "stereo/left/image_rect", SENSOR_QOS)
        self.pub_r = self.create_publisher(Image, "stereo/right/image_rect", SENSOR_QOS)
        self.worker = self.newest_worker("stereo pair", self.rectify_pair)
        self.sync = StampSynchronizer(
            2,
            slop=self.node_cfg.sync_slop,
            queue=8,
            window=self.node_cfg.sync_window,
            callback=self.guarded("stereo pair", self.on_pair),
        )
        self._pub = (self.pub_l, self.pub_r)
        for i, side in enumerate(("left", "right")):
            topic = f"stereo/{side}/image_raw"
            self.create_subscription(
                Image, topic, self._on_image(i, topic, self.synced_input(self.sync, i, topic)), SENSOR_QOS, raw=True
            )
        self.create_subscription(CameraInfo, "stereo/left/camera_info", self.cams.set_left, SENSOR_QOS)
        self.create_subscription(CameraInfo, "stereo/right/camera_info", self.cams.set_right, SENSOR_QOS)
        self.start_diagnostics(self.node_cfg.diagnostics_period)
        self.get_logger().info("rectify_node ready")

    def _on_image(self, i: int, topic: str, synced):
        """Raw (serialized) image callback: forwarded as is when the camera is already rectified, otherwise
        deserialised and paired with its partner for rectification."""
        topic = self.resolve_topic_name(topic)

        def cb(data: bytes):
            cam = self.guarded("image", self.cams.camera)()
            if cam is not None and cam.is_rectified and self._size(cam) == (cam.width, cam.height):
                self.stats.received(topic)
                self._pub[i].publish(data)
                if i == 0:
                    self.stats.processed(0.0, 0.0)
                    self.stats.set_state(OK, "pass-through (camera already rectified)")
                return
            synced(deserialize_message(data, Image))

        return self.guarded("image", cb)

    def on_pair(self, left_msg: Image, right_msg: Image) -> None:
        cam = self.cams.camera()
        if cam is None:
            self.drop("stereo pair", self.cams.missing(), "no_camera_info")
            return
        if cam.is_rectified and self._size(cam) == (cam.width, cam.height):
            # the calibration just arrived: forward this pair, the next ones go raw
            self.pub_l.publish(left_msg)
            self.pub_r.publish(right_msg)
            return
        self.worker.submit(left_msg, right_msg, cam)

    def _size(self, cam) -> tuple[int, int]:
        """(width, height) image_rect is published at (publish_width: the camera's decimated by an integer k)."""
        return working_size(cam.width, cam.height, self.node_cfg.publish_width)

    def rectify_pair(self, left_msg: Image, right_msg: Image, cam) -> None:
        left, right = ma.image_to_array(left_msg), ma.image_to_array(right_msg)
        lr, rr, _ = self.rectifier.rectify(left, right, cam)  # checks the sizes; an identity passes as it is
        size = self._size(cam)
        if size != (cam.width, cam.height):  # published at the working size: area average over k x k blocks
            lr, rr = resize_frame(None, lr, size)[1], resize_frame(None, rr, size)[1]
        self.pub_l.publish(ma.array_to_image(lr, left_msg.encoding, left_msg.header.stamp, left_msg.header.frame_id))
        self.pub_r.publish(ma.array_to_image(rr, right_msg.encoding, right_msg.header.stamp, right_msg.header.frame_id))
        what = "decimating" if cam.is_rectified else "rectifying"
        self.stats.set_state(OK, what if size == (cam.width, cam.height) else f"{what} to {size[0]}x{size[1]}")


def main(args=None):
    return run_node(RectifyNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
