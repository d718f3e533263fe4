"""fusion_node: /stereo/depth + /stereo/left/image_rect + left camera_info -> surfel map and camera pose.

Publishes /lapnav/pose (PoseStamped, left optical in `map`), /lapnav/path, /lapnav/surfels (throttled);
serves /lapnav/save_map and /lapnav/reset (std_srvs/Trigger); autosaves the map directory periodically
(written atomically: a killed node leaves the last saved map readable).
"""
from __future__ import annotations

from pathlib import Path

from nav_msgs.msg import Path as PathMsg
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

import msg_adapters as ma
from lapnav.fusion import Fusion, FusionConfig
from lapnav.localization.database import publish_map
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
from lapnav_ros.sync import StampSynchronizer

from .camera_cache import CameraInfoCache
from lapnav.node_params import FusionNodeConfig


class FusionNode(LapnavNode):
    def __init__(self):
        super().__init__("fusion_node")
        self.cfg = self.declare_config(FusionConfig)
        self.node_cfg = self.declare_config(FusionNodeConfig)
        self.cams = CameraInfoCache(need_right=False, confirm=self.node_cfg.camera_change_messages,
                                    on_drop=self.drop, log=self.get_logger().info)
        self.fusion: Fusion | None = None
        self._cam_version = -1
        self.path = PathMsg()
        self.path.header.frame_id = "map"
        self.pub_pose = self.create_publisher(PoseStamped, "/lapnav/pose", RELIABLE_QOS)
        self.pub_path = self.create_publisher(PathMsg, "/lapnav/path", RELIABLE_QOS)
        self.pub_surfels = self.create_publisher(PointCloud2, "/lapnav/surfels", RELIABLE_QOS)
        self.sync = StampSynchronizer(2, slop=self.node_cfg.sync_slop, queue=3,
                                      callback=self.guarded("depth frame", self.on_frame))
        self.create_subscription(Image, "/stereo/depth", lambda m: self.sync.add(0, m), SENSOR_QOS)
        self.create_subscription(Image, "/stereo/left/image_rect", lambda m: self.sync.add(1, m), SENSOR_QOS)
        self.create_subscription(CameraInfo, "/stereo/left/camera_info", self.cams.set_left, SENSOR_QOS)
        self.create_service(Trigger, "/lapnav/save_map", self.on_save)
        self.create_service(Trigger, "/lapnav/reset", self.on_reset)
        if self.node_cfg.autosave_period > 0:
            self.create_timer(self.node_cfg.autosave_period, self.guarded("autosave", self.autosave))
        if self.node_cfg.surfels_period > 0:
            self.create_timer(self.node_cfg.surfels_period, self.guarded("surfels", self.publish_surfels))
        self._dirty = False
        self.get_logger().info(f"fusion_node ready (map_dir={self.node_cfg.map_dir})")

    def on_frame(self, depth_msg: Image, image_msg: Image) -> None:
        cam = self.cams.camera()
        if cam is None:
            self.drop("depth frame", self.cams.missing())
            return
        if self.fusion is None or self.cams.version != self._cam_version:
            if self.fusion is not None:
                self.keep_previous_map()
            self.fusion = Fusion(self.cfg, cam.rectified_view())
            self._cam_version = self.cams.version
            self.path.poses = []
        if depth_msg.encoding != "32FC1":
            self.drop("depth frame", f"depth encoding {depth_msg.encoding!r}, expected 32FC1 (metres)")
            return
        depth = ma.image_to_array(depth_msg)
        image = ma.image_to_rgb(image_msg)
        if depth.shape != image.shape[:2] or depth.shape != (cam.height, cam.width):
            self.drop("depth frame", f"depth {depth.shape}, image {image.shape[:2]} and camera "
                      f"{(cam.height, cam.width)} sizes differ")
            return
        stamp = ma.stamp_to_sec(depth_msg.header.stamp)
        res = self.fusion.process(depth, image, stamp)
        if not res.tracked:
            self.drop("depth frame", f"not fused ({res.status})")
            return
        self._dirty = self._dirty or res.fused
        pose = ma.matrix_to_pose_stamped(res.T_map_cam, depth_msg.header.stamp, "map")
        self.pub_pose.publish(pose)
        self.path.header.stamp = depth_msg.header.stamp
        self.path.poses.append(pose)
        self.pub_path.publish(self.path)

    def publish_surfels(self) -> None:
        if self.fusion is None or self.pub_surfels.get_subscription_count() == 0:
            return
        s = self.fusion.surfel_arrays(min_confidence=self.node_cfg.surfels_min_confidence or None)
        self.pub_surfels.publish(ma.xyz_to_pointcloud(
            s["positions"], s["colors"], self.get_clock().now().to_msg(), "map",
            normal=s["normals"], radius=s["radius"], confidence=s["confidence"]))

    def save(self, path=None) -> Path:
        """Write the map (with its localization database, see save_database) atomically to ``path`` (map_dir)."""
        if self.fusion is None:
            raise RuntimeError("nothing to save: no frame fused yet")
        return publish_map(path or self.node_cfg.map_dir, self.fusion.to_map_data(), with_database=self.node_cfg.save_database)

    def keep_previous_map(self) -> None:
        """A confirmed camera change: the map so far is saved under its own name before a new one starts."""
        from lapnav.mapdir import archive_path
        msg = f"{self.cams.last_change}: a new map starts (saved to {self.node_cfg.map_dir})"
        if self.fusion.num_surfels > 0:
            dest = self.save(archive_path(self.node_cfg.map_dir, f"camera{self._cam_version}"))
            msg += f"; the previous map ({self.fusion.num_surfels} surfels) is kept in {dest}"
        self.get_logger().warning(msg)

    def autosave(self) -> None:
        if self._dirty and self.fusion is not None:
            self.save()
            self._dirty = False

    def on_save(self, req, resp):
        try:
            path = self.save()
            self._dirty = False
            resp.success, resp.message = True, f"map saved to {path} ({self.fusion.num_surfels} surfels)"
        except Exception as e:  # noqa: BLE001 - the service reports, the node keeps running
            resp.success, resp.message = False, f"save failed: {e}"
        self.get_logger().info(resp.message)
        return resp

    def on_reset(self, req, resp):
        if self.fusion is not None:
            self.fusion.reset()
        self.path.poses = []
        resp.success, resp.message = True, "map and trajectory reset"
        self.get_logger().info(resp.message)
        return resp

    def close(self) -> None:
        self.autosave() if self.node_cfg.autosave_period > 0 else None


def main(args=None):
    return run_node(FusionNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
