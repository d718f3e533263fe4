#!/usr/bin/env python3
"""Fault-injection figures of issue 13 (data safety).

``faults``: N randomized kill -9 injections across the write paths of lapnav, each on top of a previous good
artefact: save_map (the map + its localization database, what fusion_node's /lapnav/save_map runs), run-bag
(a whole result directory), import (a bag written by ``lapnav import-folder``) and database build
(``build_database`` into a map). The writer is a forked child of this (warm) process, killed with SIGKILL after a
random delay drawn over the measured duration of one write; then the artefact must load (the previous or the new
version) and the next start (``lapnav.durable.recover``, what every writer and reader runs) must leave no
temporary behind. Reported: kills that landed mid-write, cases where neither version loads, leftovers.

``concurrent``: a localization_node on one map directory while another process saves that directory in a loop
(fusion_node's save code), one client calls /lapnav/reload_map in a loop and 4 clients call /localize; counts
failed reloads and "no map loaded" answers. Baseline of the same run: the same load under a no-save phase; a
third phase saves the same map with its database copied in (many more swaps per second).

``soak``: the live graph (scripts/run_graph.sh) fed by ``lapnav replay --loop`` at the bag's rate for S seconds,
once with autosave every P seconds and once with autosave off (the baseline, same run): the gaps between
consecutive /lapnav/pose messages while frames arrive (p50, p99, p99.9, max), poses per second, and each node's
RSS (MB at the start and end, growth in MB/min by a least-squares line over the samples after the first minute).

    python bench/bench_faults.py faults --n 200
    python bench/bench_faults.py concurrent --seconds 60
    python bench/bench_faults.py soak --seconds 300 --autosave 5
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))


# ---------------------------------------------------------------- inputs
def make_map(n_kf: int = 8, seed: int = 3):
    from helpers import tissue as S
    from lapnav.localization.reference_map import map_from_ground_truth

    cam, frames = S.sequence("loop", n_kf, seed, scene=S.Scene(seed))
    return map_from_ground_truth(cam, frames), frames


def make_folder(root: Path, n: int = 12, w: int = 160, h: int = 128) -> Path:
    import cv2

    from lapnav.datasets.calibration_io import StereoCalibration, write_scared_calibration

    M = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    write_scared_calibration(
        root / "endoscope_calibration.yaml",
        StereoCalibration(M, np.zeros(5), M, np.zeros(5), np.eye(3), np.array([-0.004, 0, 0])),
    )
    rng = np.random.default_rng(0)
    for i in range(n):
        for side in ("left", "right"):
            cv2.imwrite(str(root / side / f"{i:04d}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return root


def make_sim_bag(path: Path) -> Path:
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    seq = simulate(SimConfig(width=160, height=128, frames=12, motion="follow", seed=3))
    write_sequence_bag(path, seq.camera, seq.frames, seq.gt_points)
    return path


# ---------------------------------------------------------------- the write paths and their checks
class Paths:
    def __init__(self, work: Path):
        from lapnav.localization import map_finalizer
        from lapnav.localization.descriptor import StudentDescriptor

        self.work = work
        from lapnav_ros.node_params import load_stage_config

        self.cfg = load_stage_config("localization_node")
        self.desc = StudentDescriptor.load(self.cfg.descriptor_weights, self.cfg.device, self.cfg.retrieval_grid)
        self.fin = map_finalizer(self.cfg, self.desc)
        self.map_data, _ = make_map()
        self.folder = make_folder(work / "folder")
        self.sim = make_sim_bag(work / "sim")
        self.targets = {
            "save_map": work / "map",
            "database": work / "dbmap",
            "import": work / "bag",
            "run_bag": work / "run",
        }
        from lapnav.mapdir import write_map

        write_map(self.targets["database"], self.map_data)  # a map whose database gets (re)built

    def write(self, kind: str) -> None:
        """One complete write of ``kind`` (run in the forked child)."""
        from lapnav.mapdir import write_map

        t = self.targets[kind]
        if kind == "save_map":
            write_map(t, self.map_data, finalize=self.fin)
        elif kind == "database":
            from lapnav.localization import build_database

            build_database(t, self.cfg, self.desc, force=True)
        elif kind == "import":
            from lapnav_ros.cli.main import main

            assert main(["import-folder", str(self.folder), "-o", str(t), "--quiet"]) == 0
        else:
            from lapnav_ros.cli.main import main

            with open(os.devnull, "w") as null:
                sys.stdout = null
                assert (
                    main(
                        [
                            "run-bag",
                            str(self.sim),
                            "-o",
                            str(t),
                            "--max-frames",
                            "8",
                            "--depth-source",
                            "ground_truth",
                            "--no-rerun",
                        ]
                    )
                    == 0
                )

    def loads(self, kind: str) -> bool:
        """The artefact at the target loads whole (either version)."""
        from lapnav.localization.database import load_database
        from lapnav.mapdir import read_map

        t = self.targets[kind]
        try:
            if kind in ("save_map", "database"):
                read_map(t)
                load_database(t)
            elif kind == "import":
                from lapnav_ros.sequence import read_sequence

                assert len(list(read_sequence(t))) == 12
            else:
                from lapnav_ros.bags import read_messages

                json.loads((t / "report.json").read_text())
                assert sum(1 for _ in read_messages(t / "outputs.mcap")) > 0
                read_map(t / "map")
                load_database(t / "map")
            return True
        except Exception as e:  # noqa: BLE001 - any failure to load counts
            print(f"  {kind}: does not load: {type(e).__name__}: {e}", flush=True)
            return False

    def leftovers(self, kind: str) -> list[Path]:
        from lapnav import durable

        t = self.targets[kind]
        found = list(durable.leftovers(t))
        if kind == "database":
            found += durable.leftovers(t / "localization")
        if kind == "run_bag" and t.is_dir():
            for name in ("map", "outputs.mcap", "report.json"):
                found += durable.leftovers(t / name)
        return found


def fork_write(paths: Paths, kind: str) -> int:
    pid = os.fork()
    if pid == 0:
        code = 0
        try:
            paths.write(kind)
        except BaseException:  # noqa: BLE001
            import traceback

            traceback.print_exc()
            code = 1
        os._exit(code)
    return pid


def run_faults(n: int, seed: int, out_json: Path | None) -> dict:
    import torch

    from lapnav import durable

    torch.set_num_threads(1)
    rng = random.Random(seed)
    work = Path(tempfile.mkdtemp(prefix="lapnav_faults_"))
    paths = Paths(work)
    kinds = list(paths.targets)
    dur = {}
    for k in kinds:  # a first whole version of each, timed
        t0 = time.perf_counter()
        pid = fork_write(paths, k)
        _, st = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(st) == 0, k
        dur[k] = time.perf_counter() - t0
        assert paths.loads(k), k
    print("one write: " + ", ".join(f"{k} {v:.2f} s" for k, v in dur.items()), flush=True)
    stats = {
        k: {
            "injections": 0,
            "mid_write": 0,
            "neither_loads": 0,
            "leftovers_after_next_start": 0,
            "leftovers_before_next_start": 0,
        }
        for k in kinds
    }
    t_start = time.perf_counter()
    for i in range(n):
        k = kinds[i % len(kinds)]
        s = stats[k]
        pid = fork_write(paths, k)
        time.sleep(rng.uniform(0.0, 1.05 * dur[k]))
        done_before = os.waitpid(pid, os.WNOHANG)[0] != 0
        if not done_before:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        s["injections"] += 1
        s["mid_write"] += not done_before
        s["leftovers_before_next_start"] += bool(paths.leftovers(k))
        durable.recover(paths.targets[k])  # the next start of any writer or reader
        if k == "database":
            durable.recover(paths.targets[k] / "localization")
        if k == "run_bag" and paths.targets[k].is_dir():
            for name in ("map", "outputs.mcap"):
                durable.recover(paths.targets[k] / name)
        ok = paths.loads(k)
        s["neither_loads"] += not ok
        left = paths.leftovers(k)
        s["leftovers_after_next_start"] += bool(left)
        if left:
            print(f"  {k}: leftovers {left}", flush=True)
        if (i + 1) % 20 == 0:
            print(f"{i + 1}/{n} injections ({time.perf_counter() - t_start:.0f} s)", flush=True)
    total = {key: sum(s[key] for s in stats.values()) for key in stats[kinds[0]]}
    res = {"injections": n, "seed": seed, "write_s": dur, "per_path": stats, "total": total}
    shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=1))
    if out_json:
        out_json.write_text(json.dumps(res, indent=1))
    return res


# ---------------------------------------------------------------- concurrent save + reload + /localize
SAVER = """
import sys, time
sys.path.insert(0, {root!r}); sys.path.insert(0, {test!r})
import pickle
from pathlib import Path
from lapnav.localization.database import publish_map
from lapnav.mapdir import write_map
m = pickle.load(open({pkl!r}, "rb"))
n = 0
if {fast!r}:   # the same map and its (valid) database copied in: many more swaps per second
    scratch = Path({path!r}).with_name("scratch")
    publish_map(scratch, m)
t_end = time.monotonic() + {seconds}
while time.monotonic() < t_end:
    if {fast!r}:
        write_map({path!r}, m, extra_dirs={{"localization": scratch / "localization"}})
    else:
        publish_map({path!r}, m)
    n += 1
print(n, flush=True)
"""


def run_concurrent(seconds: float, out_json: Path | None) -> dict:
    import pickle

    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from std_srvs.srv import Trigger

    import msg_adapters as ma
    from helpers.ros import stop_group
    from lapnav.localization.database import publish_map
    from lapnav_interfaces.srv import Localize

    work = Path(tempfile.mkdtemp(prefix="lapnav_conc_"))
    m, frames = make_map()
    path = work / "map"
    publish_map(path, m)
    (work / "m.pkl").write_bytes(pickle.dumps(m))
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.setdefault("ROS_DOMAIN_ID", os.environ.get("LAPNAV_TEST_DOMAIN_ID", "211"))
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    log = open(work / "loc.log", "w")
    node_p = subprocess.Popen(
        ["localization_node", "--ros-args", "-p", f"map_dir:={path}"],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    rclpy.init()
    node = rclpy.create_node("bench_faults")
    ex = MultiThreadedExecutor(num_threads=6)
    ex.add_node(node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    loc_clients = [node.create_client(Localize, "/localize") for _ in range(4)]
    rel = node.create_client(Trigger, "/lapnav/reload_map")
    res: dict = {}
    try:
        t_end = time.monotonic() + 120
        while not (rel.service_is_ready() and all(c.service_is_ready() for c in loc_clients)):
            assert time.monotonic() < t_end, "localization_node did not come up"
            time.sleep(0.2)
        reqs = []
        for fr in frames:
            r = Localize.Request()
            r.image = ma.array_to_image(fr.left, "rgb8")
            reqs.append(r)

        def phase(name: str, secs: float, with_saver: bool, fast: bool = False) -> dict:
            c = {
                "reload_ok": 0,
                "reload_failed": 0,
                "reload_messages": [],
                "localize": 0,
                "localize_ok": 0,
                "no_map_loaded": 0,
                "saves": 0,
            }
            stop = threading.Event()
            lock = threading.Lock()

            def localize_loop(cli, k):
                i = k
                while not stop.is_set():
                    r = cli.call(reqs[i % len(reqs)], timeout_sec=60)
                    i += 1
                    with lock:
                        c["localize"] += 1
                        c["localize_ok"] += bool(r and r.success)
                        c["no_map_loaded"] += bool(r and "no map loaded" in r.message)

            def reload_loop():
                while not stop.is_set():
                    r = rel.call(Trigger.Request(), timeout_sec=60)
                    with lock:
                        if r and r.success:
                            c["reload_ok"] += 1
                        else:
                            c["reload_failed"] += 1
                            if r and len(c["reload_messages"]) < 5:
                                c["reload_messages"].append(r.message)

            saver = None
            if with_saver:
                saver = subprocess.Popen(
                    [
                        sys.executable,
                        "-c",
                        SAVER.format(
                            root=str(ROOT),
                            test=str(ROOT / "test"),
                            pkl=str(work / "m.pkl"),
                            path=str(path),
                            seconds=secs,
                            fast=fast,
                        ),
                    ],
                    env=env,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            threads = [threading.Thread(target=localize_loop, args=(cli, k)) for k, cli in enumerate(loc_clients)]
            threads.append(threading.Thread(target=reload_loop))
            t0 = time.monotonic()
            for t in threads:
                t.start()
            if saver is not None:
                c["saves"] = int(saver.communicate(timeout=secs + 300)[0].strip() or 0)
            else:
                time.sleep(secs)
            stop.set()
            for t in threads:
                t.join(120)
            c["seconds"] = round(time.monotonic() - t0, 1)
            print(name, json.dumps(c), flush=True)
            return c

        res["baseline_no_saves"] = phase("baseline (no saves)", min(20.0, seconds / 3), False)
        res["concurrent"] = phase("save_map + reload_map + 4 /localize", seconds, True)
        res["concurrent_fast_saves"] = phase(
            "fast saves (database copied) + reload_map + 4 /localize", seconds / 2, True, fast=True
        )
        res["leftovers"] = [str(p) for p in __import__("lapnav.durable", fromlist=["x"]).leftovers(path)]
        res["node_alive"] = node_p.poll() is None
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown()
        stop_group(node_p, 15)
        log.close()
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=1))
    if out_json:
        out_json.write_text(json.dumps(res, indent=1))
    return res


def _node_pids(graph_pid: int) -> dict[str, int]:
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")[:2]
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) == graph_pid:
            name = next((Path(c.decode()).name for c in cmd if c.decode().endswith("_node")), None)
            if name:
                out[name] = int(d)
    return out


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def soak_once(bag: Path, seconds: float, autosave: float, tmp: Path) -> dict:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped

    from helpers.ros import RosTestNode, ros_env, stop_group
    from lapnav_ros.qos import RELIABLE_QOS

    tmp.mkdir(parents=True, exist_ok=True)
    extra = tmp / "autosave.yaml"
    extra.write_text(f"/**/fusion_node:\n  ros__parameters:\n    autosave_period: {float(autosave)!r}\n")
    env = ros_env(tmp)
    env["ROS_DOMAIN_ID"] = str(random.randint(100, 200))
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    log = open(tmp / "run_graph.log", "w")
    graph = subprocess.Popen(
        [
            str(ROOT / "scripts" / "run_graph.sh"),
            "--map-dir",
            str(tmp / "map"),
            "--log-dir",
            str(tmp / "logs"),
            "--params-file",
            str(extra),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    ros = RosTestNode("bench_soak")
    arrivals: list[float] = []
    ros.node.create_subscription(PoseStamped, "/lapnav/pose", lambda m: arrivals.append(time.monotonic()), RELIABLE_QOS)
    fusion_diag: dict = {}
    keyframes: list[tuple[float, float]] = []  # (time, the map's keyframes) from fusion_node's /diagnostics
    heap: dict[
        str, list
    ] = {}  # node -> [(t, rss, in use, kept)] from each node's /diagnostics (allocator.heap_figures)

    def on_diag(msg):
        from msg_adapters.diagnostics import diagnostics_to_dict

        d = diagnostics_to_dict(msg)
        fusion_diag.update({k: v for k, v in d.items() if k.endswith("fusion_node")})
        for st in (v for k, v in d.items() if k.endswith("fusion_node")):
            if "keyframes" in st["values"]:
                keyframes.append((time.monotonic(), float(st["values"]["keyframes"])))
        for name, st in d.items():
            v = st["values"]
            if "heap_in_use_mb" in v:
                row = (time.monotonic(), float(v["rss_mb"]), float(v["heap_in_use_mb"]), float(v["heap_free_mb"]))
                heap.setdefault(name.rsplit("/", 1)[-1], []).append(row)

    ros.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, RELIABLE_QOS)
    replay = None
    rss: dict[str, list] = {}
    try:
        ros.spin_until(lambda: False, 8.0)
        replay = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lapnav_ros.cli.main",
                "replay",
                str(bag),
                "--loop",
                "--quiet",
                "--wait-subscribers",
                "1",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        ros.spin_until(lambda: len(arrivals) > 0, 60.0)
        t0 = time.monotonic()
        pids = _node_pids(graph.pid)
        next_sample = t0
        while time.monotonic() - t0 < seconds:
            ros.spin_until(lambda: False, 0.05)
            if time.monotonic() >= next_sample:
                next_sample += 5.0
                for n, pid in pids.items():
                    rss.setdefault(n, []).append((time.monotonic() - t0, _rss_mb(pid)))
        t1 = time.monotonic()
    finally:
        if replay is not None:
            replay.terminate()
            replay.wait(10)
        ros.close()
        stop_group(graph, 60)
        log.close()
    a = np.array([x for x in arrivals if t0 <= x <= t1])
    gaps = np.diff(a) * 1e3 if len(a) > 1 else np.zeros(1)

    def growth(t, m):  # MB/min, a least-squares line over the samples after the first minute
        late = t >= 60.0
        return float(np.polyfit(t[late], m[late], 1)[0] * 60.0) if late.sum() >= 3 else float("nan")

    mem = {}
    for n, samples in rss.items():
        t, m = np.array(samples).T
        mem[n] = {"start_mb": float(m[0]), "end_mb": float(m[-1]), "growth_mb_per_min": growth(t, m)}
        h = np.array([r for r in heap.get(n, []) if t0 <= r[0] <= t1])
        if len(h) >= 3:  # where it is: malloc'd and in use (a leak) or freed and kept by the allocator
            th = h[:, 0] - t0
            for j, k in ((2, "heap_in_use"), (3, "heap_kept")):
                mem[n][k] = {
                    "start_mb": float(h[0, j]),
                    "end_mb": float(h[-1, j]),
                    "growth_mb_per_min": growth(th, h[:, j]),
                }
    return {
        "autosave_s": autosave,
        "seconds": t1 - t0,
        "poses": int(len(a)),
        "poses_per_s": len(a) / (t1 - t0),
        "gap_ms": {q: float(np.percentile(gaps, p)) for q, p in (("p50", 50), ("p99", 99), ("p99.9", 99.9))}
        | {"max": float(gaps.max())},
        "rss": mem,
        "autosaves": {k: v for st in fusion_diag.values() for k, v in st["values"].items() if k.startswith("map_save")},
        # the map's keyframes at each minute of the run, and the maps a save copied aside (map-previous-*)
        "keyframes_per_minute": [
            next((k for t, k in keyframes if t >= t0 + 60 * m), None) for m in range(int((t1 - t0) // 60) + 1)
        ],
        "maps_kept_aside": len(list(tmp.glob("map-previous-*"))),
        "map_at_end": {
            k: v
            for st in fusion_diag.values()
            for k, v in st["values"].items()
            if k in ("surfels", "keyframes", "reloc_keyframes")
        },
    }


def run_soak(seconds: float, autosave: float, out_json: Path | None, baseline: bool = True) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_soak_"))
    try:
        from lapnav.sim import SimConfig, simulate
        from lapnav_ros.sequence import write_sequence_bag

        seq = simulate(SimConfig(width=640, height=512, frames=120, motion="loop", seed=3, fps=15.0))
        write_sequence_bag(tmp / "bag", seq.camera, seq.frames, seq.gt_points)
        res = {"autosave": soak_once(tmp / "bag", seconds, autosave, tmp / "on")}
        if baseline:
            res["baseline (autosave off)"] = soak_once(tmp / "bag", seconds, 0.0, tmp / "off")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res, indent=1))
    if out_json:
        out_json.write_text(json.dumps(res, indent=1))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", help="default: faults (what bench/run_all.py runs)")
    f = sub.add_parser("faults")
    f.add_argument("--n", type=int, default=200)
    f.add_argument("--seed", type=int, default=13)
    f.add_argument("--json", type=Path, default=None)
    c = sub.add_parser("concurrent")
    c.add_argument("--seconds", type=float, default=60.0)
    c.add_argument("--json", type=Path, default=None)
    k = sub.add_parser("soak")
    k.add_argument("--seconds", type=float, default=300.0)
    k.add_argument("--autosave", type=float, default=5.0)
    k.add_argument("--json", type=Path, default=None)
    k.add_argument("--no-baseline", action="store_true", help="skip the autosave-off run")
    a = ap.parse_args()
    if a.what is None:  # no sub-command (bench/run_all.py): the fault injections with their defaults
        a = ap.parse_args(["faults"])
    if a.what == "faults":
        run_faults(a.n, a.seed, a.json)
    elif a.what == "soak":
        run_soak(a.seconds, a.autosave, a.json, not a.no_baseline)
    else:
        run_concurrent(a.seconds, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
