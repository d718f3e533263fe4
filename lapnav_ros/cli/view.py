"""A live rerun view of the running node graph: the rectified left image with its depth, confidence and instrument
mask, the surfel map as it grows, the camera frustum and its path, the tracking state and why on a timeline, the
/diagnostics rates, drops and latency as plots. Runs viewer_node in this process (docs/viewer.md).

    lapnav view --web [--port P]            # serve the web viewer; open the address it prints
    lapnav view --spawn                     # a native rerun viewer on this machine
    lapnav view --connect rerun+http://HOST:9876/proxy
    lapnav view --save view.rrd             # (with any of the above, or alone) a recording of what was shown
    lapnav view --web --ns /cam1            # the graph started with --namespace cam1

Start it before or after the graph; it stays up across graph restarts. Ctrl-C stops it (a --save file is
complete then). It throttles itself (images at --image-rate, decimated to --image-width; the map at most every
--map-period), holds no publisher up (best-effort, newest frame only) and runs at a lower CPU priority.
"""

from __future__ import annotations

COMMAND = "view"
HELP = "live rerun view of the running graph (--web, --spawn, --connect URL, --save FILE.rrd, --ns NS)"


def add_arguments(p) -> None:
    from lapnav.viewer import ViewerConfig

    d = ViewerConfig()
    p.add_argument("--spawn", action="store_true", help="start a native rerun viewer and stream to it")
    p.add_argument("--connect", metavar="URL", default="", help="stream to a rerun viewer/server at URL")
    p.add_argument("--web", action="store_true", help="serve the web viewer and print the address to open")
    p.add_argument("--port", type=int, default=d.web_port, help=f"web viewer page port (default {d.web_port})")
    p.add_argument(
        "--grpc-port", type=int, default=d.grpc_port, help=f"gRPC port of --web / --spawn (default {d.grpc_port})"
    )
    p.add_argument("--save", metavar="FILE.rrd", default="", help="also write what is shown to this .rrd file")
    p.add_argument("--ns", default="", help="namespace of the graph (its run_graph.sh --namespace), e.g. /cam1")
    p.add_argument("--image-rate", type=float, default=d.image_rate, help=f"images per second (default {d.image_rate})")
    p.add_argument(
        "--pose-rate", type=float, default=d.pose_rate, help=f"camera frustum poses per second (default {d.pose_rate})"
    )
    p.add_argument(
        "--image-width", type=int, default=d.image_width, help=f"image width shown, 0 = full (default {d.image_width})"
    )
    p.add_argument("--no-map", action="store_true", help="no surfel map (fusion_node then does not publish it)")
    p.add_argument("--map-period", type=float, default=d.map_period, help=f"s between maps (default {d.map_period})")
    p.add_argument("--nice", type=int, default=d.nice, help=f"niceness added to the viewer (0-19, default {d.nice})")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (default 0: until Ctrl-C)")


def ros_args(args) -> list[str]:
    """The viewer_node command line of these options."""
    from lapnav.viewer import ViewerConfig

    # validated here: a bad option is exit 2 with the config's reason before anything starts
    ViewerConfig(
        spawn=args.spawn,
        connect=args.connect,
        web=args.web,
        grpc_port=args.grpc_port,
        web_port=args.port,
        save=str(args.save),
        image_rate=args.image_rate,
        pose_rate=args.pose_rate,
        image_width=args.image_width,
        map_period=args.map_period,
        nice=args.nice,
    )
    params = {
        "spawn": str(bool(args.spawn)).lower(),
        "connect": args.connect,
        "web": str(bool(args.web)).lower(),
        "grpc_port": args.grpc_port,
        "web_port": args.port,
        "save": str(args.save),
        "image_rate": float(args.image_rate),
        "pose_rate": float(args.pose_rate),
        "image_width": args.image_width,
        "map_period": float(args.map_period),
        "map": str(not args.no_map).lower(),
        "nice": int(args.nice),
    }
    out = ["--ros-args"]
    ns = "/" + args.ns.strip("/") if args.ns.strip("/") else ""
    if ns:
        out += ["-r", f"__ns:={ns}"]
    for k, v in params.items():
        out += ["-p", f"{k}:={v}" if v != "" else f"{k}:=''"]
    return out


def run(args) -> int:
    import os
    import signal
    import threading

    from lapnav.errors import InputError

    if not (args.spawn or args.connect or args.web or args.save):
        raise InputError("nowhere to show the graph: give --web, --spawn, --connect URL and/or --save FILE.rrd")
    argv = ros_args(args)  # a bad option: exit 2 before ROS is imported

    from lapnav_ros.nodes.viewer_node import main

    if args.duration > 0:  # stop as Ctrl-C would
        t = threading.Timer(args.duration, lambda: os.kill(os.getpid(), signal.SIGINT))
        t.daemon = True
        t.start()
    return main(["lapnav_view", *argv])  # nice first, then rclpy (viewer_node.lower_priority)
