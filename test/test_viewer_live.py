"""The live viewer against the running graph on the bundled bag (issue 32): ``lapnav view --save`` started before
the graph records image, depth, confidence, map, camera pose, path, tracking state and diagnostics with sensible
values (each pose equal to /lapnav/pose, the map in front of the camera), marks the gap when the graph stops, and
goes on recording a restarted graph."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from helpers.ros import ROOT, RosTestNode, ros_env, stop_group

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(420)]

BAG = ROOT / "bags" / "sample_sim"


def _sec(v) -> float:
    """A timeline value read back (pandas Timedelta for the bag's own stamps, Timestamp for epoch ones)."""
    return v.total_seconds() if hasattr(v, "total_seconds") else v.value * 1e-9


def _graph(tmp, name):
    log = open(tmp / f"graph_{name}.log", "w")
    p = subprocess.Popen(
        [str(ROOT / "scripts" / "run_graph.sh"), "--map-dir", str(tmp / f"map_{name}"), "--log-dir", str(tmp / name)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=ros_env(tmp),
        start_new_session=True,
    )
    return p, log


def _replay(tmp) -> None:
    # half the bag's rate: on the loaded 2-core test machine the graph otherwise drops most of the 20 frames
    r = subprocess.run(
        [sys.executable, "-m", "lapnav_ros.cli.main", "replay", str(BAG), "--quiet", "--wait-subscribers", "1"]
        + ["--wait-graph", "--rate", "0.5"],  # the bag is 1 s long: a node not yet matched would miss most of it
        capture_output=True,
        text=True,
        timeout=120,
        env=ros_env(tmp),
    )
    assert r.returncode == 0, r.stderr[-2000:]


def _graph_run(ros, tmp, name, poses) -> tuple[float, int]:
    """Start a graph, replay the bag into it, stop it; (wall time it was up, poses it published)."""
    from std_srvs.srv import Trigger

    graph, log = _graph(tmp, name)
    try:
        save = ros.node.create_client(Trigger, "/lapnav/save_map")
        assert ros.spin_until(save.service_is_ready, 120, graph), f"graph {name} not up"
        depth_log = tmp / name / "depth_node.log"  # (up after its warm-up, or after a respawn)
        assert ros.spin_until(lambda: "depth_node ready" in depth_log.read_text(), 120, graph), depth_log.read_text()
        ros.node.destroy_client(save)
        t_up, n0 = time.time(), len(poses)
        _replay(tmp)
        ros.spin_until(lambda: False, 3.0)
        return t_up, len(poses) - n0
    finally:
        stop_group(graph, 20)
        log.close()


def test_viewer_records_the_running_graph_and_its_restart(tmp_path):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    import msg_adapters as ma
    from lapnav.geometry import inv_T
    from lapnav.viewer.readback import read_rrd

    rrd = tmp_path / "view.rrd"
    vlog = open(tmp_path / "view.log", "w")
    viewer = subprocess.Popen(  # before the graph
        [sys.executable, "-m", "lapnav_ros.cli.main", "view", "--save", str(rrd)],
        stdout=vlog,
        stderr=subprocess.STDOUT,
        env=ros_env(tmp_path),
        start_new_session=True,
    )
    ros = RosTestNode()
    poses: list = []
    try:
        # deep: the test does not spin while a replay runs, and every pose must be kept for the comparison
        keep_all = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        ros.node.create_subscription(PoseStamped, "/lapnav/pose", lambda m: poses.append((time.time(), m)), keep_all)
        t_a, n_a = _graph_run(ros, tmp_path, "a", poses)
        ros.spin_until(lambda: False, 4.0)  # the graph is down longer than stale_after (3 s)
        t_b, n_b = _graph_run(ros, tmp_path, "b", poses)
        assert n_a >= 5 and n_b >= 5, (n_a, n_b)
    finally:
        ros.close()
        stop_group(viewer, 20)
        vlog.close()
    log = (tmp_path / "view.log").read_text()
    assert viewer.returncode == 0, log[-3000:]
    assert "recording to" in log and "shown in" in log, log[-3000:]

    rows = read_rrd(rrd)
    missing = [
        e
        for e in (
            "/map/camera",
            "/map/camera/left",
            "/map/camera/left/image",
            "/map/camera/left/depth",
            "/map/camera/left/confidence",
            "/map/camera/right",
            "/map/surfels",
            "/map/trajectory",
            "/tracking",
            "/tracking/log",
            "/diagnostics/processed_hz/fusion_node",
            "/diagnostics/latency_p50_ms/depth_node",
        )
        if e not in rows
    ]
    assert not missing, (missing, sorted(rows))

    # each pose the viewer logged is the /lapnav/pose of its stamp in its run (the two runs replay the same stamps;
    # the test's subscriber may miss a graph's very first pose, as the viewer may: compared where both got it)
    def run(t):
        return 0 if t < t_b else 1

    published = {}
    for t, p in poses:
        published[(run(t), round(ma.stamp_to_sec(p.header.stamp), 6))] = ma.pose_stamped_to_matrix(p)
    logged = [r for r in rows["/map/camera"] if "stamp" in r]
    both = 0
    for r in logged:
        T = published.get((run(_sec(r["time"])), round(_sec(r["stamp"]), 6)))
        if T is None:
            continue
        R = np.array(r["Transform3D:mat3x3"][0]).reshape(3, 3).T  # rerun stores mat3x3 column-major
        xyz = np.array(r["Transform3D:translation"][0])
        assert np.allclose(T[:3, 3], xyz, atol=1e-6) and np.allclose(T[:3, :3], R, atol=1e-5), (r["stamp"], xyz, T)
        both += 1
    # the viewer thins the frustum to pose_rate (10) per second of stamp time: what it would keep of the published
    # (from the restarted graph at least as large a share as before the thinning: 5 of ~18 poses)
    from lapnav.viewer import StampGate, ViewerConfig

    kept = []
    for k in (0, 1):
        gate = StampGate(ViewerConfig().pose_rate)
        kept.append(sum(gate(st) for st in sorted(st for (r, st) in published if r == k)))
    assert both >= 0.8 * sum(kept) and both >= 0.9 * len(logged), (both, kept, len(published), len(logged))
    logged_b = len([r for r in logged if _sec(r["time"]) > t_b])
    print(f"frusta logged {len(logged)} (from the restarted graph {logged_b}), kept of the published {kept}")
    assert logged_b >= max(2, 0.3 * kept[1]), ("too little recorded from the restarted graph", logged_b, kept)

    # images and layers: real pictures, depth in the scene's range (the sim camera looks at tissue ~5 cm away)
    imgs = [r for r in rows["/map/camera/left/image"] if r.get("Image:buffer")]  # raw RGB (jpeg_quality 0)
    assert len(imgs) >= 4
    rgb = np.frombuffer(bytes(imgs[-1]["Image:buffer"][0]), np.uint8)
    assert rgb.size == 256 * 320 * 3 and rgb.std() > 5
    depths = [r for r in rows["/map/camera/left/depth"] if r.get("DepthImage:buffer")]
    d = np.frombuffer(bytes(depths[-1]["DepthImage:buffer"][0]), np.uint16)
    assert (d > 0).mean() > 0.3 and 20 < np.median(d[d > 0]) < 200, (d > 0).mean()

    # the map lies in front of the camera that built it
    maps = [r for r in rows["/map/surfels"] if r.get("Points3D:positions")]
    assert maps
    last = maps[-1]
    pts = np.array(last["Points3D:positions"], np.float64)
    assert len(pts) > 1000 and len(last["Points3D:colors"]) == len(pts)
    t_map = _sec(last["stamp"])
    stamp = min((k for k in published if k[0] == 1), key=lambda k: abs(k[1] - t_map))  # run b's pose nearest
    T = published[stamp]
    z = (inv_T(T) @ np.c_[pts, np.ones(len(pts))].T)[2]
    assert (z > 0).mean() > 0.95 and 0.02 < np.median(z) < 0.2, ((z > 0).mean(), np.median(z))

    # the tracking state: tracking in both runs, 'no data' between them
    states = sorted((r for r in rows["/tracking"] if r.get("StateChange:state")), key=lambda r: _sec(r["time"]))
    seq = [(r["StateChange:state"][0], _sec(r["time"])) for r in states]
    assert any(s == "tracking" and t < t_b for s, t in seq), seq
    gap = [t for s, t in seq if s == "no data"]
    assert gap and t_a < gap[0] < t_b, (seq, t_a, t_b)
    assert any(s == "tracking" and t > gap[0] for s, t in seq), seq
    hz = [r["Scalars:scalars"][0] for r in rows["/diagnostics/processed_hz/fusion_node"]]
    assert max(hz) > 1.0, hz
