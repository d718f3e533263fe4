"""CPU per frame-sized message over DDS between two lapnav processes, with and without the allocator setting
of lapnav_ros/allocator.py (frame buffers reused instead of faulted in again per message).

One publisher process sends rgb8 images at --rate Hz (sensor-data QoS, lapnav's Fast DDS profile), one subscriber
process takes each one and turns it into an array, as depth_node and fusion_node do. Each process reports its
own CPU time per message. Both settings are measured in the same invocation, alternating, --repeats times.

    python bench/bench_transport.py --sizes 640x512,1280x1024 --messages 100 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _child(role: str, w: int, h: int, n: int, rate: float) -> None:
    sys.path.insert(0, ROOT)
    from lapnav_ros.node_base import ensure_local_ros_env

    ensure_local_ros_env()  # discovery profile + the allocator setting (or not: LAPNAV_KEEP_BUFFERS)
    import numpy as np
    import rclpy
    from sensor_msgs.msg import Image

    import msg_adapters as ma
    from lapnav_ros.qos import SENSOR_QOS

    rclpy.init()
    node = rclpy.create_node(f"bench_transport_{role}")
    if role == "pub":
        pub = node.create_publisher(Image, "bench_transport", SENSOR_QOS)
        img = np.random.default_rng(0).integers(0, 255, (h, w, 3), np.uint8)
        t_wait = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < t_wait:
            time.sleep(0.05)
        time.sleep(0.5)
        c0, t0 = time.process_time(), time.monotonic()
        for i in range(n):
            pub.publish(ma.array_to_image(img, "rgb8", i * 0.05, "x"))
            time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))
        print(json.dumps({"cpu_ms": (time.process_time() - c0) / n * 1e3, "n": n}), flush=True)
        time.sleep(1.0)
    else:
        got, first, last = [0], [None], [time.monotonic()]

        def on_image(msg):
            if first[0] is None:
                first[0] = time.process_time()
            ma.image_to_pixels(msg)
            got[0] += 1
            last[0] = time.monotonic()

        node.create_subscription(Image, "bench_transport", on_image, SENSOR_QOS)
        t_end = time.monotonic() + 25 + n / rate
        while time.monotonic() < t_end and got[0] < n and not (got[0] and time.monotonic() - last[0] > 2.0):
            rclpy.spin_once(node, timeout_sec=0.1)  # until all came, or none for 2 s after the first
        cpu = (time.process_time() - (first[0] or time.process_time())) / max(1, got[0]) * 1e3
        print(json.dumps({"cpu_ms": cpu, "n": got[0]}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def _run_pair(w: int, h: int, n: int, rate: float, keep: bool, domain: int) -> dict:
    env = dict(os.environ, LAPNAV_KEEP_BUFFERS="1" if keep else "0", ROS_DOMAIN_ID=str(domain))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    args = [sys.executable, os.path.abspath(__file__), "--child"]
    sub = subprocess.Popen(
        args + ["sub", str(w), str(h), str(n), str(rate)], env=env, stdout=subprocess.PIPE, text=True
    )
    time.sleep(0.5)
    pub = subprocess.run(args + ["pub", str(w), str(h), str(n), str(rate)], env=env, capture_output=True, text=True)
    out_sub, _ = sub.communicate(timeout=120)
    if pub.returncode or sub.returncode:
        raise SystemExit(f"bench_transport: a child failed: {pub.stderr.strip().splitlines()[-1:]}")
    p, s = json.loads(pub.stdout.strip().splitlines()[-1]), json.loads(out_sub.strip().splitlines()[-1])
    return {"pub_cpu_ms": p["cpu_ms"], "sub_cpu_ms": s["cpu_ms"], "received": s["n"], "sent": p["n"]}


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        role, w, h, n, rate = sys.argv[2:7]
        _child(role, int(w), int(h), int(n), float(rate))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="640x512,1280x1024", help="comma list of WIDTHxHEIGHT")
    ap.add_argument("--messages", type=int, default=100)
    ap.add_argument("--rate", type=float, default=20.0, help="messages per second")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "77")))
    ap.add_argument("--json", default="", help="write the figures to this file")
    a = ap.parse_args(argv)
    out = {}
    for size in a.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        runs = {"default": [], "keep_buffers": []}
        for _ in range(a.repeats):
            for name, keep in (("default", False), ("keep_buffers", True)):
                runs[name].append(_run_pair(w, h, a.messages, a.rate, keep, a.domain))
        med = {k: {f: statistics.median(r[f] for r in v) for f in v[0]} for k, v in runs.items()}
        out[size] = {"runs": runs, "median": med}
        d, k = med["default"], med["keep_buffers"]
        print(
            f"{size} rgb8 ({w * h * 3 / 2**20:.1f} MiB) at {a.rate:g} Hz: subscriber CPU/msg {d['sub_cpu_ms']:.2f} -> "
            f"{k['sub_cpu_ms']:.2f} ms ({k['sub_cpu_ms'] / d['sub_cpu_ms']:.2f}x), publisher {d['pub_cpu_ms']:.2f} -> "
            f"{k['pub_cpu_ms']:.2f} ms ({k['pub_cpu_ms'] / d['pub_cpu_ms']:.2f}x); received "
            f"{d['received']:.0f} / {k['received']:.0f} of {a.messages}",
            flush=True,
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
