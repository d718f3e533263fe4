"""What the live viewer costs (issue 32): its own CPU at 20 frames/s in, and the graph's poses/s and image->pose
latency with and without it, in the same graph run, viewer-off and viewer-on windows interleaved.

The test runs one short off/on pair and checks the viewer's own CPU (CPU time of its process over the window)
against a regression guard, a fifth of one core (the issue's bound, a tenth, is the script's figure). The full
measurement (docs/figures.md) is this file run as a script::

    python test/test_viewer_cost.py [--pairs 4] [--seconds 20] [--json OUT]

A window starts ``SETTLE`` s after the viewer started or stopped (its start-up and fusion_node's first surfel
cloud are not counted). Latency = arrival of a /lapnav/pose - arrival of the camera_info of the same stamp (the
replay publishes it with the image).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from helpers.ros import ROOT, RosTestNode, ros_env, stop_group  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(420)]

FPS = 20.0
SETTLE = 6.0
TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system) of process ``pid`` and its waited-for children so far."""
    f = Path(f"/proc/{pid}/stat").read_text()
    v = f[f.rindex(")") + 2 :].split()
    return (int(v[11]) + int(v[12]) + int(v[13]) + int(v[14])) / TICK


def graph_cpu(graph_pid: int) -> dict[str, float]:
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) != graph_pid:
            continue
        name = next((Path(c).name for c in cmd if c.endswith("_node")), None)
        if name:
            out[name] = cpu_seconds(int(d))
    return out


def make_bag(path: Path, frames: int) -> Path:
    """A looping sim flight at 20 frames/s, the bundled bag's size (320x256): looped replay stays continuous."""
    if not path.exists():
        from lapnav.sim import SimConfig, simulate
        from lapnav_ros.sequence import write_sequence_bag

        seq = simulate(SimConfig(width=320, height=256, frames=frames, motion="loop", seed=3, fps=FPS))
        write_sequence_bag(path, seq.camera, seq.frames, seq.gt_points)
    return path


class Probe:
    """Arrival times of /stereo/left/camera_info and /lapnav/pose by stamp, on a RosTestNode."""

    def __init__(self, ros: RosTestNode):
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import CameraInfo

        from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
        from msg_adapters.stamps import stamp_to_ns

        self.ros, self.info, self.pose = ros, {}, {}
        ros.node.create_subscription(
            CameraInfo,
            "/stereo/left/camera_info",
            lambda m: self._note(self.info, stamp_to_ns(m.header.stamp)),
            SENSOR_QOS,
        )
        ros.node.create_subscription(
            PoseStamped, "/lapnav/pose", lambda m: self._note(self.pose, stamp_to_ns(m.header.stamp)), RELIABLE_QOS
        )

    @staticmethod
    def _note(d, k):
        d.setdefault(k, time.monotonic())

    def window(self, t0: float, t1: float) -> dict:
        poses = [(k, t) for k, t in self.pose.items() if t0 <= t < t1]
        lat = [1e3 * (t - self.info[k]) for k, t in poses if k in self.info]
        n_in = sum(1 for t in self.info.values() if t0 <= t < t1)
        return {
            "frames_in_per_s": n_in / (t1 - t0),
            "poses_per_s": len(poses) / (t1 - t0),
            "latency_p50_ms": float(np.median(lat)) if lat else float("nan"),
            "latency_p90_ms": float(np.percentile(lat, 90)) if lat else float("nan"),
        }


def measure(tmp: Path, pairs: int, seconds: float, viewer_args=("--save",), log=print) -> dict:
    """Windows off, on, off, on, ... (``pairs`` of each) in one graph run fed at 20 frames/s."""
    from std_srvs.srv import Trigger

    env = ros_env(tmp)
    bag = make_bag(tmp / "bag20", 200)
    glog = open(tmp / "graph.log", "w")
    graph = subprocess.Popen(
        [str(ROOT / "scripts" / "run_graph.sh"), "--map-dir", str(tmp / "map"), "--log-dir", str(tmp / "logs")],
        stdout=glog,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    ros = RosTestNode()
    replay = viewer = None
    rows = []
    try:
        probe = Probe(ros)
        save = ros.node.create_client(Trigger, "/lapnav/save_map")
        assert ros.spin_until(save.service_is_ready, 120, graph), "graph not up"
        replay = subprocess.Popen(
            [sys.executable, "-m", "lapnav_ros.cli.main", "replay", str(bag), "--loop", "--quiet"]
            + ["--wait-subscribers", "1"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        ros.spin_until(lambda: False, 25.0)  # the graph warms up (the camera size, the map starts)
        for i in range(2 * pairs):
            on = i % 2 == 1
            if on:
                args = [a if a != "--save" else f"--save={tmp / f'view{i}.rrd'}" for a in viewer_args]
                vlog = open(tmp / f"view{i}.log", "w")
                viewer = subprocess.Popen(
                    [sys.executable, "-m", "lapnav_ros.cli.main", "view", *args],
                    stdout=vlog,
                    stderr=subprocess.STDOUT,
                    env=env,
                    start_new_session=True,
                )
            ros.spin_until(lambda: False, SETTLE)
            t0, c0 = time.monotonic(), graph_cpu(graph.pid)
            v0 = cpu_seconds(viewer.pid) if on else 0.0
            ros.spin_until(lambda: False, seconds)
            t1, c1 = time.monotonic(), graph_cpu(graph.pid)
            row = {"viewer": on, **probe.window(t0, t1)}
            row["graph_cpu_pct"] = {k: round(100 * (c1[k] - c0.get(k, 0.0)) / (t1 - t0), 1) for k in c1}
            if on:
                row["viewer_cpu_pct"] = 100 * (cpu_seconds(viewer.pid) - v0) / (t1 - t0)
                stop_group(viewer, 20)
                vlog.close()
                row["viewer_exit"] = viewer.returncode
                if viewer.returncode != 0:  # what it said, for the failure
                    row["viewer_log"] = (tmp / f"view{i}.log").read_text(errors="replace")[-3000:]
                viewer = None
            rows.append(row)
            log(json.dumps(row))
    finally:
        if viewer is not None:
            stop_group(viewer)
        if replay is not None:
            stop_group(replay)
        ros.close()
        stop_group(graph, 20)
        glog.close()
    return summarize(rows)


def summarize(rows: list[dict]) -> dict:
    off = [r for r in rows if not r["viewer"]]
    on = [r for r in rows if r["viewer"]]
    out = {"windows": rows}
    for k in ("frames_in_per_s", "poses_per_s", "latency_p50_ms", "latency_p90_ms"):
        a, b = np.nanmedian([r[k] for r in off]), np.nanmedian([r[k] for r in on])
        out[k] = {"off": float(a), "on": float(b), "on_over_off": float(b / a) if a else float("nan")}
    out["viewer_cpu_pct"] = {
        "median": float(np.median([r["viewer_cpu_pct"] for r in on])),
        "max": float(max(r["viewer_cpu_pct"] for r in on)),
    }
    return out


def test_viewer_cpu_stays_bounded_at_20_fps(tmp_path):
    """A guard against gross regressions (such as the 0.1 s deserialisation of /lapnav/path per fused pose the
    viewer once had): at most a fifth of a core in one 15 s window. The issue's figure, a tenth of a core, is
    measured by this file run as a script (docs/figures.md: 7.6-8.1 % on a quiet machine); one CI window measured
    10.9 %, so the figure is not a pass/fail test here."""
    res = measure(tmp_path, pairs=1, seconds=15.0)
    on = [r for r in res["windows"] if r["viewer"]][0]
    assert on["viewer_exit"] == 0, on.get("viewer_log")
    assert res["frames_in_per_s"]["on"] > 0.8 * FPS, res  # the camera really came at 20 frames/s
    assert res["viewer_cpu_pct"]["max"] <= 20.0, res
    assert res["poses_per_s"]["on"] > 0, res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--web", action="store_true", help="the viewer serves the web viewer too (no browser attached)")
    ap.add_argument("--no-map", action="store_true", help="the viewer without the surfel map")
    ap.add_argument("--nice", type=int, default=None, help="the viewer's niceness (default: its own default)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/lapnav_viewer_cost"))
    a = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", "177")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_LOG_DIR", str(a.tmp / "ros-log"))
    a.tmp.mkdir(parents=True, exist_ok=True)
    args = ("--save", "--web") if a.web else ("--save",)
    args += ("--no-map",) if a.no_map else ()
    args += (f"--nice={a.nice}",) if a.nice is not None else ()
    res = measure(a.tmp, a.pairs, a.seconds, args, log=lambda s: print(s, flush=True))
    print(json.dumps({k: v for k, v in res.items() if k != "windows"}, indent=1))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
