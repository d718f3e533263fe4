"""This process's side of a live run: publishers of the camera topics, probe subscribers that note the wall-clock
arrival of every depth map, pose and /diagnostics message, and the service clients — one rclpy context, spun by a
background thread so that publishing never waits for the probes."""

from __future__ import annotations

import threading
import time

import numpy as np

import msg_adapters as ma
from lapnav.errors import LapnavError

from ..replay import graph_waiting_on
from ..sequence import LEFT_FRAME, RIGHT_FRAME
from ..sync import header_stamp_ns

GT_MASK_TOPIC = "/ground_truth/instrument_mask"  # the bag's instrument mask, replayed beside the images


class GraphClient:
    def __init__(self, graph, log_dir, instrument_mask: bool = False):
        """``instrument_mask``: publish each frame's /ground_truth/instrument_mask too (``frame_messages(mask=)``)."""
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import CameraInfo, Image
        from std_srvs.srv import Trigger

        from lapnav_interfaces.srv import Localize
        from lapnav_ros.allocator import keep_frame_buffers
        from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS

        keep_frame_buffers()  # the feed publishes frame-sized messages: reuse their buffers
        self.graph, self.log_dir = graph, log_dir
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("lapnav_run_bag", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.depth: dict[int, tuple[float, object]] = {}  # stamp ns -> (arrival perf_counter s, Image)
        self.pose: dict[int, tuple[float, object]] = {}  # stamp ns -> (arrival, PoseStamped)
        self.diagnostics: dict[str, dict] = {}  # status name -> latest {"level", "message", "values"}
        self.tracking: dict[int, dict] = {}  # stamp ns -> fusion_node's /lapnav/tracking for that depth frame
        self.mask: dict[int, tuple[float, object]] = {}  # stamp ns -> (arrival, depth_node's instrument mask)
        n = self.node
        n.create_subscription(DiagnosticArray, "/lapnav/tracking", self._on_tracking, RELIABLE_QOS)
        n.create_subscription(Image, "/stereo/depth", self._on("depth"), SENSOR_QOS)
        n.create_subscription(Image, "/stereo/instrument_mask", self._on("mask"), SENSOR_QOS)
        n.create_subscription(PoseStamped, "/lapnav/pose", self._on("pose"), RELIABLE_QOS)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, RELIABLE_QOS)
        self.map_start_ns: int | None = None  # first stamp of the latest /lapnav/path (the map's start)
        n.create_subscription(PathMsg, "/lapnav/path", self._on_path, RELIABLE_QOS)
        self.pub_image = {s: n.create_publisher(Image, f"/stereo/{s}/image_raw", SENSOR_QOS) for s in ("left", "right")}
        self.pub_info = {
            s: n.create_publisher(CameraInfo, f"/stereo/{s}/camera_info", RELIABLE_QOS) for s in ("left", "right")
        }
        # the bag's exact instrument mask (run-bag --instrument-mask ground_truth: depth_node subscribes to it)
        self.pub_mask = n.create_publisher(Image, GT_MASK_TOPIC, SENSOR_QOS) if instrument_mask else None
        self.save = n.create_client(Trigger, "/lapnav/save_map")
        self.reload = n.create_client(Trigger, "/lapnav/reload_map")
        self.localize = n.create_client(Localize, "/localize")
        self._stop = False
        self._spinner = threading.Thread(target=self._spin, name="graph-client-spin", daemon=True)
        self._spinner.start()

    # ------------------------------------------------------------------ probes
    def _on(self, what: str):
        store = getattr(self, what)

        def cb(msg):
            store[header_stamp_ns(msg)] = (time.perf_counter(), msg)

        return cb

    def _on_tracking(self, msg) -> None:
        from msg_adapters.diagnostics import diagnostics_to_dict

        for st in diagnostics_to_dict(msg).values():
            self.tracking[header_stamp_ns(msg)] = st

    def untracked(self, k: int) -> bool:
        """Whether fusion_node said the depth frame of stamp ``k`` (ns) got no pose (lost, skipped)."""
        st = self.tracking.get(k)
        return st is not None and st["values"].get("tracked") == "false"

    def _on_path(self, msg) -> None:
        if msg.poses:
            self.map_start_ns = header_stamp_ns(msg.poses[0])

    def _on_diag(self, msg) -> None:
        from msg_adapters.diagnostics import diagnostics_to_dict

        self.diagnostics.update(diagnostics_to_dict(msg))

    def _spin(self) -> None:
        while not self._stop:
            try:
                self.ex.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - context shut down while spinning
                if self._stop:
                    return
                raise

    # ------------------------------------------------------------------ waiting and services
    def wait_for(self, pred, timeout: float, poll: float = 0.002) -> bool:
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if pred():
                return True
            if not self.graph.alive():
                raise LapnavError(f"the node graph exited early (see {self.log_dir})")
            time.sleep(poll)
        return pred()

    def call(self, client, req, timeout: float):
        fut = client.call_async(req)
        if not self.wait_for(fut.done, timeout):
            raise LapnavError(f"service {client.srv_name} did not answer in {timeout:.0f} s")
        return fut.result()

    def ready(self) -> bool:
        n = self.node
        return (
            self.pub_image["left"].get_subscription_count() > 0
            and (self.pub_mask is None or self.pub_mask.get_subscription_count() > 0)
            and n.count_publishers("/lapnav/pose") > 0
            and n.count_publishers("/stereo/depth") > 0
            and self.save.service_is_ready()
            and self.localize.service_is_ready()
            and not graph_waiting_on(n, self._publishers())
        )

    def _publishers(self) -> dict:
        pubs = {p.topic_name: p for p in (*self.pub_image.values(), *self.pub_info.values())}
        if self.pub_mask is not None:
            pubs[self.pub_mask.topic_name] = self.pub_mask
        return pubs

    def wait_ready(self, timeout: float = 90.0) -> None:
        """Until the graph is connected end to end (``ready``: its services up, the camera topics matched, the
        nodes' own topics each with a publisher and a subscriber), then 1 s more for the nodes to match each
        other; a real-time run that starts earlier loses its first frames (a rectify reader not yet matched)."""
        if not self.wait_for(self.ready, timeout, poll=0.05):
            waiting = ", ".join(graph_waiting_on(self.node, self._publishers())) or "its services"
            raise LapnavError(
                f"the node graph did not come up in {timeout:.0f} s (waiting on {waiting}; see {self.log_dir})"
            )
        time.sleep(1.0)  # let discovery settle

    # ------------------------------------------------------------------ camera
    @staticmethod
    def frame_messages(cam, frame, serialized: bool = False, mask: bool = False) -> list:
        """(side, camera_info, image) messages of one stereo frame, stamped with the frame's stamp
        (``serialized``: as CDR bytes, so that publishing them later costs no conversion). ``mask``: and
        ("mask", None, the frame's /ground_truth/instrument_mask, mono8 255) when the frame has one."""
        from rclpy.serialization import serialize_message

        stamp = ma.sec_to_stamp(frame.stamp)
        msgs = [
            (s, ma.model_to_camera_info(m, stamp, f), ma.array_to_image(im, None, stamp, f))
            for s, m, im, f in (
                ("left", cam.left, frame.left, LEFT_FRAME),
                ("right", cam.right, frame.right, RIGHT_FRAME),
            )
        ]
        gt = getattr(frame, "gt_instrument_mask", None) if mask else None
        if gt is not None:
            msgs.append(
                ("mask", None, ma.array_to_image(np.where(gt, 255, 0).astype(np.uint8), "mono8", stamp, LEFT_FRAME))
            )
        if serialized:
            msgs = [(s, None if i is None else serialize_message(i), serialize_message(m)) for s, i, m in msgs]
        return msgs

    def publish(self, msgs) -> None:
        """The frame's mask (when it has one: a segmentation beside the camera, ahead of the images), its
        camera_infos, then its images."""
        for side, _, mask in msgs:
            if side == "mask" and self.pub_mask is not None:
                self.pub_mask.publish(mask)
        for side, info, _ in msgs:
            if info is not None:
                self.pub_info[side].publish(info)
        for side, _, image in msgs:
            if side != "mask":
                self.pub_image[side].publish(image)

    def close(self) -> None:
        import rclpy

        self._stop = True
        self._spinner.join(5.0)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.shutdown(context=self.ctx)
