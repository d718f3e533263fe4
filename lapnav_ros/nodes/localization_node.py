"""localization_node: serves /localize (lapnav_interfaces/srv/Localize) against a map directory;
/lapnav/reload_map (std_srvs/Trigger) reloads it. A bad request gets success=false and a message; the node
keeps serving. A map with segments (MAP_DIR/segments/<k>/, written by fusion after a lasting loss) is searched
whole: the map first, then each segment; a pose found in segment k is answered in frame ``map_<k>``
(lapnav.localization.segments).

A reload swaps maps only after the new one loaded and validated: a failed reload (missing or corrupt map) keeps
serving the previous map and says why. Loading is consistent under a concurrent save of the same directory
(lapnav.durable: the writer's swap and this reader's load exclude each other) and never writes the map."""

from __future__ import annotations

import time

import numpy as np
from std_srvs.srv import Trigger

import msg_adapters as ma
from lapnav.errors import LapnavError
from lapnav.localization import LocalizationConfig
from lapnav.localization.segments import SegmentedLocalizer
from lapnav_interfaces.srv import Localize
from lapnav_ros.diagnostics import OK, WARN
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.node_params import LocalizationNodeConfig


class LocalizationNode(LapnavNode):
    def __init__(self):
        super().__init__("localization_node")
        self.cfg = self.declare_config(LocalizationConfig)
        self.node_cfg = self.declare_config(LocalizationNodeConfig)
        self.localizer: SegmentedLocalizer | None = None
        self.load_error = "no map loaded yet"
        self.load()
        self.create_service(Localize, "localize", self.on_localize)
        self.create_service(Trigger, "lapnav/reload_map", self.on_reload)
        self.start_diagnostics(self.node_cfg.diagnostics_period)
        self.get_logger().info("localization_node ready")

    def load(self) -> bool:
        try:
            loc = SegmentedLocalizer.load(self.node_cfg.map_dir, self.cfg, log=self.get_logger().warning)
        except (LapnavError, OSError) as e:
            if self.localizer is None:
                self.load_error = f"no map loaded: {e}"
            else:
                self.load_error = f"reload failed, still serving the previous map: {e}"
            self.get_logger().warning(self.load_error)
            return False
        self.localizer = loc  # one assignment: /localize sees the old map or the new one
        self.load_error = ""
        segs = len(loc.localizers) - 1
        more = f"; {segs} more map segment(s), {loc.num_frames} frames in all" if segs else ""
        self.get_logger().info(f"map loaded from {self.node_cfg.map_dir} ({loc.db.num_frames} frames{more})")
        return True

    def on_reload(self, req, resp):
        resp.success = self.load()
        resp.message = "map reloaded" if resp.success else self.load_error
        return resp

    def on_localize(self, req, resp):
        t0 = time.perf_counter()
        resp.pose.header.frame_id = "map"
        resp.pose.header.stamp = req.image.header.stamp
        try:
            if self.localizer is None:
                raise LapnavError(self.load_error)
            if req.image.width == 0 or req.image.height == 0 or len(req.image.data) == 0:
                raise LapnavError("empty query image")
            image = ma.image_to_pixels(req.image)
            camera = None
            if np.any(np.asarray(req.camera_info.k)):
                camera = ma.stereo_from_infos(req.camera_info, None)
            mask = getattr(req, "mask", None)  # (an interfaces build from before the field: no mask)
            mask = ma.image_to_mono(mask) if mask is not None and mask.width and mask.height and mask.data else None
            res, frame = self.localizer.localize(image, camera, mask=mask)
            resp.success = bool(res.success)
            resp.num_inliers = int(res.num_inliers)
            resp.inlier_ratio = float(res.inlier_ratio)
            resp.message = res.message
            resp.coarse_ms = float(res.coarse_ms)
            resp.fine_ms = float(res.fine_ms)
            if res.success and res.T_map_cam is not None:
                resp.pose = ma.matrix_to_pose_stamped(res.T_map_cam, req.image.header.stamp, frame)
        except (LapnavError, ValueError) as e:
            resp.success, resp.message = False, str(e)
        except Exception as e:  # noqa: BLE001 - the service must keep serving
            resp.success, resp.message = False, f"internal error: {type(e).__name__}: {e}"
            self.get_logger().error(resp.message)
        resp.elapsed_ms = float((time.perf_counter() - t0) * 1e3)
        self.stats.received(self.resolve_service_name("localize"))
        self.stats.processed(0.0, resp.elapsed_ms)
        self.stats.set_state(
            OK if self.localizer is not None else WARN, "serving" if self.localizer is not None else self.load_error
        )
        if not resp.success:
            self.get_logger().info(f"/localize failed: {resp.message}")
        return resp


def main(args=None):
    return run_node(LocalizationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
