"""Watch the node graph's /diagnostics: one line per node and second — input and processed rates, drops by cause
(stale: a newer input came first; unmatched: no partner of the same stamp; invalid: a bad message), latency and
state (fusion: tracking / lost and why). What an operating-room integrator watches while the camera streams.

    lapnav diagnostics [--duration S] [--json OUT]

Exits 0 after ``--duration`` seconds (default: until Ctrl-C); exit 2 when no node reported within ``--wait``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lapnav.errors import InputError

COMMAND = "diagnostics"
HELP = "print the graph's /diagnostics (rates, drops, latency, tracking state) once a second"


def add_arguments(p) -> None:
    p.add_argument("--duration", type=float, default=0.0, help="seconds to watch (0 = until Ctrl-C)")
    p.add_argument("--wait", type=float, default=10.0, help="give up if no node reported within this many seconds")
    p.add_argument("--json", type=Path, default=None, help="write the last report of every node to this file")


def format_status(name: str, st: dict) -> str:
    v = st["values"]
    rates = " ".join(
        f"{'/'.join(k.split(' ', 1)[1].split('/')[-2:])} {val}/s"
        for k, val in sorted(v.items())
        if k.startswith("input_hz ")
    )
    drops = " ".join(f"{k[6:]} {val}" for k, val in sorted(v.items()) if k.startswith("drops_") and val != "0")
    level = ("OK", "WARN", "ERROR", "STALE")[min(st["level"], 3)]
    return (
        f"{name.rsplit('/', 1)[-1]:18s} {level:5s} in [{rates}] processed {v.get('processed_hz', '?')}/s "
        f"latency p50 {v.get('latency_p50_ms', '?')} ms max {v.get('latency_max_ms', '?')} ms"
        + (f" drops [{drops}]" if drops else "")
        + f" | {st['message']}"
    )


def run(args) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from lapnav_ros.node_base import ensure_local_ros_env
    from lapnav_ros.qos import RELIABLE_QOS
    from msg_adapters.diagnostics import diagnostics_to_dict

    ensure_local_ros_env()
    latest: dict[str, dict] = {}
    rclpy.init()
    node = rclpy.create_node("lapnav_diagnostics")
    node.create_subscription(
        DiagnosticArray, "/diagnostics", lambda m: latest.update(diagnostics_to_dict(m)), RELIABLE_QOS
    )
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    t0 = time.monotonic()
    next_print = t0 + 1.0
    try:
        while not args.duration or time.monotonic() - t0 < args.duration:
            ex.spin_once(timeout_sec=0.1)
            if not latest and time.monotonic() - t0 > args.wait:
                raise InputError(
                    f"no node published /diagnostics within {args.wait:.0f} s (is the graph running, "
                    f"with the same ROS_DOMAIN_ID?)"
                )
            if time.monotonic() >= next_print and latest:
                next_print += 1.0
                print(f"--- {time.strftime('%H:%M:%S')}", flush=True)
                for name in sorted(latest):
                    print(format_status(name, latest[name]), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        if args.json is not None and latest:
            args.json.write_text(json.dumps(latest, indent=1) + "\n")
        node.destroy_node()
        ex.shutdown()
        rclpy.shutdown()
    return 0
