"""Run the whole pipeline over a bag and evaluate it against the bag's ground truth.

Default: in-process (the core objects the nodes wrap). --live: the real node graph (rectify_node, depth_node,
fusion_node, localization_node in their own processes, over DDS on this machine only): this process replays the
map frames frame by frame, records the outputs, asks fusion_node to save the map and calls /localize for the
held-back frames. Writes OUT_DIR/report.json, report.md, outputs.mcap, map/, trajectory_tum.txt, trajectory.png,
run.rrd.

The run is written into a staging directory beside OUT_DIR and swapped in whole only when it succeeds
(lapnav.durable): a failed or killed run leaves an existing OUT_DIR exactly as it was, and a successful re-run
replaces all of it (no stale file of an earlier run is left). An existing OUT_DIR that is not a run-bag result
is refused unless --overwrite.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lapnav.config import config_from_dict
from lapnav.errors import InputError
from lapnav.pipeline import PipelineConfig
from lapnav_ros.cli.import_video import OVERLAY_MASK

COMMAND = "run-bag"
HELP = "run the pipeline over a bag (in-process or --live node graph) and write a report"


def add_arguments(p) -> None:
    p.add_argument("bag", type=Path, help="input bag (rosbag2 MCAP directory or .mcap file; docs/interfaces.md)")
    p.add_argument("-o", "--out", type=Path, required=True, help="output directory")
    p.add_argument("--live", action="store_true", help="run the real node graph over DDS")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="with --live: play the frames at the bag's own rate "
        "(the camera does not wait) and report live rates and latencies (report.json 'live')",
    )
    p.add_argument("--rate", type=float, default=1.0, help="with --realtime: playback speed factor (default 1.0)")
    p.add_argument(
        "--map-fraction",
        type=float,
        default=None,
        help="fraction of frames building the map "
        "(default from params/pipeline.yaml: 0.7); the others are localization queries",
    )
    p.add_argument("--params", type=Path, default=None, help="params directory (default: the package's params/)")
    p.add_argument(
        "--depth-source",
        choices=("stereo", "ground_truth"),
        default=None,
        help="depth from the depth stage (default) or the bag's /ground_truth/depth",
    )
    p.add_argument(
        "--instrument-mask",
        choices=("none", "ground_truth", "computed"),
        default=None,
        help="pixels ignored by tracking, fusion and /localize: none (default), computed (lapnav.instruments; "
        "--live: depth_node's compute_instrument_mask) or the bag's "
        "/ground_truth/instrument_mask (--live: replayed beside the images, depth_node's instrument_mask_topic)",
    )
    p.add_argument(
        "--static-mask",
        default=None,
        metavar="IMAGE",
        help="a fixed mask image (nonzero = ignore, the camera's size: console overlays, the scope's border)",
    )
    p.add_argument(
        "--detect-overlays",
        action="store_true",
        default=None,
        help="find a console's on-screen overlays (zero disparity, hard edges) and ignore them (params/pipeline.yaml "
        "detect_overlays; --live: depth_node's)",
    )
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--no-rerun", action="store_true", help="do not write run.rrd")
    p.add_argument("--quiet", action="store_true", help="no progress bars (tqdm, on stderr)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace OUT_DIR even when it is not a run-bag result "
        "(an earlier run-bag result is replaced by a successful run without it)",
    )


def check_out_dir(out: Path, overwrite: bool) -> None:
    """OUT_DIR may be missing, empty or an earlier run-bag result; anything else needs --overwrite."""
    if not (out.exists() or out.is_symlink()) or overwrite:
        return
    if not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory (use --overwrite to replace it)")
    if any(out.iterdir()) and not (out / "report.json").is_file():
        raise InputError(f"{out}: exists and is not a run-bag result directory (use --overwrite to replace it)")


def run(args) -> int:
    from lapnav import durable
    from lapnav.errors import LapnavError
    from lapnav_ros.harness.configs import load_run_configs
    from lapnav_ros.progress import echo

    if not args.bag.exists():
        raise InputError(f"{args.bag}: no such bag")
    check_out_dir(args.out, args.overwrite)
    if args.params is not None and not args.params.is_dir():
        raise InputError(f"{args.params}: params directory not found")
    if args.realtime and not args.live:
        raise InputError("--realtime needs --live (it feeds the node graph)")
    if not (args.rate > 0 and args.rate < float("inf")):
        raise InputError(f"--rate must be a positive number, got {args.rate}")
    cfg = load_run_configs(args.params)
    over = {
        k: v
        for k, v in (
            ("map_fraction", args.map_fraction),
            ("depth_source", args.depth_source),
            ("instrument_mask", args.instrument_mask),
            ("static_mask", args.static_mask),
            ("detect_overlays", args.detect_overlays),
            ("max_frames", args.max_frames),
        )
        if v is not None
    }
    if args.no_rerun:
        over["rerun"] = False
    if over:
        merged = {**{k: getattr(cfg.pipeline, k) for k in PipelineConfig.__dataclass_fields__}, **over}
        cfg.pipeline = config_from_dict(PipelineConfig, merged, "command line")
    bag_overlays = Path(args.bag) / OVERLAY_MASK  # import-video --overlay-mask
    if not cfg.pipeline.static_mask and bag_overlays.is_file():
        print(f"run-bag: the bag's {OVERLAY_MASK} is ignored in every frame (the static mask)", flush=True)
        merged = {**{k: getattr(cfg.pipeline, k) for k in PipelineConfig.__dataclass_fields__}}
        cfg.pipeline = config_from_dict(PipelineConfig, {**merged, "static_mask": str(bag_overlays)}, "the bag")
    if cfg.pipeline.static_mask:  # a bad file: exit 2 now, not after the mapping
        from lapnav.fusion.frame import read_mask

        read_mask(cfg.pipeline.static_mask)
    t0 = time.perf_counter()
    mode = "in-process" if not args.live else ("live node graph, real time" if args.realtime else "live node graph")
    print(f"run-bag: {args.bag} -> {args.out} ({mode})", flush=True)
    try:
        with durable.replacing_dir(args.out) as stage:
            if args.live:
                from lapnav_ros.harness.live import run_live

                report = run_live(
                    args.bag, stage, cfg, log=echo, realtime=args.realtime, rate=args.rate, quiet=args.quiet
                )
            else:
                from lapnav_ros.harness.offline import run_offline

                report = run_offline(args.bag, stage, cfg, log=echo, quiet=args.quiet)
    except (LapnavError, ValueError, OSError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if str(args.bag) not in msg:  # every error names the bag it came from
            raise InputError(f"{args.bag}: {msg}") from None
        raise
    print(
        json.dumps(
            {
                k: report.get(k)
                for k in ("depth", "trajectory", "reconstruction", "localization", "live")
                if k in report
            },
            indent=None,
            default=str,
        )[:2000]
    )
    print(f"run-bag: done in {time.perf_counter() - t0:.1f} s -> {args.out}/report.md", flush=True)
    return 0
