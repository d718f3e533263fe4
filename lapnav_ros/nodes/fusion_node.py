"""fusion_node: /stereo/depth + /stereo/left/image_rect + left camera_info -> surfel map and camera pose.

Publishes /lapnav/pose (PoseStamped, left optical in `map`), /lapnav/path, /lapnav/surfels (throttled), /tf
(map -> left_camera_optical_frame per pose, same stamp) and /tf_static (left -> right optical from the
calibration; world -> map when the world_to_map parameter gives it); all names relative but /tf, /tf_static;
serves /lapnav/save_map and /lapnav/reset (std_srvs/Trigger); autosaves the map directory periodically
(written atomically: a killed node leaves the last saved map readable).

Live operation: a depth map is matched to its rectified image by stamp within ``sync_window`` seconds, however
late the depth comes; a worker thread fuses the newest matched frame and a frame overtaken while fusion was busy
is dropped (counted on /diagnostics, where the tracking state is reported too). With ``track_images`` a second
worker poses the newest rectified image at once from the image alone (Fusion.track_image: photometric alignment
against the last fused frame, checked), so that poses come at the camera's rate and do not wait for depth;
/lapnav/pose carries each stamp at most once and in stamp order (a depth frame's pose is published when no
newer pose is out; the path gets every fused pose). While tracking is lost no pose is published.

Instruments: the masks of ``instrument_mask_topic`` ("" = stereo/instrument_mask, depth_node's; mono8, nonzero =
instrument, the frame's stamp, the depth's size or an integer multiple) go to Fusion.process and
Fusion.track_image with the frame of their stamp. The rule for a frame without its mask: until a mask stream is
seen (a mask message has arrived, or the topic has a publisher) every frame is used unmasked; from then on (for
the node's lifetime) a depth frame or an image waits up to MASK_WAIT_S (0.5 s, wall clock) for the mask of its
stamp, and without a well-formed one (none came; another size or encoding: that mask is dropped as ``invalid``)
the depth frame is dropped as ``no_mask`` and the image is not posed from the image alone (``image_untracked``):
an instrument fused as tissue is worse than a missing frame.
"""

from __future__ import annotations

import re
import shutil
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.task import Future
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

import msg_adapters as ma
from lapnav import durable
from lapnav.errors import LapnavError
from lapnav.fusion import Check, Fusion, FusionConfig, State, Status, TrackResult
from lapnav.localization.database import publish_map
from lapnav.pipeline import read_segments, write_segments
from lapnav.tf_frames import T_left_right, parse_transform, segment_frame
from lapnav.warmup import warm_fusion, warm_fusion_at
from lapnav.working_resolution import grid_factor
from lapnav_ros.diagnostics import ERROR, OK, WARN
from lapnav_ros.instrument_masks import MASK_WAIT_S, MaskInbox, mask_array
from lapnav_ros.map_saver import MapSaver
from lapnav_ros.newest import NewestWorker
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.node_params import FusionNodeConfig, load_stage_config
from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
from lapnav_ros.sync import StampSynchronizer, header_stamp_ns
from lapnav_ros.tf import TfBroadcaster, tf_available

from .camera_cache import CameraInfoCache


class FusionNode(LapnavNode):
    def __init__(self):
        super().__init__("fusion_node")
        self.cfg = self.declare_config(FusionConfig)
        self.node_cfg = self.declare_config(FusionNodeConfig)
        self.use_opencv_threads(self.node_cfg.opencv_threads)
        self.cams = CameraInfoCache(
            need_right=False,
            confirm=self.node_cfg.camera_change_messages,
            on_drop=self.drop,
            log=self.get_logger().info,
        )
        self.warm_up("fusion stage", warm_fusion, self.cfg)
        self.fusion: Fusion | None = None
        self._map_camera = None  # the camera_info of the map being fused (what a saved map records as its camera)
        self._disk_map_ours = True  # the map in map_dir is this node's (continued or written by it)
        self._write_lock = threading.Lock()
        self.saver = MapSaver(
            self._autosave_write, self.get_logger().debug, self.get_logger().error, self.node_cfg.autosave_nice
        )
        self._lock = threading.RLock()  # the worker fuses while services/timers read or reset the map
        self._cam_version = -1
        self._prewarm: tuple[int, threading.Thread] | None = None  # (camera version, warm-up thread)
        self._last_stamp = None
        self._t_path = 0.0
        self.path = PathMsg()
        self.path.header.frame_id = self.node_cfg.map_frame
        self.tf = self._tf_setup()
        self.pub_pose = self.create_publisher(PoseStamped, "lapnav/pose", RELIABLE_QOS)
        self.pub_path = self.create_publisher(PathMsg, "lapnav/path", RELIABLE_QOS)
        self.pub_surfels = self.create_publisher(PointCloud2, "lapnav/surfels", RELIABLE_QOS)
        # one message per depth frame fusion decided on (header = its stamp): tracked or not and why; a frame
        # without a pose is known lost at once (run-bag --live lock-step moves on, a viewer draws the state)
        self.pub_tracking = self.create_publisher(DiagnosticArray, "lapnav/tracking", RELIABLE_QOS)
        self.worker = self.newest_worker("depth frame", self.on_frame)
        self.sync = StampSynchronizer(
            2, slop=self.node_cfg.sync_slop, queue=64, window=self.node_cfg.sync_window, callback=self.worker.submit
        )
        self._pub_lock = threading.Lock()  # the two workers publish poses: each stamp once, in stamp order
        self._last_pub_ns: int | None = None
        self.image_poses = 0  # images posed from the image alone
        self._untracked_logged = 0.0  # when the last "images without a pose" line was logged (throttled)
        self._untracked_why: Counter = Counter()  # why images got no pose from the image alone (logged at close)
        self.image_worker = None
        if self.node_cfg.track_images:
            self.image_worker = NewestWorker(
                self.guarded("image", self.on_image),
                name="fusion_node-image",
                on_stale=lambda: self.stats.dropped("stale_image"),
            )
            self._workers.append(self.image_worker)
        add_depth = self.synced_input(self.sync, 0, "stereo/depth")
        add_image = self.synced_input(self.sync, 1, "stereo/left/image_rect")

        self._t_in = {"image": None, "first_image": None, "depth": None, "pose": None}  # monotonic s of the last
        self._time_jump: tuple[float, str] | None = None
        self._track_msg = ""  # the last frame's tracking message (report_state)

        def on_depth_msg(msg):
            self._t_in["depth"] = time.monotonic()
            add_depth(msg)

        def on_image_msg(msg):
            self._t_in["image"] = time.monotonic()
            if self._t_in["first_image"] is None:
                self._t_in["first_image"] = self._t_in["image"]
            add_image(msg)
            if self.image_worker is not None:
                self.image_worker.submit(msg)

        self.create_subscription(Image, "stereo/depth", on_depth_msg, SENSOR_QOS)
        self.create_subscription(Image, "stereo/left/image_rect", on_image_msg, SENSOR_QOS)
        # confidence: by stamp, when a publisher exists (depth_node publishes it just before the depth)
        self._conf: dict[int, Image] = {}
        self._conf_cv = threading.Condition()
        if self.node_cfg.use_confidence:
            self.create_subscription(
                Image, "stereo/confidence", self.count_input("stereo/confidence", self._on_confidence), SENSOR_QOS
            )
        # instrument masks: by stamp, for the depth frames and the images (see the module doc for the rule)
        self._mask_topic = self.node_cfg.instrument_mask_topic or "stereo/instrument_mask"
        self.masks = MaskInbox(keep=64, window=self.node_cfg.sync_window, slop=self.node_cfg.sync_slop)
        self.create_subscription(
            Image, self._mask_topic, self.count_input(self._mask_topic, self.masks.add), SENSOR_QOS
        )
        self._state = None
        self.create_subscription(
            CameraInfo, "stereo/left/camera_info", self.guarded("camera_info", self._on_camera_info), SENSOR_QOS
        )
        # its own callback group: while its write runs (an async callback), the default group's callbacks (the
        # frames) go on; a second save_map waits for the first
        self.create_service(Trigger, "lapnav/save_map", self.on_save, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(Trigger, "lapnav/reset", self.on_reset)
        if self.node_cfg.autosave_period > 0:
            self.create_timer(self.node_cfg.autosave_period, self.guarded("autosave", self.autosave))
        if self.node_cfg.surfels_period > 0:
            # the map is copied out on the executor (under the fusion lock, ~5 ms for 10^5 surfels, at the node's
            # priority: a niced thread must not hold the lock the frames wait for); the cloud is built and published
            # on a thread of its own at the autosave's priority (its 5-20 ms no longer hold up the callbacks)
            build = self.guarded("surfels", self.publish_surfels)
            self._surfels_worker = NewestWorker(build, name="fusion_node-surfels", nice=self.node_cfg.autosave_nice)
            self._workers.append(self._surfels_worker)
            self.create_timer(self.node_cfg.surfels_period, self.guarded("surfels", self._surfels_due))
        self.start_diagnostics(self.node_cfg.diagnostics_period)
        self._dirty = False
        self.get_logger().info(f"fusion_node ready (map_dir={self.node_cfg.map_dir})")

    def _on_confidence(self, msg: Image) -> None:
        with self._conf_cv:
            self._conf[header_stamp_ns(msg)] = msg
            while len(self._conf) > 32:  # bounded: the oldest go first
                self._conf.pop(next(iter(self._conf)))
            self._conf_cv.notify_all()

    def _confidence_for(self, depth_msg: Image) -> Image | None:
        """The confidence of this depth's stamp; waits briefly when a confidence publisher exists (None when none
        does, or it did not come: the frame is then fused without it)."""
        if not self.node_cfg.use_confidence:
            return None
        k = header_stamp_ns(depth_msg)
        with self._conf_cv:
            if k not in self._conf and self.count_publishers("stereo/confidence") > 0:
                self._conf_cv.wait_for(lambda: k in self._conf, timeout=0.1)
            msg = self._conf.pop(k, None)
            for old in [s for s in self._conf if s < k]:
                del self._conf[old]
        return msg

    def _instrument_mask(self, msg: Image, size: tuple[int, int]):
        """(mask, None): the mask of ``msg``'s stamp (bool at ``size`` (W, H)), or (None, None) while no mask stream
        has been seen; (None, why): a mask stream is seen and this frame has no well-formed mask of its own (waited
        for up to MASK_WAIT_S): the frame must not be used."""
        inbox = self.masks
        if not inbox.seen and self.count_publishers(self._mask_topic) > 0:
            inbox.seen = True  # a mask source exists: from now on every frame needs its mask
        if not inbox.seen:
            return None, None
        topic = self.resolve_topic_name(self._mask_topic)
        m = inbox.get(header_stamp_ns(msg), MASK_WAIT_S)
        if m is None:
            return None, f"no instrument mask of its stamp within {MASK_WAIT_S:.1f} s on {topic}"
        try:
            return mask_array(m, size), None
        except ValueError as e:
            self.drop("instrument mask", f"{e} (on {topic})")  # invalid
            return None, f"its instrument mask on {topic} is malformed"

    def _on_camera_info(self, msg: CameraInfo) -> None:
        """The left camera_info; a new calibration starts fusion's warm-up at its size in the background, while
        the first depth of that camera is still being computed upstream."""
        self.cams.set_left(msg)
        cam, version = self.cams.camera(), self.cams.version
        if cam is None or version == self._cam_version or (self._prewarm and self._prewarm[0] == version):
            return
        t = threading.Thread(
            target=self.warm_up,
            args=("fusion at the camera's size", warm_fusion_at, self.cfg, cam.rectified_view()),
            name="fusion-prewarm",
            daemon=True,
        )
        self._prewarm = (version, t)
        t.start()

    def _warm_at_camera_size(self, cam) -> None:
        """The warm-up at the camera's size done: the background one for this calibration (waited for), or here."""
        pre = self._prewarm
        if pre is not None and pre[0] == self.cams.version:
            pre[1].join()
        else:
            self.warm_up("fusion at the camera's size", warm_fusion_at, self.cfg, cam.rectified_view())

    def on_image(self, msg: Image) -> None:
        """A rectified image, posed from the image alone against the map (no pose while there is no map or the
        checks fail: its depth, or a later frame, decides)."""
        fusion = self.fusion
        if fusion is None or self.cams.version != self._cam_version:
            return
        image = ma.image_to_rgb(msg)
        mask, why = self._instrument_mask(msg, (msg.width, msg.height))
        if why is not None:
            self._image_untracked("no instrument mask", f"not tracked: {why}")
            return
        res = fusion.track_image(image, ma.stamp_to_sec(msg.header.stamp), mask=mask)
        if not res.tracked:
            self._image_untracked(res.reason, res.message)
            return
        pose = ma.matrix_to_pose_stamped(res.T_map_cam, msg.header.stamp, self._frame_of(res))
        if self._publish_pose(pose, res.T_map_cam):
            self.image_poses += 1

    def _image_untracked(self, reason: str, message: str) -> None:
        """An image without a pose from the image alone: counted, its reason kept for the log at close."""
        self.stats.dropped("image_untracked")
        self._untracked_why[re.sub(r"\d+(\.\d+)?", "N", re.sub(r"\s*\(.*?\)", "", reason))] += 1
        now = time.monotonic()
        if now - self._untracked_logged >= 10.0:  # throttled: the count is on /diagnostics
            self._untracked_logged = now
            n = self.stats.drops["image_untracked"]
            self.get_logger().info(f"{n} image(s) not posed from the image alone so far (latest: {message})")

    def _time_jumped(self, jump: float) -> None:
        """The depth stamps went back by ``jump`` s: the map is kept, the tracker relocalizes in it
        (Fusion.rewind), poses start again from the new stamps; said on /diagnostics for a while."""
        why = f"stamps went back {jump:.1f} s: reset"
        with self._lock:
            self.fusion.rewind(why)
        with self._pub_lock:
            self._last_pub_ns = None
        self._time_jump = (time.monotonic(), why)
        self.stats.dropped("time_jump")
        self.get_logger().warning(f"{why} (time-dependent state cleared; relocalizing in the same map)")

    def publish_diagnostics(self) -> None:
        """/diagnostics, with what the last frame's state cannot tell (LapnavNode.publish_diagnostics): no pose for
        longer than pose_timeout while images arrive is WARN, and ERROR after twice that, with the reason (no
        depth for N s; the tracker's reason; frames dropped); a jump back in time for 5 s after it. No input (the
        camera stopped) is no fault of this node: its state stays the last frame's."""
        now = time.monotonic()
        t = self._t_in
        bound = self.node_cfg.pose_timeout
        if bound > 0 and t["image"] is not None and now - t["image"] <= bound:
            since = now - (t["pose"] if t["pose"] is not None else t["first_image"])
            if since > bound:
                if t["depth"] is None or now - t["depth"] > bound:
                    no_d = "ever" if t["depth"] is None else f"{now - t['depth']:.0f} s"
                    why = f"no depth for {no_d} (is depth_node running?)"
                elif self._state is State.LOST:
                    why = self._track_msg
                else:
                    why = f"depth frames arrive but are not fused ({self._track_msg or 'none processed yet'})"
                level = ERROR if since > 2 * bound else WARN
                self.stats.set_state(max(level, self.stats.level), f"no pose for {since:.0f} s: {why}")
        jump = self._time_jump
        if jump is not None and now - jump[0] < 5.0 and jump[1] not in self.stats.state:
            self.stats.set_state(max(WARN, self.stats.level), f"{jump[1]}; {self.stats.state}")
        super().publish_diagnostics()

    def _publish_pose(self, pose: PoseStamped, T_map_cam) -> bool:
        """/lapnav/pose and /tf when the pose's stamp is newer than every pose already out (else nothing: each
        stamp once, in stamp order); whether it went out."""
        stamp = pose.header.stamp
        k = header_stamp_ns(pose)
        with self._pub_lock:
            if self._last_pub_ns is not None and k <= self._last_pub_ns:
                return False
            self._last_pub_ns = k
            self._t_in["pose"] = time.monotonic()
            self.pub_pose.publish(pose)
            self._tf_pose(T_map_cam, stamp, pose.header.frame_id)
        return True

    def _frame_of(self, res) -> str:
        """The frame of a result's pose: map_frame for map segment 0, map_frame_<k> for segment k (lapnav.tf_frames;
        a merged segment's poses are in the one it joined)."""
        return segment_frame(res.segment, self.node_cfg.map_frame)

    def _segment_changed(self, res) -> None:
        """A new map segment started, or one was merged: the path starts again in the pose's frame; a merge puts
        the merged frame on /tf_static (map_k's place in the segment it joined)."""
        frame = self._frame_of(res)
        if res.merged is not None and self.tf is not None:
            into, T = self.fusion.segment_links[res.merged]
            self.tf.send_static(T, self._last_stamp, segment_frame(into, self.node_cfg.map_frame),
                                segment_frame(res.merged, self.node_cfg.map_frame))  # fmt: skip
        if res.status is Status.NEW_SEGMENT or res.merged is not None:
            self.get_logger().warning(res.message if res.merged is None else f"{res.relocalization}: poses in {frame}")
        self.path.poses = []
        self.path.header.frame_id = frame

    def on_frame(self, depth_msg: Image, image_msg: Image) -> None:
        cam = self.cams.camera()
        if cam is None:
            self.drop("depth frame", self.cams.missing(), "no_camera_info")
            return
        # overtaken by a newer depth already fused (depth workers may finish out of order): stale, not an error;
        # a camera change starts a new map, whose stamps may start again
        stamp = ma.stamp_to_sec(depth_msg.header.stamp)
        same_map = self.fusion is not None and self.cams.version == self._cam_version
        last = self.fusion.last_stamp if same_map else None
        if last is not None and stamp <= last:
            jump = last - stamp
            if not (self.node_cfg.time_jump_reset > 0 and jump >= self.node_cfg.time_jump_reset):
                self._stale("depth frame")
                return
            self._time_jumped(jump)  # a replay started again, a restarted clock: as tf2 does, start time afresh
        conf_msg = self._confidence_for(depth_msg)
        if depth_msg.encoding != "32FC1":
            self.drop("depth frame", f"depth encoding {depth_msg.encoding!r}, expected 32FC1 (metres)")
            return
        depth = ma.image_to_array(depth_msg)
        image = ma.image_to_rgb(image_msg)
        if depth.shape != image.shape[:2] or grid_factor((cam.width, cam.height), depth.shape[::-1]) is None:
            self.drop(
                "depth frame",
                f"depth {depth.shape}, image {image.shape[:2]} and camera {(cam.height, cam.width)} sizes differ "
                "(the images may be the camera's decimated by an integer factor, both alike)",
            )
            return
        conf = None
        if conf_msg is not None:
            if conf_msg.encoding != "32FC1":
                self.drop("depth frame", f"confidence encoding {conf_msg.encoding!r}, expected 32FC1 in [0, 1]")
                return
            conf = ma.image_to_array(conf_msg)
        mask, why = self._instrument_mask(depth_msg, depth.shape[::-1])
        self.masks.discard_before(header_stamp_ns(depth_msg))  # older frames are past (stamp order)
        if why is not None:
            self.drop("depth frame", f"not fused: {why}", "no_mask")
            self.publish_tracking(depth_msg.header.stamp, self._skipped(why))  # lock-step moves on at once
            return
        with self._lock:
            if self.fusion is None or self.cams.version != self._cam_version:
                first_camera = self.fusion is None
                if self.fusion is not None:
                    self.keep_previous_map()
                self.fusion = Fusion(self.cfg, cam.rectified_view())
                self._map_camera = cam  # the camera_info the map records (lapnav.mapdir)
                self._cam_version = self.cams.version
                self.path.poses = []
                with self._pub_lock:
                    self._last_pub_ns = None  # a new map: its stamps may start again
                # the first-time costs at the camera's size, before the map starts; when a newer frame came in
                # meanwhile this one is stale and the map starts on the newest (the first tracked frame then
                # follows the first one closely instead of ~0.3 s later)
                self._warm_at_camera_size(cam)
                if first_camera:
                    self._continue_saved_map()
                if self.worker.pending():
                    self._stale("depth frame")
                    return
            res = self.fusion.process(depth, image, stamp, confidence=conf, mask=mask)
            self._last_stamp = depth_msg.header.stamp
            if res.status is Status.RESTARTED:  # a young map lost the camera: a new map,
                self.path.poses = []  # a new path (its first pose: the origin)
                self.get_logger().warning(res.message)
            if res.status is Status.NEW_SEGMENT or res.merged is not None:  # map segments: another frame
                self._segment_changed(res)
        self.report_state(res)
        self.publish_tracking(depth_msg.header.stamp, res)
        if not res.tracked:
            self.drop("depth frame", f"not fused ({res.message})", "not_tracked")  # lost or skipped, not bad input
            return
        self._dirty = self._dirty or res.fused
        # published unless its image was posed already (or a newer one was): the path gets the fused pose
        pose = ma.matrix_to_pose_stamped(res.T_map_cam, depth_msg.header.stamp, self._frame_of(res))
        self._publish_pose(pose, res.T_map_cam)
        self.path.header.stamp = depth_msg.header.stamp
        self.path.poses.append(pose)
        cap = self.node_cfg.path_max_poses
        if cap > 0 and len(self.path.poses) > cap:  # bounded: the older half thinned to every second pose
            old = self.path.poses[: cap // 2]
            self.path.poses = old[::2] + self.path.poses[cap // 2 :]
        now = time.monotonic()
        if now - self._t_path >= self.node_cfg.path_period:  # the path grows: publish it throttled
            self._t_path = now
            self.pub_path.publish(self.path)

    def _skipped(self, why: str) -> TrackResult:
        """The verdict on a depth frame this node drops before fusion (no mask for it): skipped, with why."""
        f = self.fusion
        state, n = (f.state, f.num_surfels) if f is not None else (State.INITIALISING, 0)
        return TrackResult(0.0, np.eye(4), Status.SKIPPED, state, why, Check.INPUT, n)

    def publish_tracking(self, stamp, res) -> None:
        """/lapnav/tracking for one depth frame: level OK (tracked) / WARN (initialising, relocalized, skipped) /
        ERROR (lost), message = the frame's status, values: state, tracked, fused, surfels, photo_ncc,
        texture_peak (nan unless the texture check passed by its peak test, lapnav.fusion.model_check), residual,
        segment (the pose's frame: map, map_k), segment_verified, held (the pose is a still camera's held pose,
        lapnav.fusion.stillness) and hold_offset_mm (its distance from the tracker's estimate)."""
        state = res.state
        level = OK if res.tracked and state is State.TRACKING else (WARN if res.tracked else ERROR)
        self.pub_tracking.publish(
            ma.make_diagnostics(
                stamp,
                f"{self.get_name()}: tracking",
                self.get_fully_qualified_name(),
                level,
                res.message,
                {
                    "state": str(state),
                    "tracked": str(bool(res.tracked)).lower(),
                    "fused": str(bool(res.fused)).lower(),
                    "surfels": int(res.num_surfels),
                    "photo_ncc": f"{res.metrics.photo_ncc:.4f}",
                    "texture_peak": f"{res.metrics.texture_peak:.4f}",
                    "residual": f"{res.metrics.residual:.3e}",
                    "segment": self._frame_of(res),  # the frame of the pose (map segments: map_k)
                    "segment_verified": str(bool(res.segment_verified)).lower(),
                    "held": str(bool(res.held)).lower(),
                    "hold_offset_mm": f"{res.hold_offset * 1e3:.3f}",
                },
            )
        )

    def report_state(self, res) -> None:
        """Tracking state on /diagnostics (level, message, the checks' figures) and a log line when it changes."""
        state = res.state
        reason = res.reason or res.message
        level = {State.TRACKING: OK, State.INITIALISING: WARN, State.RELOCALIZED: WARN}.get(state, ERROR)
        if state is State.TRACKING and res.tracked:
            msg = f"tracking ({res.num_surfels} surfels; {self.image_poses} images posed from the image alone)"
        elif res.status is Status.SKIPPED:
            level, msg = WARN, res.message
        else:
            msg = f"{state}: {reason}" if state is not State.TRACKING else res.message
        extra = {  # TrackResult's figures of the checks
            k: getattr(res.metrics, k)
            for k in (
                "gap",
                "model_overlap",
                "model_agreement",
                "photo_ncc",
                "texture_peak",
                "sharpness",
                "detail",
                "condition",
                "reloc_ms",
                "keyframe_ms",
                "check_ms",
            )
        }
        if self.fusion is not None:
            extra["map_restarts"] = self.fusion.restarts
            extra["surfels"] = self.fusion.num_surfels  # what the map holds (bounded memory: watch these grow)
            extra["keyframes"] = len(self.fusion.keyframes.keyframes)
            db = self.fusion.reloc_db  # its poses list: len(db) would wait for the insertions in flight
            extra["reloc_keyframes"] = len(db.poses) if db is not None else 0
        extra["image_poses"] = self.image_poses
        extra["map_saves"] = self.saver.saves  # autosaves written (MapSaver), their failures and the last one's ms
        extra["map_save_failures"] = self.saver.failures
        extra["map_save_ms"] = self.saver.last_ms
        self._track_msg = msg
        if self.saver.error:  # the map is not being saved: an ERROR whatever the tracking
            level, msg = ERROR, f"map not saved ({self.saver.error}); {msg}"
        self.stats.set_state(
            level,
            msg,
            {"tracking_state": str(state), **{k: f"{v:.3g}" for k, v in extra.items() if isinstance(v, (int, float))}},
        )
        if state != self._state:
            if state is State.LOST:
                self.get_logger().warning(f"tracking lost: {reason}")
            elif state is State.RELOCALIZED:
                self.get_logger().info(f"relocalized: {res.relocalization or reason}")
            elif self._state is not None:
                self.get_logger().info(f"tracking state: {state}")
            self._state = state

    def _surfels_due(self) -> None:
        """The surfels timer: when someone subscribes, the map now (copied under the fusion lock) goes to the
        surfels thread, which builds and publishes the cloud."""
        if self.fusion is None or self.pub_surfels.get_subscription_count() == 0:
            return
        with self._lock:
            s = self.fusion.surfel_arrays(min_confidence=self.node_cfg.surfels_min_confidence or None)
            stamp = self._last_stamp
            frame = segment_frame(self.fusion.segment, self.node_cfg.map_frame)  # the segment tracked in
        self._surfels_worker.submit(s, stamp, frame)

    def publish_surfels(self, s: dict, stamp, frame: str) -> None:
        """One /lapnav/surfels cloud of the map copied by ``_surfels_due`` (the surfels thread)."""
        self.pub_surfels.publish(
            ma.xyz_to_pointcloud(
                s["positions"],
                s["colors"],
                stamp if stamp is not None else self.get_clock().now().to_msg(),
                frame,
                normal=s["normals"],
                radius=s["radius"],
                confidence=s["confidence"],
            )
        )

    def _continue_saved_map(self) -> None:
        """At the first camera: continue the map in map_dir when there is one of this camera (continue_map), else
        note that it is not ours, so that the first save moves it aside instead of replacing it."""
        from lapnav.mapdir import read_map

        d = Path(self.node_cfg.map_dir)
        if not (d / "manifest.json").is_file():
            self._disk_map_ours = True
            return
        self._disk_map_ours = False
        if not self.node_cfg.continue_map:
            self.get_logger().info(f"{d}: continue_map is false: a new map (the old one is kept at the first save)")
            return
        try:
            m = read_map(d)
            self.fusion.load_map(m)
        except (LapnavError, OSError, ValueError) as e:
            self.get_logger().warning(
                f"{d}: not continued ({e}); a new map starts, the old one is kept at the first save"
            )
            return
        segments, problems = read_segments(d)
        try:
            loaded = self.fusion.load_segments(segments)
        except ValueError as e:
            loaded, problems = [], {**problems, **{k: str(e) for k in segments}}
        # a segment that could not be continued is not written again: the whole directory is kept at the first save
        self._disk_map_ours = not problems
        for k, why in sorted(problems.items()):
            self.get_logger().warning(f"{d}: segment {k} not continued ({why}); the map is kept at the first save")
        segs = f", segments {', '.join(map(str, loaded))}" if loaded else ""
        self.get_logger().info(
            f"continuing the saved map {d} ({m.num_surfels} surfels, {len(m.keyframes)} keyframes{segs}): "
            "relocalizing in it"
        )

    def _keep_disk_map_if_needed(self, dest: Path, surfels: int) -> None:
        """Before a save replaces ``dest``: a map there that this node did not continue or write (or wrote before
        a /lapnav/reset), or its own map larger by more than map_shrink_kept, is copied under a new name first
        (lapnav.mapdir.archive_path), never lost."""
        from lapnav.mapdir import archive_path, read_manifest

        if not (dest / "manifest.json").is_file():
            return
        ours = self._disk_map_ours and dest.resolve() == Path(self.node_cfg.map_dir).resolve()
        try:
            on_disk = int(read_manifest(dest).get("surfels", 0))
        except LapnavError:
            on_disk = 0
        if ours and surfels >= (1.0 - self.node_cfg.map_shrink_kept) * on_disk:
            return
        keep = archive_path(dest, "previous")
        # a copy, not a move: map_dir stays whole for its readers (localization_node) until the save swaps it,
        # and a failed save leaves it as it was
        with durable.reading(dest) as src:
            shutil.copytree(src, keep)
        why = "not this map" if not ours else f"{on_disk} surfels, the new map {surfels}"
        self.get_logger().warning(f"{dest}: the map there ({why}) is kept as {keep}")

    def snapshot(self):
        """(MapData, live surfels) of the map now, copied under the fusion lock (in memory: no disk I/O)."""
        with self._lock:
            if self.fusion is None:
                raise RuntimeError("nothing to save: no frame fused yet")
            f = self.fusion
            segments = {k: f.segment_map_data(k, self._map_camera) for k in f.segment_indices() if k != 0}
            return f.to_map_data(self._map_camera), f.num_surfels, segments

    def write(self, snap, path=None) -> tuple[Path, int]:
        """Write a snapshot (with its localization database, see save_database) atomically to ``path``
        (map_dir), keeping a map there that must not be replaced (_keep_disk_map_if_needed); (path, surfels)."""
        data, n, segments = snap
        loc_cfg = load_stage_config("localization_node") if self.node_cfg.save_database else None
        target = Path(path or self.node_cfg.map_dir)
        with self._write_lock:  # the autosave thread and a /lapnav/save_map call never write at once
            self._keep_disk_map_if_needed(target, data.num_surfels)
            dest = publish_map(target, data, loc_cfg, with_database=self.node_cfg.save_database)
            # map segments not merged into segment 0: MAP_DIR/segments/<k>/, after the map (whose swap replaced
            # the whole directory: a segment merged since is gone with it)
            write_segments(dest, segments, loc_cfg=loc_cfg, with_database=self.node_cfg.save_database)
            if target.resolve() == Path(self.node_cfg.map_dir).resolve():
                self._disk_map_ours = True
        return dest, n

    def save(self, path=None) -> tuple[Path, int]:
        """Snapshot and write now, on the caller's thread (/lapnav/save_map, a camera change, the final save)."""
        return self.write(self.snapshot(), path)

    def _autosave_write(self, snap) -> str:
        dest, n = self.write(snap)
        return f"autosaved the map to {dest} ({n} surfels)"

    def keep_previous_map(self) -> None:
        """A confirmed camera change: the map so far is saved under its own name before a new one starts."""
        from lapnav.mapdir import archive_path

        msg = f"{self.cams.last_change}: a new map starts (saved to {self.node_cfg.map_dir})"
        if self.fusion.num_surfels > 0:
            dest, n = self.save(archive_path(self.node_cfg.map_dir, f"camera{self._cam_version}"))
            msg += f"; the previous map ({n} surfels) is kept in {dest}"
        self.get_logger().warning(msg)

    def autosave(self) -> None:
        """The autosave timer: a snapshot handed to the writer thread (MapSaver); no pose waits on the disk."""
        if self._dirty and self.fusion is not None:
            self._dirty = False
            self.saver.submit(self.snapshot())

    async def on_save(self, req, resp):
        """/lapnav/save_map: the snapshot is taken here (in memory), the write runs on a thread of its own and
        the service answers when it is on disk; meanwhile the executor goes on (an async callback: its other
        callbacks, the frames, keep coming), so no pose waits on the disk."""
        try:
            snap = self.snapshot()
            done = Future()

            def write():
                try:
                    done.set_result(self.write(snap))
                except Exception as e:  # noqa: BLE001 - reported by the service below
                    done.set_exception(e)

            threading.Thread(target=write, name="save-map", daemon=True).start()
            path, n = await done
            self._dirty = False
            resp.success, resp.message = True, f"map saved to {path} ({n} surfels)"
        except Exception as e:  # noqa: BLE001 - the service reports, the node keeps running
            resp.success, resp.message = False, f"save failed: {e}"
        self.get_logger().info(resp.message)
        return resp

    def on_reset(self, req, resp):
        with self._lock:
            if self.fusion is not None:
                self.fusion.reset()
            self.path.poses = []
            self._disk_map_ours = False  # the next save is a new map: the one on disk is kept when larger
        resp.success, resp.message = True, "map and trajectory reset"
        self.get_logger().info(resp.message)
        return resp

    # ------------------------------------------------------------------ TF
    def _tf_setup(self):
        """The TF broadcaster (None when publish_tf is off or tf2_msgs is missing); world -> map when given."""
        if not self.node_cfg.publish_tf:
            return None
        why = tf_available()
        if why:
            self.get_logger().warning(f"no TF published: {why}")
            return None
        tf = TfBroadcaster(self)
        T_wm = parse_transform(self.node_cfg.world_to_map.split(), "world_to_map")
        if T_wm is not None:
            tf.send_static(T_wm, self.get_clock().now().to_msg(), self.node_cfg.world_frame, self.node_cfg.map_frame)
        # the stereo calibration of /tf_static: a cache of its own (the fusion camera is the left one only)
        self._tf_cams, self._tf_cam_version = CameraInfoCache(need_right=True, on_drop=self.drop), -1
        self.create_subscription(CameraInfo, "stereo/left/camera_info", self._tf_cams.set_left, SENSOR_QOS)
        self.create_subscription(CameraInfo, "stereo/right/camera_info", self._tf_cams.set_right, SENSOR_QOS)
        return tf

    def _tf_pose(self, T_map_cam, stamp, frame: str | None = None) -> None:
        """/tf map (``frame``: the pose's map segment frame, map_k) -> left optical with the pose's stamp;
        /tf_static left -> right once per calibration."""
        if self.tf is None:
            return
        c = self.node_cfg
        try:
            stereo = self._tf_cams.camera()
        except (ValueError, LapnavError) as e:  # malformed right camera_info: no static transform, poses go on
            self.drop("camera_info (TF)", str(e))
            stereo = None
        if stereo is not None and self._tf_cams.version != self._tf_cam_version:
            self._tf_cam_version = self._tf_cams.version
            self.tf.send_static(T_left_right(stereo), stamp, c.camera_frame, c.right_camera_frame)
        self.tf.send(T_map_cam, stamp, frame or c.map_frame, c.camera_frame)

    def close(self) -> None:
        why = Counter(dict(self._untracked_why))  # a copy: the image worker may still add one
        if why:
            text = "; ".join(f"{n}x {r}" for r, n in why.most_common())
            self.get_logger().info(f"images not posed from the image alone: {text}")
        self.saver.close()
        if self.node_cfg.autosave_period > 0 and self.fusion is not None and (self._dirty or self.saver.error):
            self.save()  # the final save: a failure is an error at exit (run_node: exit 1), the old map kept


def main(args=None):
    return run_node(FusionNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
