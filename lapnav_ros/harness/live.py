"""The live run: the real node graph (scripts/run_graph.sh) over DDS, fed and recorded by this process.

This process plays the map frames lock-step (a frame is published when the previous one has come out of
fusion_node, or timed out), so the graph sees every frame as the in-process pipeline does; it records
/stereo/depth and /lapnav/pose, calls /lapnav/save_map, then /lapnav/reload_map and /localize for the held-back
frames, and evaluates with the same code as the in-process run. Stage times are the graph's latencies
(image out -> depth in, depth in -> pose in), which include DDS transport.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path


import msg_adapters as ma
from lapnav.errors import InputError, LapnavError
from lapnav.evaluation import QueryRecord, RunRecord
from lapnav.pipeline import query_mask

from ..sequence import LEFT_FRAME, RIGHT_FRAME, sequence_info
from .configs import RunConfigs
from .offline import open_recorder
from .outputs import OutputBag, finish_run, map_frames


def graph_script() -> Path:
    here = Path(__file__).resolve().parents[2] / "scripts" / "run_graph.sh"
    if here.is_file():
        return here
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory("lapnav_ros")) / "scripts" / "run_graph.sh"


class Graph:
    """The four node processes (one process group), stopped with SIGINT then SIGKILL."""

    def __init__(self, params_dir: Path, map_dir: Path, log_dir: Path, env: dict):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log = open(log_dir / "run_graph.log", "w")
        self.proc = subprocess.Popen(["bash", str(graph_script()), "--params", str(params_dir), "--map-dir",
                                      str(map_dir), "--log-dir", str(log_dir)], stdout=self.log,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 15.0) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()


def run_live(bag: Path, out: Path, cfg: RunConfigs, log=print) -> dict:
    info = sequence_info(bag)
    if info.camera is None or info.camera.right is None:
        raise InputError(f"{bag}: a live run needs both camera_infos")
    out.mkdir(parents=True, exist_ok=True)
    map_dir = (out / "map").resolve()
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 200)))
    env["ROS_LOG_DIR"] = str((out / "logs" / "ros").resolve())
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "ROS_LOG_DIR")})
    graph = Graph(cfg.params_dir, map_dir, out / "logs", env)
    log(f"live: node graph started (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, logs in {out / 'logs'})")
    try:
        return _drive(bag, out, cfg, info, map_dir, graph, log)
    finally:
        graph.stop()
        log("live: node graph stopped")


def _drive(bag, out, cfg, info, map_dir, graph, log) -> dict:
    import rclpy
    from lapnav_interfaces.srv import Localize
    from sensor_msgs.msg import CameraInfo, Image
    from geometry_msgs.msg import PoseStamped
    from std_srvs.srv import Trigger
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("lapnav_run_bag", context=ctx)
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    got_depth: dict[int, tuple[float, Image]] = {}
    got_pose: dict[int, tuple[float, PoseStamped]] = {}

    def key(stamp) -> int:
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

    node.create_subscription(Image, "/stereo/depth", lambda m: got_depth.__setitem__(key(m.header.stamp), (time.perf_counter(), m)), SENSOR_QOS)
    node.create_subscription(PoseStamped, "/lapnav/pose", lambda m: got_pose.__setitem__(key(m.header.stamp), (time.perf_counter(), m)), RELIABLE_QOS)
    pub = {t: node.create_publisher(Image, t, SENSOR_QOS) for t in ("/stereo/left/image_raw", "/stereo/right/image_raw")}
    pub_info = {t: node.create_publisher(CameraInfo, t, RELIABLE_QOS) for t in ("/stereo/left/camera_info", "/stereo/right/camera_info")}
    save = node.create_client(Trigger, "/lapnav/save_map")
    reload_ = node.create_client(Trigger, "/lapnav/reload_map")
    localize = node.create_client(Localize, "/localize")

    def spin_until(pred, timeout: float) -> bool:
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if pred():
                return True
            if not graph.alive():
                raise LapnavError(f"the node graph exited early (see {out / 'logs'})")
            ex.spin_once(timeout_sec=0.02)
        return pred()

    def call(client, req, timeout: float):
        fut = client.call_async(req)
        if not spin_until(fut.done, timeout):
            raise LapnavError(f"service {client.srv_name} did not answer in {timeout:.0f} s")
        return fut.result()

    try:
        ready = lambda: (pub["/stereo/left/image_raw"].get_subscription_count() > 0 and  # noqa: E731
                         node.count_publishers("/lapnav/pose") > 0 and node.count_publishers("/stereo/depth") > 0
                         and save.service_is_ready() and localize.service_is_ready())
        if not spin_until(ready, 90.0):
            raise LapnavError(f"the node graph did not come up in 90 s (see {out / 'logs'})")
        spin_until(lambda: False, 1.0)  # let discovery settle
        log("live: graph ready")
        cam = info.camera
        n = info.num_frames if not cfg.pipeline.max_frames else min(info.num_frames, cfg.pipeline.max_frames)
        is_query = query_mask(n, cfg.pipeline.map_fraction)
        rec = RunRecord()
        recorder = open_recorder(out, cfg.pipeline.rerun, cam.rectified_view())
        outputs = OutputBag(out / "outputs.mcap")
        queries = []
        timeout = cfg.pipeline.live_frame_timeout
        try:
            for frame in map_frames(bag, n, is_query, rec, queries):
                i = frame.index
                stamp = ma.sec_to_stamp(frame.stamp)
                k = key(stamp)
                msgs = [(pub_info["/stereo/left/camera_info"], ma.model_to_camera_info(cam.left, stamp, LEFT_FRAME)),
                        (pub_info["/stereo/right/camera_info"], ma.model_to_camera_info(cam.right, stamp, RIGHT_FRAME)),
                        (pub["/stereo/left/image_raw"], ma.array_to_image(frame.left, None, stamp, LEFT_FRAME)),
                        (pub["/stereo/right/image_raw"], ma.array_to_image(frame.right, None, stamp, RIGHT_FRAME))]
                t_pub = None
                for attempt in range(2):   # best-effort transport: one re-send if the frame got lost
                    t_pub = time.perf_counter()
                    for p, m in msgs:
                        p.publish(m)
                    if spin_until(lambda: k in got_depth, timeout):
                        break
                if k not in got_depth:
                    rec.statuses[frame.stamp] = "lost: no depth from the graph"
                    log(f"  frame {i}: no depth within {timeout:.0f} s")
                    continue
                spin_until(lambda: k in got_pose, min(timeout, 10.0))
                t_depth, depth_msg = got_depth.pop(k)
                depth = ma.image_to_array(depth_msg)
                rec.add_ms("depth", (t_depth - t_pub) * 1e3)
                rec.add_depth(depth, frame.gt_depth)
                outputs.depth(i, frame.stamp, depth)
                T = None
                if k in got_pose:
                    t_pose, pose_msg = got_pose.pop(k)
                    T = ma.pose_stamped_to_matrix(pose_msg)
                    rec.est[frame.stamp] = T
                    rec.add_ms("fusion", (t_pose - t_depth) * 1e3)
                    rec.add_ms("frame_total", (t_pose - t_pub) * 1e3)
                    outputs.pose(frame.stamp, T)
                if recorder is not None:
                    recorder.log_frame(i, frame.stamp, frame.left, depth, T)
                if len(rec.map_stamps) % 10 == 0:
                    log(f"  frame {i + 1}/{n}: {'tracked' if T is not None else 'not tracked'}")
            r = call(save, Trigger.Request(), 120.0)
            if not r.success:
                raise LapnavError(f"/lapnav/save_map failed: {r.message}")
            log(f"live: {r.message}")
            if queries:
                r = call(reload_, Trigger.Request(), 120.0)
                if not r.success:
                    raise LapnavError(f"/lapnav/reload_map failed: {r.message}")
                ok = 0
                for fr in queries:
                    req = Localize.Request()
                    stamp = ma.sec_to_stamp(fr.stamp)
                    req.image = ma.array_to_image(fr.left, None, stamp, LEFT_FRAME)
                    req.camera_info = ma.model_to_camera_info(cam.left, stamp, LEFT_FRAME)
                    res = call(localize, req, 30.0)
                    T = ma.pose_stamped_to_matrix(res.pose) if res.success else None
                    ok += T is not None
                    rec.add_ms("localize", res.elapsed_ms)
                    rec.add_ms("localize_coarse", res.coarse_ms)
                    rec.add_ms("localize_fine", res.fine_ms)
                    rec.queries.append(QueryRecord(fr.stamp, T, fr.gt_pose, res.coarse_ms, res.fine_ms,
                                                   res.elapsed_ms, res.message, cfg.localization.retrieval_n))
                    outputs.query(fr.stamp, T)
                    if recorder is not None:
                        recorder.log_query(fr.index, T, None, T is not None)
                log(f"live: localized {ok}/{len(queries)} held-back frames over /localize")
        finally:
            outputs.close()
        config = cfg.as_dict() | {"mode": "live", "bag": str(bag), "runtime_source": "graph latencies over DDS"}
        return finish_run(out, rec, map_dir, info.gt_points, config, recorder, log)
    finally:
        node.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)

