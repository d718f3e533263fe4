"""viewer_node: a live rerun view of the running graph (``lapnav view``; lapnav.viewer is what it logs).

Subscribes (names relative to its namespace, as the graph's): stereo/left/image_rect, stereo/depth,
stereo/confidence, stereo/instrument_mask (where published), stereo/left/camera_info, lapnav/pose (the frustum and
the path drawn from it: lapnav/path, every fused pose in one message, costs ~0.1 s per message to deserialise),
lapnav/surfels, lapnav/tracking, and /tf_static, /diagnostics. Streams to a native viewer (``spawn``), a
rerun server (``connect``), the web viewer it serves (``web``) and/or a .rrd file (``save``).

It keeps out of the graph's way: it is a process of its own; frame-sized topics are subscribed raw and best-effort with
a depth of 1 (a slow viewer loses frames, no publisher waits or queues for it), and a frame is deserialised only
when the viewer's gate keeps it (lapnav.viewer.LiveStream.choose: at most ``image_rate`` stamps per second); the
map at most every ``map_period``, the path every ``path_period``. It runs at a lower CPU priority (``nice``,
19): where the machine is short of CPU, the graph gets it first and the viewer drops frames. It subscribes to
nothing a node publishes only on demand (stereo/disparity, stereo/points2); fusion_node publishes lapnav/surfels
only while someone subscribes, so a viewer makes fusion_node serialise its map every ``surfels_period`` (2 s, on a
niced thread of its own; measured in docs/figures.md).
Started before the graph, it waits; a restarted graph is picked up again (DDS rediscovers it); 'no data' marks
the gap on the state timeline. A bad message is logged and dropped.
"""

from __future__ import annotations

import os
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

import msg_adapters as ma
from lapnav.errors import LapnavError
from lapnav.viewer import LiveStream, ViewerConfig
from lapnav_ros.node_base import LapnavNode, run_node
from lapnav_ros.priority import add_niceness
from lapnav_ros.tf import TF_STATIC_QOS, tf_available
from msg_adapters.pointcloud import pointcloud_to_array, unpack_rgb
from msg_adapters.stamps import serialized_stamp_ns, stamp_to_sec


def _qos(depth: int, reliable: bool) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


FRAME_QOS = _qos(1, reliable=False)  # images: the newest only, nobody waits for the viewer
SMALL_QOS = _qos(10, reliable=False)  # poses, verdicts, diagnostics, tf
# the map: best effort too. A reliable reader makes fusion_node's writer keep each 4 MB cloud (in its 32 MiB shared
# memory segment) until this slower, lower-priority process acknowledges it; lost, it comes again 2 s later.
CLOUD_QOS = _qos(1, reliable=False)
MAX_SPIN_ERRORS = 50  # the executor raised this many times in a row: the viewer stops (exit 1) instead of spinning on


class ViewerNode(LapnavNode):
    def __init__(self):
        super().__init__("viewer_node")
        self.cfg = self.declare_config(ViewerConfig)
        self.stream = LiveStream(self.cfg, ns=self.get_namespace())
        try:
            addresses = self.stream.open()
        except (RuntimeError, OSError) as e:  # no viewer binary, a port taken, ...
            raise LapnavError(f"rerun: {e}") from e
        for a in addresses:
            print(f"viewer_node: {a}", flush=True)
            self.get_logger().info(a)
        raw = [
            ("stereo/left/image_rect", self._on_image),
            ("stereo/depth", self._on_depth),
            ("stereo/confidence", self._on_confidence),
            ("stereo/instrument_mask", self._on_mask),
        ]
        for topic, fn in raw:
            self._sub(Image, topic, fn, FRAME_QOS, raw=True)
        self._info_body = b""  # the last camera_info's bytes after its stamp: unchanged ones are not converted
        self._sub(CameraInfo, "stereo/left/camera_info", self._on_camera_info, SMALL_QOS, raw=True)
        self._sub(PoseStamped, "lapnav/pose", self._on_pose, SMALL_QOS)
        if self.cfg.map:
            self._sub(PointCloud2, "lapnav/surfels", self._on_surfels, CLOUD_QOS, raw=True)
        self._sub(DiagnosticArray, "lapnav/tracking", self._on_tracking, SMALL_QOS)
        self._sub(DiagnosticArray, "/diagnostics", self._on_diagnostics, SMALL_QOS)
        why = tf_available()
        if why:
            self.get_logger().warning(f"no /tf_static (right camera, map segments): {why}")
        else:
            from tf2_msgs.msg import TFMessage

            self._sub(TFMessage, "/tf_static", self._on_tf_static, TF_STATIC_QOS)
        self.create_timer(1.0, self.guarded("heartbeat", self.stream.heartbeat))
        self._t0 = time.monotonic()
        self.get_logger().info(f"viewer_node ready ({', '.join(self.cfg.sinks())}; namespace {self.get_namespace()})")

    def _sub(self, msg_type, topic: str, fn, qos, raw: bool = False) -> None:
        self.create_subscription(msg_type, topic, self.count_input(topic, self.guarded(topic, fn)), qos, raw=raw)

    # ------------------------------------------------------------------ camera layers (raw: stamp first)
    def _chosen(self, data: bytes, msg_type):
        """The message when the viewer shows its stamp now, else None (not deserialised)."""
        if not self.stream.choose(serialized_stamp_ns(data)):
            return None
        return deserialize_message(data, msg_type)

    def _on_image(self, data: bytes) -> None:
        msg = self._chosen(data, Image)
        if msg is not None:
            self.stream.image(stamp_to_sec(msg.header.stamp), ma.image_to_pixels(msg))

    def _float_layer(self, data: bytes, what: str):
        msg = self._chosen(data, Image)
        if msg is None:
            return None, None
        if msg.encoding != "32FC1":
            raise ValueError(f"{what} has encoding {msg.encoding!r}, expected 32FC1")
        return stamp_to_sec(msg.header.stamp), ma.image_to_array(msg)

    def _on_depth(self, data: bytes) -> None:
        t, a = self._float_layer(data, "depth")
        if a is not None:
            self.stream.depth(t, a)

    def _on_confidence(self, data: bytes) -> None:
        t, a = self._float_layer(data, "confidence")
        if a is not None:
            self.stream.confidence(t, a)

    def _on_mask(self, data: bytes) -> None:
        msg = self._chosen(data, Image)
        if msg is not None:
            self.stream.instrument_mask(stamp_to_sec(msg.header.stamp), ma.image_to_mono(msg))

    def _on_camera_info(self, data: bytes) -> None:
        body = bytes(data[12:])  # after the CDR header and the stamp: every camera_info of a camera is the same
        if body == self._info_body:
            return
        cam = ma.camera_info_to_model(deserialize_message(data, CameraInfo))
        self._info_body = body
        P = np.asarray(cam.P, np.float64).reshape(3, 4)  # the rectified projection: what image_rect is in
        K = P[:, :3] if np.any(P[:, :3]) else np.asarray(cam.K, np.float64).reshape(3, 3)
        self.stream.camera(K, cam.width, cam.height)

    # ------------------------------------------------------------------ poses, map
    def _on_pose(self, msg: PoseStamped) -> None:
        T = ma.pose_stamped_to_matrix(msg)
        if not self.stream.pose(stamp_to_sec(msg.header.stamp), T, msg.header.frame_id):
            self.drop("pose", f"frame {msg.header.frame_id!r} is not placed in map (no /tf_static for it yet)")

    def _on_surfels(self, data: bytes) -> None:
        if not self.stream.want_map():
            return
        msg = deserialize_message(data, PointCloud2)
        arr = pointcloud_to_array(msg)
        names = arr.dtype.names or ()
        if not {"x", "y", "z"} <= set(names):
            raise ValueError("lapnav/surfels has no x, y, z fields")
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], 1)
        rgb = unpack_rgb(arr["rgb"]) if "rgb" in names else None
        radius = arr["radius"] if "radius" in names else None
        self.stream.surfels(stamp_to_sec(msg.header.stamp), xyz, rgb, radius)

    def _on_tf_static(self, msg) -> None:
        for tf in msg.transforms:
            self.stream.static_transform(tf.header.frame_id, tf.child_frame_id, ma.transform_stamped_to_matrix(tf))

    # ------------------------------------------------------------------ state
    def _on_tracking(self, msg: DiagnosticArray) -> None:
        for st in ma.diagnostics_to_dict(msg).values():
            v = st["values"]
            try:
                surfels = float(v.get("surfels", "nan"))
            except ValueError:
                surfels = None
            stamp = stamp_to_sec(msg.header.stamp)
            self.stream.tracking(stamp, st["level"], st["message"], v.get("state", ""), surfels)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.stream.diagnostics(ma.diagnostics_to_dict(msg))

    def close(self) -> None:
        c = self.stream.counts
        shown = ", ".join(f"{n} {k}" for k, n in sorted(c.items())) or "nothing"
        self.get_logger().info(f"viewer_node: shown in {time.monotonic() - self._t0:.0f} s: {shown}")
        self.stream.close()


def lower_priority(args=None) -> int:
    """Apply the ``nice`` parameter (``-p nice:=N`` among the ROS arguments, else its default) to every thread of
    this process, before rclpy starts its own: on Linux a niceness is per thread, inherited by the threads created
    afterwards (DDS's, rerun's). Returns the niceness added."""
    import sys

    argv = list(sys.argv if args is None else args)
    n = ViewerConfig().nice
    for a in argv:
        if a.startswith("nice:="):
            try:
                n = int(a.split(":=", 1)[1])
            except ValueError:
                pass  # the node's own parameter check says what is wrong
    if n <= 0:
        return 0
    try:  # every thread there is already (numpy's, rerun's runtime): a Linux niceness is per thread
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            add_niceness(tid, n)
        except OSError:
            pass  # a thread that just ended
    # Linux's autogroups share the CPU between sessions first (a nice only counts within one): in a session of its
    # own, the viewer's whole session gets the lower priority. Not done where this process leads a process group
    # (a shell's job: setsid is refused there, and the terminal's session is not the viewer's to lower).
    try:
        if os.getsid(0) != os.getpid():
            os.setsid()
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(n))
    except OSError:
        pass
    return n


def run_events(args=None) -> int:
    """run_node's life cycle (SIGINT/SIGTERM stop it, a start-up error is exit 2) on rclpy's EventsExecutor: the
    viewer takes ~100 messages/s of which it shows few, and the default executor's Python wait-set round per
    message was most of its CPU."""
    import signal
    import sys
    import traceback

    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    from lapnav_ros.node_base import _is_startup_error, _one_line, ensure_local_ros_env

    ensure_local_ros_env()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = {"flag": False}
    old = {sig: signal.signal(sig, lambda *_: stop.update(flag=True)) for sig in (signal.SIGINT, signal.SIGTERM)}
    node, status = None, 0
    try:
        try:
            node = ViewerNode()
        except Exception as e:  # noqa: BLE001 - a bad parameter or resource is the user's to fix
            if not _is_startup_error(e):
                raise
            print(f"viewer_node: error: {_one_line(e)}", file=sys.stderr, flush=True)
            return 2
        ex = EventsExecutor()
        ex.add_node(node)
        errors = 0  # in a row: an error the callbacks' guards did not catch is logged and the node goes on
        while rclpy.ok() and not stop["flag"]:
            try:
                ex.spin_once(timeout_sec=0.2)
                errors = 0
            except Exception:  # noqa: BLE001
                errors += 1
                print(f"viewer_node: error while spinning:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
                if errors >= MAX_SPIN_ERRORS:
                    print(f"viewer_node: {errors} errors in a row: stopping", file=sys.stderr, flush=True)
                    status = 1
                    break
        if not stop["flag"] and not rclpy.ok():
            print("viewer_node: the ROS context was shut down: stopping", file=sys.stderr, flush=True)
        ex.shutdown()
    finally:
        if node is not None:
            try:
                node.close()
            except Exception as e:  # noqa: BLE001
                print(f"viewer_node: error while closing: {_one_line(e)}", file=sys.stderr, flush=True)
                status = 1
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, h in old.items():
            signal.signal(sig, h)
    return status


def main(args=None):
    lower_priority(args)
    if os.environ.get("LAPNAV_VIEWER_EXECUTOR", "events") == "events":
        return run_events(args)
    return run_node(ViewerNode, args)  # the nodes' default executor (LAPNAV_VIEWER_EXECUTOR=default)


if __name__ == "__main__":
    raise SystemExit(main())
