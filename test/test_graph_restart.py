"""A graph that survives a crash (issue 33): kill -9 of fusion_node during a live run (scripts/run_graph.sh fed by
`lapnav replay`): run_graph.sh starts it again while the other nodes keep running (/localize stays up), the new
fusion_node continues the map in its map_dir (relocalized in it: its first pose is on the old trajectory, within
1 mm of the truth in the same map frame) and the map on disk never shrinks; then kill -9 of depth_node: respawned,
and poses come again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers.ros import ROOT, RosTestNode, ros_env, stop_group

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def _children(pid: int, name: str) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().decode(errors="replace").split("\0")[:2]
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) == pid and any(Path(c).name == name for c in cmd):
            out.append(int(d))
    return out


def _replay(bag: Path, tmp: Path, rate: float = 0.5) -> None:
    r = subprocess.run(
        # at half the bag's rate: on a loaded 2-core machine the graph's start-up otherwise drops the first frames
        [
            sys.executable,
            "-m",
            "lapnav_ros.cli.main",
            "replay",
            str(bag),
            "--quiet",
            "--wait-subscribers",
            "1",
            "--wait-graph",
            "--rate",
            str(rate),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=ros_env(tmp),
    )
    assert r.returncode == 0, r.stderr[-2000:]


def test_kill_9_fusion_node_it_is_respawned_and_continues_its_map(tmp_path):
    from geometry_msgs.msg import PoseStamped
    from std_srvs.srv import Trigger

    import msg_adapters as ma
    from lapnav.geometry import inv_T
    from lapnav.sim import SimConfig, simulate
    from lapnav_interfaces.srv import Localize
    from lapnav_ros.qos import RELIABLE_QOS
    from lapnav_ros.sequence import write_sequence_bag

    seq = simulate(SimConfig(width=320, height=256, frames=52, motion="follow", seed=3, fps=8.0))
    frames = list(seq.frames)
    write_sequence_bag(tmp_path / "a", seq.camera, frames[:24], seq.gt_points)
    write_sequence_bag(tmp_path / "b", seq.camera, frames[28:40], None)  # 4 frames lost while it restarts
    gt = {round(f.stamp, 6): f.gt_pose for f in frames}

    map_dir, logs = tmp_path / "map", tmp_path / "logs"
    graph_log = open(tmp_path / "run_graph.log", "w")
    graph = subprocess.Popen(
        [str(ROOT / "scripts" / "run_graph.sh"), "--map-dir", str(map_dir), "--log-dir", str(logs)],
        stdout=graph_log,
        stderr=subprocess.STDOUT,
        env=ros_env(tmp_path),
        start_new_session=True,
    )
    ros = RosTestNode()
    poses: list = []
    try:
        ros.node.create_subscription(PoseStamped, "/lapnav/pose", poses.append, RELIABLE_QOS)
        save = ros.node.create_client(Trigger, "/lapnav/save_map")
        loc = ros.node.create_client(Localize, "/localize")
        assert ros.spin_until(lambda: save.service_is_ready() and loc.service_is_ready(), 90, graph), "graph not up"
        _replay(tmp_path / "a", tmp_path)
        ros.spin_until(lambda: False, 2.0)
        r = ros.call(save, Trigger.Request(), 60.0)
        assert r.success, r.message
        before = json.loads((map_dir / "manifest.json").read_text())["surfels"]
        n_before = len(poses)
        assert n_before >= 5, n_before

        pids = _children(graph.pid, "fusion_node")
        assert len(pids) == 1, [Path(f"/proc/{p}/cmdline").read_bytes() for p in pids]
        pid = pids[0]
        other = {n: _children(graph.pid, n) for n in ("rectify_node", "depth_node", "localization_node")}
        os.kill(pid, signal.SIGKILL)
        assert ros.spin_until(lambda: "fusion_node (pid" in (tmp_path / "run_graph.log").read_text(), 20), "no respawn"
        assert ros.spin_until(lambda: _children(graph.pid, "fusion_node") not in ([], [pid]), 20)
        assert graph.poll() is None
        assert {n: _children(graph.pid, n) for n in other} == other, "the other nodes must keep running"
        assert ros.call(loc, Localize.Request(), 30.0).message  # /localize still answers (no map loaded yet)
        # the new node is up when it says so a second time (a respawn appends to the node's log)
        up = ros.spin_until(lambda: (logs / "fusion_node.log").read_text().count("fusion_node ready") >= 2, 60)
        assert up, (logs / "fusion_node.log").read_text()[-3000:]
        ros.spin_until(lambda: False, 1.0)
        # at a quarter of its rate: the restarted node relocalizes in the map first (0.5-2 s on a loaded machine),
        # and the frames that come meanwhile are dropped (4 of 12 posed at half the rate under load)
        _replay(tmp_path / "b", tmp_path, rate=0.25)
        ros.spin_until(lambda: False, 2.0)
        # map = the first camera the graph posed (the replay's first frames may come before its camera_info)
        p0 = poses[0]
        T_world_map = gt[round(ma.stamp_to_sec(p0.header.stamp), 6)] @ inv_T(ma.pose_stamped_to_matrix(p0))
        after_poses = poses[n_before:]
        assert len(after_poses) >= 5, len(after_poses)
        errs = []
        for p in after_poses:
            T = ma.pose_stamped_to_matrix(p)
            G = inv_T(T_world_map) @ gt[round(ma.stamp_to_sec(p.header.stamp), 6)]
            errs.append(float(np.linalg.norm(T[:3, 3] - G[:3, 3])))
        print(
            f"poses after the restart: {len(errs)}, first {errs[0] * 1e3:.3f} mm, median {np.median(errs) * 1e3:.3f} mm"
        )
        assert errs[0] < 1e-3, errs  # the first pose after the restart: on the old trajectory, same map frame
        assert np.median(errs) < 1e-3, errs
        r = ros.call(save, Trigger.Request(), 60.0)
        assert r.success, r.message
        after = json.loads((map_dir / "manifest.json").read_text())["surfels"]
        assert after >= before, (before, after)  # continued, not replaced by a new smaller map
        log = (logs / "fusion_node.log").read_text()
        assert "continuing the saved map" in log, log[-3000:]

        # kill -9 of depth_node: respawned, and the (unrestarted) fusion_node poses the next frames again
        (dpid,) = _children(graph.pid, "depth_node")
        os.kill(dpid, signal.SIGKILL)
        assert ros.spin_until(lambda: _children(graph.pid, "depth_node") not in ([], [dpid]), 20), "no respawn"
        up = ros.spin_until(lambda: (logs / "depth_node.log").read_text().count("depth_node ready") >= 2, 60)
        assert up, (logs / "depth_node.log").read_text()[-3000:]
        ros.spin_until(lambda: False, 1.0)
        n = len(poses)
        write_sequence_bag(tmp_path / "c", seq.camera, frames[40:], None)
        _replay(tmp_path / "c", tmp_path)
        ros.spin_until(lambda: False, 2.0)
        assert len(poses) - n >= 2, "no poses after depth_node's restart"
        assert graph.poll() is None
    finally:
        ros.close()
        stop_group(graph, 30)
        graph_log.close()
