"""The live run: the real node graph (scripts/run_graph.sh) over DDS, fed and recorded by this process.

Two ways to feed it:

* lock-step (default): a frame is published when the previous one has come out of fusion_node (or timed out),
  so the graph sees every frame as the in-process pipeline does. Stage times are the graph's latencies (image
  out -> depth in, depth in -> pose in), which include DDS transport.
* real time (``realtime=True``): the map frames are published at the bag's own rate (times ``rate``), whatever
  the graph does — the camera does not wait. Probe subscribers note the wall-clock arrival of every depth map and
  pose; the report gains a ``live`` section (frames in, depth and poses out, pose rate, image->depth and
  image->pose latency, drops per node from /diagnostics, ATE of the live poses).

Either way the run then calls /lapnav/save_map, /lapnav/reload_map and /localize for the held-back frames and
evaluates with the same code as the in-process run.

``instrument_mask: ground_truth`` (run-bag --instrument-mask ground_truth): each frame's
/ground_truth/instrument_mask is published beside its images (GraphClient.frame_messages, ahead of them, as a
segmentation beside the camera would) and depth_node is started with ``instrument_mask_topic`` pointing at it
(a params file after the params directory's, run_graph.sh --params-file): depth is NaN on the instruments and
fusion_node gets depth_node's stereo/instrument_mask; the held-back /localize queries carry the mask too.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

import msg_adapters as ma
from lapnav.errors import InputError, LapnavError
from lapnav.evaluation import QueryRecord, RunRecord
from lapnav.frames import as_rgb
from lapnav.fusion.frame import read_mask
from lapnav.instruments import InstrumentMasker
from lapnav.pipeline import frame_mask, query_mask
from lapnav.working_resolution import grid_factor, resize_frame
from msg_adapters.stamps import sec_to_ns

from ..discovery import PROFILE_VARS
from ..discovery import apply as apply_discovery
from ..progress import bar
from ..sequence import LEFT_FRAME, sequence_info
from .configs import RunConfigs
from .graph_client import GT_MASK_TOPIC, GraphClient
from .offline import open_recorder
from .outputs import OutputBag, finish_run, map_frames

DRAIN_S = 2.5  # after the last real-time frame: time for the graph to finish and /diagnostics to report


def graph_script() -> Path:
    here = Path(__file__).resolve().parents[2] / "scripts" / "run_graph.sh"
    if here.is_file():
        return here
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("lapnav_ros")) / "scripts" / "run_graph.sh"


class Graph:
    """The four node processes (one process group), stopped with SIGINT then SIGKILL."""

    def __init__(self, params_dir: Path, map_dir: Path, log_dir: Path, env: dict, params_files=()):
        """``params_files``: params files applied after the directory's (run_graph.sh --params-file)."""
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log = open(log_dir / "run_graph.log", "w")
        extra = [a for f in params_files for a in ("--params-file", str(f))]
        self.proc = subprocess.Popen(
            [
                "bash",
                str(graph_script()),
                "--params",
                str(params_dir),
                "--map-dir",
                str(map_dir),
                "--log-dir",
                str(log_dir),
                "--parent-pid",
                str(os.getpid()),
                *extra,
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system, s) used so far by each node process (Linux /proc; {} elsewhere)."""
        out = {}
        tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        try:
            pids = [d for d in os.listdir("/proc") if d.isdigit()]
        except OSError:
            return out
        for d in pids:
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
                cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[1]) != self.proc.pid:  # children of run_graph.sh only
                continue
            name = next((Path(c.decode()).name for c in cmd if c.decode().endswith("_node")), None)
            if name:
                out[name] = (int(fields[11]) + int(fields[12])) / tick
        return out

    def stop(self, timeout: float = 15.0) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()


def run_live(
    bag: Path, out: Path, cfg: RunConfigs, log=print, realtime: bool = False, rate: float = 1.0, quiet: bool = False
) -> dict:
    """``quiet``: no progress bars (lapnav_ros.progress, on stderr)."""
    if not (rate > 0 and np.isfinite(rate)):
        raise InputError(f"--rate must be a positive number, got {rate}")
    info = sequence_info(bag)
    if info.camera is None or info.camera.right is None:
        raise InputError(f"{bag}: a live run needs both camera_infos")
    masked = cfg.pipeline.instrument_mask == "ground_truth"
    if masked and not info.has_gt_instrument_mask:
        raise InputError(f"{bag}: instrument_mask=ground_truth but the bag has no {GT_MASK_TOPIC}")
    out.mkdir(parents=True, exist_ok=True)
    map_dir = (out / "map").resolve()
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # a private graph on this machine, whatever the shell's
    env.pop("ROS_STATIC_PEERS", None)
    apply_discovery(env)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 200)))
    env["ROS_LOG_DIR"] = str((out / "logs" / "ros").resolve())
    os.environ.update(
        {k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "ROS_LOG_DIR", *PROFILE_VARS)}
    )
    os.environ.pop("ROS_STATIC_PEERS", None)
    params_files = []
    if not realtime:  # lock-step: every frame gets its depth, so its pose is the fused one (not the image's)
        lock = out / "logs" / "lockstep_params.yaml"
        lock.parent.mkdir(parents=True, exist_ok=True)
        lock.write_text("/**/fusion_node:\n  ros__parameters:\n    track_images: false\n")
        params_files.append(lock)
    mask_params = {}
    if masked:  # depth_node pairs every stereo pair with the bag's mask of its stamp (and publishes it on)
        mask_params["instrument_mask_topic"] = GT_MASK_TOPIC
    if cfg.pipeline.instrument_mask == "computed":  # depth_node computes the mask of every pair
        mask_params["compute_instrument_mask"] = True
    if cfg.pipeline.detect_overlays:  # and the console's overlays
        mask_params["detect_overlays"] = True
    if cfg.pipeline.static_mask:  # and masks the fixed pixels too
        mask_params["static_mask"] = str(Path(cfg.pipeline.static_mask).resolve())
    if mask_params:
        masks = out / "logs" / "instrument_mask_params.yaml"
        masks.parent.mkdir(parents=True, exist_ok=True)
        lines = "".join(f"    {k}: {json.dumps(v)}\n" for k, v in mask_params.items())
        text = f"/**/depth_node:\n  ros__parameters:\n{lines}"
        if masked:  # fusion_node takes the bag's masks too: its image-only poses need one for every image, and
            # depth_node republishes them only with the pairs it has time for
            text += f"/**/fusion_node:\n  ros__parameters:\n    instrument_mask_topic: {json.dumps(GT_MASK_TOPIC)}\n"
        masks.write_text(text)
        params_files.append(masks)
    # SIGTERM / SIGHUP (a `timeout`, a closed terminal) end the run like Ctrl-C: the graph is stopped below; a
    # run-bag killed outright is noticed by run_graph.sh itself (--parent-pid), which then stops its nodes
    old_handlers = (
        {sig: signal.signal(sig, _interrupted) for sig in (signal.SIGTERM, signal.SIGHUP)}
        if threading.current_thread() is threading.main_thread()
        else {}
    )
    graph = Graph(cfg.params_dir, map_dir, out / "logs", env, params_files)
    log(f"live: node graph started (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, logs in {out / 'logs'})")
    client = None
    try:
        client = GraphClient(graph, out / "logs", instrument_mask=masked)
        client.wait_ready()
        log("live: graph ready")
        drive = _drive_realtime if realtime else _drive_lockstep
        return drive(client, bag, out, cfg, info, map_dir, log, rate, quiet)
    finally:
        try:
            if client is not None:
                client.close()
        finally:
            graph.stop()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        log("live: node graph stopped")


def _num(v) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _interrupted(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _frames(bag, cfg, info, rec, queries):
    n = info.num_frames if not cfg.pipeline.max_frames else min(info.num_frames, cfg.pipeline.max_frames)
    return map_frames(bag, n, query_mask(n, cfg.pipeline.map_fraction), rec, queries)


def _num_map_frames(cfg, info) -> int:
    n = info.num_frames if not cfg.pipeline.max_frames else min(info.num_frames, cfg.pipeline.max_frames)
    return int(n - query_mask(n, cfg.pipeline.map_fraction).sum())


def _drive_lockstep(client: GraphClient, bag, out, cfg, info, map_dir, log, rate, quiet=False) -> dict:
    cam = info.camera
    rec, queries = RunRecord(), []
    recorder = open_recorder(out, cfg.pipeline.rerun, cam.rectified_view())
    outputs = OutputBag(out / "outputs.mcap")
    timeout = cfg.pipeline.live_frame_timeout
    masked = cfg.pipeline.instrument_mask == "ground_truth"
    progress = bar(_num_map_frames(cfg, info), "run-bag --live: mapping", quiet=quiet)
    try:
        for frame in _frames(bag, cfg, info, rec, queries):
            progress.update()
            k = sec_to_ns(frame.stamp)
            msgs = client.frame_messages(cam, frame, mask=masked)
            t_pub = None
            for _attempt in range(2):  # best-effort transport: one re-send if the frame got lost
                t_pub = time.perf_counter()
                client.publish(msgs)
                if client.wait_for(lambda: k in client.depth, timeout):
                    break
            if k not in client.depth:
                rec.statuses[frame.stamp] = "lost: no depth from the graph"
                log(f"  frame {frame.index}: no depth within {timeout:.0f} s")
                continue
            # the pose, or fusion_node's word (/lapnav/tracking) that this frame got none: no wait on a lost frame
            client.wait_for(lambda: k in client.pose or client.untracked(k), min(timeout, 10.0))
            t_depth, depth_msg = client.depth.pop(k)
            pose = client.pose.pop(k, None)
            verdict = client.tracking.pop(k, None)
            if verdict is not None:
                rec.statuses[frame.stamp] = verdict["message"]
                v = verdict["values"]
                if v.get("state") == "relocalized":  # fusion_node's tracker state after this frame
                    rec.relocalized.add(frame.stamp)
                if v.get("fused") == "true":
                    rec.add_quality(
                        photo_ncc=_num(v.get("photo_ncc")), residual=_num(v.get("residual")), stamp=frame.stamp
                    )
            rec.add_ms("depth", (t_depth - t_pub) * 1e3)
            _record_mask(rec, client, k, frame)
            T = _record_frame(rec, outputs, recorder, frame, ma.image_to_array(depth_msg), pose, cam.is_rectified)
            if pose is not None:
                rec.add_ms("fusion", (pose[0] - t_depth) * 1e3)
                rec.add_ms("frame_total", (pose[0] - t_pub) * 1e3)
            progress.set_postfix_str("tracked" if T is not None else "not tracked", refresh=False)
        progress.close()
        _save_and_localize(client, cfg, cam, rec, queries, outputs, recorder, log, quiet)
    finally:
        progress.close()
        outputs.close()
    config = cfg.as_dict() | {"mode": "live", "bag": str(bag), "runtime_source": "graph latencies over DDS"}
    return finish_run(out, rec, map_dir, info.gt_points, config, recorder, log)


def _drive_realtime(client: GraphClient, bag, out, cfg, info, map_dir, log, rate, quiet=False) -> dict:
    cam = info.camera
    rec, queries = RunRecord(), []
    frames = list(_frames(bag, cfg, info, rec, queries))  # read before the clock starts: the bag is not the camera
    if not frames:
        raise InputError(f"{bag}: no map frames to play")
    masked = cfg.pipeline.instrument_mask == "ground_truth"
    msgs = [client.frame_messages(cam, f, serialized=True, mask=masked) for f in frames]
    keys = [sec_to_ns(f.stamp) for f in frames]
    cpu0, own0, wall0 = client.graph.cpu_seconds(), time.process_time(), time.perf_counter()
    log(f"live: playing {len(frames)} frames in real time at {rate:g}x the bag's rate")
    t_pub, late, t_end = _play(client, frames, keys, msgs, rate, out, quiet)
    cpu1, own1 = client.graph.cpu_seconds(), time.process_time()  # CPU while the camera streamed
    _drain(client, t_end)
    cpu = {n: cpu1[n] - cpu0.get(n, 0.0) for n in cpu1}
    cpu["run_bag (feed + probes)"] = own1 - own0
    diag = dict(client.diagnostics)
    (out / "logs" / "diagnostics.json").write_text(json.dumps(diag, indent=1) + "\n")

    # poses published in a young map that restarted later (fusion's restart_within) belong to no map that exists:
    # they count as published, not in the ATE
    start = map_start_ns(client.map_start_ns, client.tracking)
    discarded = {k for k in client.pose if start is not None and k < start}
    recorder = open_recorder(out, cfg.pipeline.rerun, cam.rectified_view())
    outputs = OutputBag(out / "outputs.mcap")
    try:
        rows, lat_depth, lat_pose = _collect(client, rec, frames, keys, t_pub, discarded, outputs, recorder, cam)
        _save_and_localize(client, cfg, cam, rec, queries, outputs, recorder, log, quiet)
    finally:
        outputs.close()
    (out / "live_frames.csv").write_text("\n".join(rows) + "\n")
    s0 = frames[0].stamp
    span = (frames[-1].stamp - s0) / rate * len(frames) / max(len(frames) - 1, 1)  # n frames of the mean period
    live = live_section(len(frames), lat_depth, lat_pose, span, diag)
    ncpu = os.cpu_count() or 1
    live.update(
        {
            "rate": float(rate),
            "input_fps": len(frames) / span if span > 0 else float("nan"),
            "publish_late_max_ms": float(max(late)),
            "poses_discarded": len(discarded & set(keys)),
            "map_restarts": _map_restarts(diag),
            # where the CPU went while the frames streamed: per process, ms per input frame and share of
            # all cores of this machine
            "cpu_ms_per_frame": {n: 1e3 * s / len(frames) for n, s in sorted(cpu.items())},
            "cpu_share": {n: s / ((t_end - wall0) * ncpu) for n, s in sorted(cpu.items())},
            "cpu_cores": ncpu,
        }
    )
    log(
        f"live: {live['frames_in']} frames in, {live['depth_out']} depth maps and {live['poses_out']} poses out "
        f"({live['pose_fps']:.1f} poses/s); image->pose p50 {live['latency_pose_p50_ms']:.0f} ms, "
        f"max {live['latency_pose_max_ms']:.0f} ms"
    )
    config = cfg.as_dict() | {
        "mode": "live-realtime",
        "rate": float(rate),
        "bag": str(bag),
        "runtime_source": "graph latencies over DDS, real-time feed (wall clock)",
    }
    return finish_run(out, rec, map_dir, info.gt_points, config, recorder, log, live=live)


def _play(client: GraphClient, frames, keys, msgs, rate, out, quiet) -> tuple[dict[int, float], list[float], float]:
    """Publish the frames at the bag's rate x ``rate`` (the camera does not wait for the graph). Returns (the
    publish time per frame key, how late each publish was (ms), the time the last one went out)."""
    s0 = frames[0].stamp
    t_pub: dict[int, float] = {}
    for side, cam_info, _ in msgs[0]:  # the calibration first (a camera driver latches it)
        if cam_info is not None:
            client.pub_info[side].publish(cam_info)
    t0 = time.perf_counter() + 0.3
    late = []
    progress = bar(len(frames), "run-bag --live: playing", quiet=quiet)
    for k, f, m in zip(keys, frames, msgs):
        due = t0 + (f.stamp - s0) / rate
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        late.append(max(0.0, -wait) * 1e3)
        t_pub[k] = time.perf_counter()
        client.publish(m)
        progress.update()
        if not client.graph.alive():
            progress.close()
            raise LapnavError(f"the node graph exited early (see {out / 'logs'})")
    t_end = time.perf_counter()
    progress.close()
    return t_pub, late, t_end


def _drain(client: GraphClient, t_end: float) -> None:
    """Wait until no output has come for a while (the graph works on the newest frame, so this is short), and
    at least ``DRAIN_S`` after the last frame went out."""

    def quiet() -> bool:
        newest = max([t for t, _ in list(client.pose.values()) + list(client.depth.values())] or [t_end])
        return time.perf_counter() - max(newest, t_end) > 1.0

    client.wait_for(quiet, 10.0, poll=0.05)
    client.wait_for(lambda: False, max(0.0, DRAIN_S - (time.perf_counter() - t_end)), poll=0.05)


def _collect(client: GraphClient, rec, frames, keys, t_pub, discarded, outputs, recorder, cam):
    """Record what the graph answered for each played frame (depth, pose, latencies, status). Returns (the rows
    of live_frames.csv, depth latencies ms, pose latencies ms)."""
    lat_depth, lat_pose = [], []
    rows = ["# stamp_s, published_s, depth_arrived_s, pose_arrived_s (wall clock from the first frame; empty = none)"]
    for k, f in zip(keys, frames):
        d = client.depth.pop(k, None)
        p = client.pose.pop(k, None)
        rows.append(
            ",".join(
                [f"{f.stamp:.6f}", f"{t_pub[k] - t_pub[keys[0]]:.4f}"]
                + ["" if x is None else f"{x[0] - t_pub[keys[0]]:.4f}" for x in (d, p)]
            )
        )
        if d is not None:
            lat_depth.append((d[0] - t_pub[k]) * 1e3)
            rec.add_ms("depth", lat_depth[-1])
            _record_mask(rec, client, k, f)
        if p is not None:
            values = client.tracking.get(k, {}).get("values", {})
            if values.get("held") == "true":
                rec.held.add(f.stamp)  # fusion_node held this depth frame's pose (a still camera)
            peak = _num(values.get("texture_peak"))
            if peak is not None and np.isfinite(peak):
                rec.texture_peak.add(f.stamp)  # its texture passed only by the peak test
            lat_pose.append((p[0] - t_pub[k]) * 1e3)
            rec.add_ms("frame_total", lat_pose[-1])
            if d is not None:
                rec.add_ms("fusion", (p[0] - d[0]) * 1e3)
        if p is not None and k in discarded:
            p = None
            rec.statuses[f.stamp] = "pose of a map that restarted later (live; not in the ATE)"
        elif d is None and p is None:
            rec.statuses[f.stamp] = "dropped: no depth from the graph in time (live)"
        elif p is None:
            rec.statuses[f.stamp] = "not tracked (dropped or lost in the graph)"
        _record_frame(rec, outputs, recorder, f, None if d is None else ma.image_to_array(d[1]), p, cam.is_rectified)
    return rows, lat_depth, lat_pose


def map_start_ns(path_start_ns: int | None, tracking: dict[int, dict]) -> int | None:
    """The stamp (ns) the final map starts at: the latest frame fusion_node said started a map on
    /lapnav/tracking ("initialised", "initialised: map restarted ..."), or the first pose of the latest
    /lapnav/path, whichever is later (a restart after the last /lapnav/path the probe got is not in it)."""
    starts = [k for k, st in tracking.items() if str(st.get("message", "")).startswith("initialised")]
    cands = [s for s in (path_start_ns, max(starts, default=None)) if s is not None]
    return max(cands) if cands else None


def _map_restarts(diagnostics: dict) -> int:
    """Young maps fusion_node restarted (its diagnostics' ``map_restarts``; 0 when it reported none)."""
    return int(
        next(
            (float(st["values"].get("map_restarts", 0)) for n, st in diagnostics.items() if n.endswith("fusion_node")),
            0,
        )
    )


def live_section(
    frames_in: int, lat_depth: list[float], lat_pose: list[float], span_s: float, diagnostics: dict
) -> dict:
    """report.json's ``live`` section (ATE filled in by finish_run from the live poses' trajectory)."""

    def pct(x, q):
        return float(np.percentile(x, q)) if len(x) else float("nan")

    drops = {}
    for name, st in sorted(diagnostics.items()):
        v = st["values"]
        drops[name.rsplit("/", 1)[-1]] = {
            k[len("drops_") :]: int(val) for k, val in v.items() if k.startswith("drops_")
        }
    return {
        "frames_in": int(frames_in),
        "depth_out": len(lat_depth),
        "poses_out": len(lat_pose),
        "pose_fps": len(lat_pose) / span_s if span_s > 0 else float("nan"),
        "depth_fps": len(lat_depth) / span_s if span_s > 0 else float("nan"),
        "latency_pose_p50_ms": pct(lat_pose, 50),
        "latency_pose_p90_ms": pct(lat_pose, 90),
        "latency_pose_max_ms": float(max(lat_pose)) if lat_pose else float("nan"),
        "latency_depth_p50_ms": pct(lat_depth, 50),
        "latency_depth_p90_ms": pct(lat_depth, 90),
        "latency_depth_max_ms": float(max(lat_depth)) if lat_depth else float("nan"),
        "drops": drops,
        "ate_mm": None,
    }


def _record_mask(rec: RunRecord, client: GraphClient, k: int, frame) -> None:
    """report.json's ``instruments`` section for a bag with exact masks: depth_node's stereo/instrument_mask of
    frame ``k`` (stamp ns) against the bag's; a depth frame that came without a mask counts as nothing masked."""
    gt = frame.gt_instrument_mask
    msg = client.mask.pop(k, None)
    if gt is None:
        return
    mask = None
    if msg is not None:
        mask = ma.image_to_array(msg[1]) > 0
        if mask.shape != gt.shape:  # published on the depth's decimated grid: back at the frame's size
            mask = resize_frame(mask.astype(np.uint8), None, gt.shape[::-1])[0] > 0
    rec.add_instruments(mask, gt)


_SEGMENT_FRAME = re.compile(r".+_[0-9]+")  # lapnav.tf_frames.segment_frame: <map_frame>_<k> for segment k > 0


def _record_frame(rec: RunRecord, outputs: OutputBag, recorder, frame, depth, pose, rectified: bool = False):
    """Depth metrics, outputs.mcap and rerun for one map frame; returns its pose (or None). ``rectified``: the
    bag's images are already rectified, so the left image is what the graph fused (written to outputs.mcap)."""
    T = None
    if depth is not None:
        h, w = frame.left.shape[:2]
        if depth.shape != (h, w) and grid_factor((w, h), depth.shape[::-1]) is not None:
            # published on a decimated grid (rectify_node publish_width): back at the frame's size as the
            # in-process pipeline returns it (nearest: every value a measured one), for metrics and outputs
            depth = resize_frame(depth, None, (w, h))[0]
        rec.add_depth(depth, frame.gt_depth)
        rec.add_quality(depth)
        outputs.depth(frame.index, frame.stamp, depth)
        if rectified:
            outputs.image(frame.index, frame.stamp, frame.left)
    if pose is not None and _SEGMENT_FRAME.fullmatch(pose[1].header.frame_id):
        # a pose in a newer map segment (map_<k>, until it is merged into map): not in map's trajectory and ATE,
        # which one alignment of map's poses measures (the in-process report evaluates segments apart)
        rec.statuses[frame.stamp] = f"posed in map segment {pose[1].header.frame_id} (live; not in the ATE of map)"
        pose = None
    if pose is not None:
        T = ma.pose_stamped_to_matrix(pose[1])
        rec.est[frame.stamp] = T
        outputs.pose(frame.stamp, T)
    if recorder is not None:
        recorder.log_frame(frame.index, frame.stamp, frame.left, depth, T)
    return T


def _save_and_localize(client: GraphClient, cfg, cam, rec, queries, outputs, recorder, log, quiet=True) -> None:
    from std_srvs.srv import Trigger

    from lapnav_interfaces.srv import Localize

    r = client.call(client.save, Trigger.Request(), 120.0)
    if not r.success:
        raise LapnavError(f"/lapnav/save_map failed: {r.message}")
    log(f"live: {r.message}")
    if not queries:
        return
    r = client.call(client.reload, Trigger.Request(), 120.0)
    if not r.success:
        raise LapnavError(f"/lapnav/reload_map failed: {r.message}")
    ok = 0
    static = read_mask(cfg.pipeline.static_mask) if cfg.pipeline.static_mask else None
    masker = InstrumentMasker() if cfg.pipeline.instrument_mask == "computed" else None
    for fr in bar(len(queries), "run-bag --live: localizing", unit="query", quiet=quiet, iterable=queries):
        req = Localize.Request()
        stamp = ma.sec_to_stamp(fr.stamp)
        req.image = ma.array_to_image(fr.left, None, stamp, LEFT_FRAME)
        req.camera_info = ma.model_to_camera_info(cam.left, stamp, LEFT_FRAME)
        rgb = as_rgb(fr.left)
        computed = masker.compute(rgb).mask if masker is not None else None
        mask = frame_mask(fr, cfg.pipeline.instrument_mask, static, computed)
        if mask is not None:
            req.mask = ma.array_to_image(np.where(mask, 255, 0).astype(np.uint8), "mono8", stamp)
        res = client.call(client.localize, req, 30.0)
        T = ma.pose_stamped_to_matrix(res.pose) if res.success else None
        ok += T is not None
        rec.add_ms("localize", res.elapsed_ms)
        rec.add_ms("localize_coarse", res.coarse_ms)
        rec.add_ms("localize_fine", res.fine_ms)
        rec.queries.append(
            QueryRecord(
                fr.stamp,
                T,
                fr.gt_pose,
                res.coarse_ms,
                res.fine_ms,
                res.elapsed_ms,
                res.message,
                cfg.localization.retrieval_n,
            )
        )
        outputs.query(fr.stamp, T)
        if recorder is not None:
            recorder.log_query(fr.index, T, None, T is not None)
    log(f"live: localized {ok}/{len(queries)} held-back frames over /localize")
