"""depth_node: rectified stereo pair + camera_info -> /stereo/depth (32FC1 metres, NaN invalid or below
min_confidence, REP 118), /stereo/confidence (32FC1 in [0, 1], same header), and, only while someone subscribes,
/stereo/disparity (DisparityImage) and /stereo/points2.

Backend and depth range come from params/depth.yaml (lapnav.stereo.config.DepthConfig). The subscription
callbacks only pair left and right by stamp; a worker thread computes depth for the newest complete pair, and a
pair that a newer one overtook while the stage was busy is dropped (counted on /diagnostics).

A backend with a temporal prior (``backend: temporal``, lapnav.stereo.temporal) also listens to fusion_node's
lapnav/tracking: while it says lost, the backend drops its prior, so the pairs after a loss are searched in full.

Instruments (``instrument_mask_topic``, "" = none): with a mask source each pair is matched with the mask of its
stamp (mono8, nonzero = instrument, aligned with the rectified left image at its size or an integer multiple,
binned: a pixel is masked when any of its block is), waited for up to MASK_WAIT_S (0.5 s, wall clock) after the
pair's depth is computed while the topic has a publisher. The masked pixels' depth is NaN and their confidence 0
(``nan_on_instruments``; false: published as measured, flagged by the mask alone), and stereo/instrument_mask
(mono8 255, the depth's header and size; all zero when nothing is masked) goes out just
before the confidence and depth. A pair whose mask does not come in time, or comes malformed, is published
unmasked and without stereo/instrument_mask, counted on /diagnostics (``no_mask``; a malformed mask also as
``invalid``) and logged: fusion_node then does not fuse it.

Computed masks (``compute_instrument_mask``: lapnav.instruments from the image, and its depth's nearness;
``detect_overlays``: a console's on-screen overlays, lapnav.instruments.overlay; ``static_mask``): every pair's
mask from its images alone goes out on its arrival, so that fusion_node's image-only tracking has the mask of
every image, the pairs the depth stage is too busy for included; the pair's depth comes with its full mask (the
nearness cue added; it starts from the arrival mask's appearance stage, kept for the EARLY_APPEARANCES newest
pairs) just before it, under the same stamp. With the computed mask, the tissue beside an instrument that the right
view sees only behind it (its right image's instruments, lapnav.instruments.occlusion; InstrumentMaskConfig
``right_occlusion``, on) gets NaN depth and confidence 0 whatever ``nan_on_instruments`` says: no match
exists there, and it is tissue, so it is not in the mask. A mask from ``instrument_mask_topic`` alone has no right
view: no such band. With ``instrument_mask_topic`` only the full mask is
published (it needs the topic's); fusion_node's image-only tracking then wants fusion_node's own
``instrument_mask_topic`` pointed at that topic too.
"""

from __future__ import annotations

import queue
import threading

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

import msg_adapters as ma
from lapnav.frames import as_rgb
from lapnav.fusion.frame import mask_on_grid, read_mask
from lapnav.geometry import backproject
from lapnav.instruments import InstrumentMasker, OverlayDetector
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator
from lapnav.stereo.search_window import SearchWindow
from lapnav.warmup import warm_depth
from lapnav.working_resolution import grid_camera
from lapnav_ros.diagnostics import OK
from lapnav_ros.instrument_masks import MASK_WAIT_S, MaskInbox, mask_array, mask_message
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.node_params import DepthNodeConfig
from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
from lapnav_ros.sync import StampSynchronizer, header_stamp_ns

from .camera_cache import CameraInfoCache

EARLY_APPEARANCES = 16  # arrival masks whose appearance stage is kept for their depth (~1 MB each at 640x512)


class DepthNode(LapnavNode):
    def __init__(self):
        super().__init__("depth_node")
        self.cfg = self.declare_config(DepthConfig)
        self.node_cfg = self.declare_config(DepthNodeConfig)
        self.use_opencv_threads(self.node_cfg.opencv_threads)
        c = self.cfg
        # one estimator (and matcher: an OpenCV matcher is not safe to share between threads) per worker, one
        # search window for the stream; made here, so that a bad backend is a start-up error
        self.window = SearchWindow(c.search_margin, c.search_refresh, c.search_edge_share) if c.search_track else None
        self._estimators: queue.SimpleQueue = queue.SimpleQueue()
        estimators = [DepthEstimator(self.cfg, window=self.window) for _ in range(self.node_cfg.workers)]
        for est in estimators:
            self._estimators.put(est)
        # a backend with a temporal prior (lapnav.stereo.temporal) searches in full after fusion lost the camera
        self._resettable = [e.backend for e in estimators if callable(getattr(e.backend, "reset", None))]
        self._tracking_lost = False
        if self._resettable:
            self.create_subscription(DiagnosticArray, "lapnav/tracking", self._on_tracking, RELIABLE_QOS)
        self.warm_up("depth stage", warm_depth, self.cfg)
        self.cams = CameraInfoCache(need_right=True, on_drop=self.drop, log=self.get_logger().info)
        self.pub_disp = self.create_publisher(DisparityImage, "stereo/disparity", RELIABLE_QOS)
        self.pub_depth = self.create_publisher(Image, "stereo/depth", SENSOR_QOS)
        self.pub_conf = self.create_publisher(Image, "stereo/confidence", SENSOR_QOS)
        self.pub_points = self.create_publisher(PointCloud2, "stereo/points2", SENSOR_QOS)
        self.masks, self.pub_mask, self._mask_topic = None, None, self.node_cfg.instrument_mask_topic
        self.static_mask = read_mask(self.node_cfg.static_mask) if self.node_cfg.static_mask else None
        self.masker = InstrumentMasker() if self.node_cfg.compute_instrument_mask else None
        self.overlays = OverlayDetector() if self.node_cfg.detect_overlays else None
        # stamp ns -> (the pair's overlays, the appearance stage of its image mask), found on its arrival: the
        # depth's full mask starts from them (a few pairs: the depth stage takes the newest)
        self._early: dict[int, tuple] = {}
        self._early_lock = threading.Lock()  # (written by the executor, read by the depth workers)
        if self._mask_topic or self.static_mask is not None or self.masker is not None or self.overlays is not None:
            self.pub_mask = self.create_publisher(Image, "stereo/instrument_mask", SENSOR_QOS)
        if self._mask_topic:
            self.masks = MaskInbox(keep=64, window=self.node_cfg.sync_window, slop=self.node_cfg.sync_slop)
            self.create_subscription(
                Image, self._mask_topic, self.count_input(self._mask_topic, self.masks.add), SENSOR_QOS
            )
        self.worker = self.newest_worker("stereo pair", self.on_pair, workers=self.node_cfg.workers)
        self.sync = StampSynchronizer(
            2, slop=self.node_cfg.sync_slop, queue=8, window=self.node_cfg.sync_window, callback=self._on_synced
        )
        for i, side in enumerate(("left", "right")):
            topic = f"stereo/{side}/image_rect"
            self.create_subscription(Image, topic, self.synced_input(self.sync, i, topic), SENSOR_QOS)
        self.create_subscription(CameraInfo, "stereo/left/camera_info", self.cams.set_left, SENSOR_QOS)
        self.create_subscription(CameraInfo, "stereo/right/camera_info", self.cams.set_right, SENSOR_QOS)
        self.start_diagnostics(self.node_cfg.diagnostics_period)
        masks = f", instrument masks from {self.resolve_topic_name(self._mask_topic)}" if self._mask_topic else ""
        self.get_logger().info(f"depth_node ready (backend={self.cfg.backend}, device={self.cfg.device}{masks})")

    def _on_tracking(self, msg: DiagnosticArray) -> None:
        """fusion_node's verdict on a depth frame: while its state is lost, every backend with a temporal prior
        drops it (the next pairs are searched in full, as after start-up), logged when the loss begins."""
        lost = any(kv.value == "lost" for st in msg.status for kv in st.values if kv.key == "state")
        if lost:
            for backend in self._resettable:
                backend.reset()
            if not self._tracking_lost:
                self.get_logger().info("tracking lost: the depth backend's temporal prior dropped, full search")
        self._tracking_lost = lost

    def _on_synced(self, left_msg: Image, right_msg: Image) -> None:
        """Every matched pair, on arrival: with computed masks or overlays, its image's mask goes out at once (so
        that fusion_node's image-only tracking has the mask of every image, the pairs the depth stage is too busy
        for included; the pair's depth comes with its full mask later), then the pair goes to the depth stage."""
        if self.masker is not None or self.overlays is not None:
            try:
                self._early_mask(left_msg, right_msg)
            except (ValueError, TypeError) as e:  # a malformed image: the depth stage drops it with the reason
                self.get_logger().debug(f"no early mask: {e}")
        self.worker.submit(left_msg, right_msg)

    def _early_mask(self, left_msg: Image, right_msg: Image) -> None:
        left = ma.image_to_pixels(left_msg)
        rgb = as_rgb(left)
        mask = overlays = appearance = None
        if self.overlays is not None:  # stateful: every pair once, in arrival order (this executor thread)
            mask = overlays = self.overlays.update(left, ma.image_to_pixels(right_msg))  # (RGB or grey alike)
        if self.masker is not None and not self._mask_topic:  # (with a topic: the full mask waits for its mask)
            res = self.masker.compute(rgb)  # the appearance alone (the depth's nearness comes with the depth)
            mask, appearance = (res.mask if mask is None else mask | res.mask), res.appearance
        if overlays is not None or appearance is not None:
            k = header_stamp_ns(left_msg)
            with self._early_lock:
                self._early[k] = (overlays, appearance)
                for old in [s for s in self._early if s < k - 2_000_000_000]:  # pairs the depth stage never took
                    del self._early[old]
                with_app = [s for s, (_, a) in self._early.items() if a is not None]  # (in arrival order)
                for old in with_app[:-EARLY_APPEARANCES]:  # bounded memory: an older pair's is computed again
                    ov = self._early[old][0]
                    if ov is None:
                        del self._early[old]
                    else:
                        self._early[old] = (ov, None)
        if self._mask_topic:  # the full mask needs the topic's, which depth_node waits for with the depth
            return
        if self.static_mask is not None:
            static = mask_on_grid(self.static_mask, (left_msg.width, left_msg.height))
            if static is not None:
                mask = static if mask is None else mask | static
        if mask is None:
            return
        frame = left_msg.header.frame_id or "left_camera_optical_frame"
        self.pub_mask.publish(mask_message(mask, left_msg.header.stamp, frame))

    def _instrument_mask(self, left_msg: Image, size: tuple[int, int]) -> np.ndarray | None:
        """The pair's mask (bool at ``size`` (W, H)), waited for up to MASK_WAIT_S while the topic has a
        publisher; None (counted and logged) when none came or it is malformed."""
        topic = self.resolve_topic_name(self._mask_topic)
        wait = MASK_WAIT_S if self.count_publishers(self._mask_topic) > 0 else 0.0
        msg = self.masks.get(header_stamp_ns(left_msg), wait)
        if msg is None:
            why = f"no instrument mask of its stamp within {wait:.1f} s on {topic}"
        else:
            try:
                return mask_array(msg, size)
            except ValueError as e:
                self.drop("instrument mask", f"{e} (on {topic})")  # invalid; the pair is counted as no_mask below
                why = f"its instrument mask on {topic} is malformed"
        self.drop("stereo pair", f"{why}: depth published unmasked, no stereo/instrument_mask", "no_mask")
        return None

    def on_pair(self, left_msg: Image, right_msg: Image) -> None:
        cam = self.cams.camera()
        if cam is None:
            self.drop("stereo pair", self.cams.missing(), "no_camera_info")
            return
        full = cam.rectified_view()
        # the camera's size, or its frames decimated by an integer factor (rectify_node publish_width): the depth
        # is computed and published on the images' own grid
        cam = grid_camera(full, left_msg.width, left_msg.height)
        if cam is None or (right_msg.width, right_msg.height) != (left_msg.width, left_msg.height):
            self.drop(
                "stereo pair",
                f"images {left_msg.width}x{left_msg.height} / {right_msg.width}x{right_msg.height} do not match "
                f"camera_info {full.width}x{full.height} (nor an integer decimation of it)",
            )
            return
        left, right = ma.image_to_pixels(left_msg), ma.image_to_pixels(right_msg)
        est = self._estimators.get()
        try:
            res = est.compute(left, right, cam)
        finally:
            self._estimators.put(est)
        stamp, frame = left_msg.header.stamp, left_msg.header.frame_id or "left_camera_optical_frame"
        depth = res.depth.astype(np.float32, copy=False)
        conf, disp = np.asarray(res.confidence, np.float32), res.disparity
        mask = None if self.masks is None else self._instrument_mask(left_msg, depth.shape[::-1])
        with self._early_lock:
            overlays, appearance = self._early.pop(header_stamp_ns(left_msg), (None, None))
        band = None
        if self.masker is not None and (mask is not None or self.masks is None):  # computed, in union
            rgb = as_rgb(left)
            computed = self.masker.compute(rgb, depth, cam, kind="depth", appearance=appearance).mask
            mask = computed if mask is None else mask | computed
            # the tissue the right view sees only behind an instrument: no measurement (lapnav.instruments.occlusion)
            band = self.masker.occluded(as_rgb(right), disp, mask)
        if band is not None:
            nan = np.float32(np.nan)
            depth, disp = np.where(band, nan, depth), np.where(band, nan, disp)
            conf = np.where(band, np.float32(0), conf)
        if self.static_mask is not None and (mask is not None or self.masks is None):
            try:  # (the camera's size, binned to the pair's grid)
                static = mask_on_grid(self.static_mask, depth.shape[::-1])
            except ValueError as e:
                self.drop("stereo pair", f"static_mask: {e}")
                return
            static = np.zeros(depth.shape, bool) if static is None else static
            mask = static if mask is None else mask | static
        if overlays is not None and overlays.shape == depth.shape and (mask is not None or self.masks is None):
            mask = overlays if mask is None else mask | overlays
        if mask is not None:  # no depth on an instrument; its mask first, so that it is there with the depth
            if self.node_cfg.nan_on_instruments:
                nan = np.float32(np.nan)
                depth, disp = np.where(mask, nan, depth), np.where(mask, nan, disp)
                conf = np.where(mask, np.float32(0), conf)
            self.pub_mask.publish(mask_message(mask, stamp, frame))
        self.pub_conf.publish(ma.array_to_image(conf, "32FC1", stamp, frame))
        self.pub_depth.publish(ma.array_to_image(depth, "32FC1", stamp, frame))
        if self.pub_disp.get_subscription_count() > 0:  # a frame-sized message nobody takes costs the stage
            self.pub_disp.publish(ma.array_to_disparity(disp, cam.fx, cam.baseline, res.d_min, res.d_max, stamp, frame))
        win = self.window
        values = (
            None
            if win is None
            else {
                "search_px": f"{res.d_min:.1f}-{res.d_max:.1f}",
                "search_full_frames": str(win.full_frames),
                "search_frames": str(win.frames),
                "search_resets": str(win.resets),
            }
        )
        self.stats.set_state(OK, f"depth {self.cfg.backend}", values)
        if self.pub_points.get_subscription_count() > 0:
            pts = backproject(depth, cam.K)
            ok = np.isfinite(pts[..., 2])
            rgb = left[ok] if left.ndim == 3 else np.repeat(left[ok][:, None], 3, 1)
            self.pub_points.publish(ma.xyz_to_pointcloud(pts[ok], rgb, stamp, frame))


def main(args=None):
    return run_node(DepthNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
