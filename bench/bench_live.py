#!/usr/bin/env python3
"""Live-rate benchmark: the node graph fed at the camera's own rate against its lock-step run of the same bag.

For each flight (640x512 20 fps simulator flight; a 640x512 real-texture flight when ``lapnav sim
--scene-from`` and ../shared/data are there; a 1280x1024 20 fps simulator flight), in one invocation:

* lock-step: ``lapnav run-bag BAG --live`` (every frame waits for its pose: the baseline ATE);
* real time: ``lapnav run-bag BAG --live --realtime --rate R`` for R = 0.5, 1.0, 1.5 (10, 20, 30 frames/s in;
  1280x1024 at 1.0 only), reporting poses/s, image->pose latency p50/p90/max, image->depth p50, drops per node,
  the ATE of the poses the graph published against the lock-step ATE, and the CPU per node and frame.

All frames build the map (``--map-fraction 1.0``: the feed is the camera's full rate). Bags are generated once
into ``--cache`` (default out/bench_live). ``--profiles`` runs the 640x512 flights again with parameter
overrides (each with its own lock-step baseline): ``fusion640`` = fusion at 640 (working_width 640, the default
before it became 320) with one OpenCV thread in depth_node; ``workers2``: two depth workers of one thread;
``ww320`` = depth at working_width 320 too
(640x512 processed at 320x256); ``glibc_malloc`` = glibc's allocator defaults instead of lapnav_ros/allocator.py's
(``LAPNAV_KEEP_BUFFERS=0``); ``rect_full`` = rectify_node publishing at the camera's size (``publish_width: 0``);
both also on the 1280x1024 flight; ``debias10`` = depth's bias curve calibrated on every 10th frame
(``debias_refresh: 10``); ``numba1`` = ``NUMBA_NUM_THREADS=1`` (depth's post-processing passes serial).
``kf6mm`` = relocalization keyframes 6 mm apart instead of 3; ``noreloc`` = no relocalization (what its keyframes cost).
``noimage`` = fusion_node without image-only tracking (``track_images: false``: a pose only for frames with depth).
``computed_mask`` = run-bag ``--instrument-mask computed`` (depth_node's CPU instrument mask; with the
``inst640`` flight: sim640's flight with two instruments); ``computed_nopeak`` = the same without the model check's
texture peak test (``check_highlight_rise: 0``). ``overlays`` = depth_node ``detect_overlays: true``.
``blas_pool`` = the graph before lapnav_ros/blas_threads.py (``OPENBLAS_NUM_THREADS=2``: OpenBLAS's pool on two
cores) and with OpenCV's default threads in fusion_node (``opencv_threads: 0``).
``basin08`` = image-only tracking as before its coarsest level was band-passed (``image_coarse_band: 0``,
``image_max_motion: 0.08``).
Usage: ``python bench/bench_live.py [--frames 120] [--json OUT] [--flights sim640,real640,sim1280]
[--rates 0.5,1,1.5] [--profiles default,fusion640,ww320,glibc_malloc]``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("LAPNAV_SHARED_DATA", ROOT.parent / "shared" / "data"))
PROFILES = {
    "default": {},
    # the defaults before fusion's working width became 320 (and depth's OpenCV threads 2)
    "fusion640": {"fusion.working_width": 640, "depth.opencv_threads": 1},
    "workers2": {"depth.workers": 2, "depth.opencv_threads": 1},  # two depth workers, one OpenCV thread
    "ww320": {"depth.working_width": 320},
    "glibc_malloc": {"env.LAPNAV_KEEP_BUFFERS": "0"},  # glibc's allocator defaults (lapnav_ros/allocator.py off)
    "rect_full": {"rectify.publish_width": 0},  # image_rect (and depth) at the camera's size, as before
    "debias10": {"depth.debias_refresh": 10},  # the sub-pixel bias curve calibrated on every 10th depth frame
    "numba1": {"env.NUMBA_NUM_THREADS": "1"},  # depth's post-processing passes on one thread (serial loops)
    "kf6mm": {"fusion.reloc_keyframe_translation": 0.006},  # relocalization keyframes twice as far apart
    "noreloc": {"fusion.relocalize": False},  # no relocalization keyframes at all (the bound of what they cost)
    "noimage": {"fusion.track_images": False},  # poses only for frames with depth (no image-only tracking)
    "basin08": {"fusion.image_coarse_band": 0.0, "fusion.image_max_motion": 0.08},  # the coarsest level whole
    # depth_node's CPU instrument mask on every pair (run-bag --instrument-mask computed), fusion and /localize
    # ignoring it: on inst640 against sim640's default (issue 28: poses/s >= 0.9x the flight without instruments)
    "computed_mask": {"arg.--instrument-mask": "computed"},
    # the same without the model check's texture peak test (lapnav.fusion.model_check.texture_peak): as before it
    "computed_nopeak": {"arg.--instrument-mask": "computed", "fusion.check_highlight_rise": 0.0},
    "overlays": {"depth.detect_overlays": "true"},  # depth_node's console-overlay detector on every pair
    "temporal": {"depth.backend": "temporal"},  # depth backend temporal (lapnav.stereo.temporal, issue 29)
    # the graph before dc498e5: OpenBLAS's pool (two threads here) and OpenCV's in fusion_node
    "blas_pool": {"env.OPENBLAS_NUM_THREADS": "2", "fusion.opencv_threads": 0},
}
# the profiles also run on the 1280x1024 flight
FULL_SIZE_PROFILES = ("default", "glibc_malloc", "rect_full", "noimage", "basin08")
FULL_SIZE_ONLY = ("rect_full",)  # no difference below 1280 px: run on the 1280x1024 flight only


def params_dir(cache: Path, profile: str) -> Path | None:
    """A copy of params/ with the profile's overrides (None for the defaults)."""
    over = {k: v for k, v in PROFILES[profile].items() if not k.startswith(("env.", "arg."))}
    if not over:
        return None
    d = cache / f"params_{profile}"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(ROOT / "params", d)
    for key, value in over.items():
        node, name = key.split(".")
        f = d / f"{node}.yaml"
        text, n = re.subn(rf"^(    {name}:)\s*\S+", rf"\g<1> {value}", f.read_text(), count=1, flags=re.M)
        if n != 1:
            raise SystemExit(f"profile {profile}: no key {name} in {f.name}")
        f.write_text(text)
    return d


def profile_env(profile: str) -> dict[str, str]:
    """The environment variables a profile sets for the run (``env.NAME`` keys)."""
    return {k[4:]: str(v) for k, v in PROFILES[profile].items() if k.startswith("env.")}


def profile_args(profile: str) -> list[str]:
    """The run-bag options a profile adds (``arg.--option`` keys)."""
    return [str(x) for k, v in PROFILES[profile].items() if k.startswith("arg.") for x in (k[4:], v)]


def lapnav(*args, log: Path | None = None, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID", str(random.randint(150, 200))),
        **(extra_env or {}),
    )
    r = subprocess.run(
        [sys.executable, "-m", "lapnav_ros.cli.main", *map(str, args)], capture_output=True, text=True, env=env
    )
    if log is not None:
        log.write_text(r.stdout + r.stderr)
    if r.returncode:
        raise SystemExit(
            f"lapnav {' '.join(map(str, args))} failed (exit {r.returncode}):\n{r.stdout[-2000:]}{r.stderr[-2000:]}"
        )
    return r


def make_bags(cache: Path, frames: int, flights: list[str]) -> dict[str, Path]:
    bags = {}
    for name in flights:
        bag = cache / f"{name}_{frames}"
        if name == "real640":
            if not (SHARED / "scared_d1k2").is_dir():
                print(f"real640: skipped ({SHARED / 'scared_d1k2'} not found)")
                continue
            helptext = subprocess.run(
                [sys.executable, "-m", "lapnav_ros.cli.main", "sim", "--help"], capture_output=True, text=True
            ).stdout
            if "--scene-from" not in helptext:
                print("real640: skipped (this lapnav has no `sim --scene-from`)")
                continue
        if not (bag / "metadata.yaml").is_file():
            size = ["--width", "1280", "--height", "1024"] if name == "sim1280" else []
            size += ["--instruments", "2"] if name == "inst640" else []  # sim640's flight with two instruments
            extra = ["--scene-from", SHARED / "scared_d1k2"] if name == "real640" else []
            print(f"rendering {bag.name} ...", flush=True)
            lapnav(
                "sim",
                "-o",
                bag,
                "--motion",
                "follow",
                "--frames",
                frames,
                "--fps",
                20,
                "--seed",
                1,
                *size,
                *extra,
                "--overwrite",
            )
        bags[name] = bag
    return bags


def run(
    bag: Path,
    out: Path,
    realtime: bool,
    rate: float = 1.0,
    params: Path | None = None,
    env: dict | None = None,
    extra: tuple = (),
) -> dict:
    shutil.rmtree(out, ignore_errors=True)  # the bench's own scratch results
    args = ["run-bag", bag, "-o", out, "--live", "--map-fraction", "1.0", "--no-rerun", *extra]
    if params is not None:
        args += ["--params", params]
    if realtime:
        args += ["--realtime", "--rate", rate]
    t0 = time.perf_counter()
    lapnav(*args, log=out.with_suffix(".log"), extra_env=env)
    rep = json.loads((out / "report.json").read_text())
    rep["_wall_s"] = time.perf_counter() - t0
    return rep


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--flights", default="sim640,real640,sim1280")
    ap.add_argument("--rates", default="0.5,1,1.5")
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench_live")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--profiles", default="default", help=f"comma-separated, of {', '.join(PROFILES)}")
    ap.add_argument(
        "--only",
        default="",
        help="FLIGHT:PROFILE,... : run just these pairs (default: every pair of --flights x --profiles); they "
        "replace --flights and --profiles",
    )
    ap.add_argument("--no-lockstep", action="store_true", help="real-time runs only (no ATE ratio)")
    ap.add_argument("--repeat", type=int, default=1, help="run the whole list this many times, interleaved")
    a = ap.parse_args()
    only = [p.split(":", 1) for p in a.only.split(",") if p.strip()]
    if any(len(p) != 2 or p[1] not in PROFILES for p in only):
        ap.error(f"--only takes FLIGHT:PROFILE pairs of the profiles {', '.join(PROFILES)}")
    if only:  # the pairs' flights and profiles (a pair not in --profiles used to be left out without a word)
        a.flights = ",".join(dict.fromkeys(f for f, _ in only))
        a.profiles = ",".join(dict.fromkeys(p for _, p in only))
    a.cache.mkdir(parents=True, exist_ok=True)
    bags = make_bags(a.cache, a.frames, a.flights.split(","))
    rates = [float(r) for r in a.rates.split(",")]
    results = []
    runs = [
        (name, bag, prof)
        for prof in a.profiles.split(",")
        for name, bag in bags.items()
        if (prof in FULL_SIZE_PROFILES or name != "sim1280")
        and (prof not in FULL_SIZE_ONLY or name == "sim1280")
        and (not a.only or f"{name}:{prof}" in a.only.split(","))
    ]
    runs = runs * max(1, a.repeat)
    ate640 = {}
    for name, bag, prof in runs:
        pdir = params_dir(a.cache, prof)
        tag = f"{name}_{prof}"
        penv, pargs = profile_env(prof), profile_args(prof)
        if a.no_lockstep:
            base, ate0 = None, None
        else:
            base = run(bag, a.cache / f"{tag}_lockstep", realtime=False, params=pdir, env=penv, extra=pargs)
            ate0 = base["trajectory"]["ate_mm"]
            ate640.setdefault(prof, {})[name] = ate0
        if base is not None:
            print(
                f"{tag}: lock-step ATE {ate0:.3f} mm, {base['trajectory']['tracked_frames']}/"
                f"{base['trajectory']['frames']} tracked, frame_total {base['runtime_ms']['frame_total']:.0f} ms, "
                f"depth RMSE {base['depth']['rmse_mm'] if base['depth'] else float('nan'):.3f} mm, recon RMSE "
                f"{base['reconstruction']['rmse_mm'] if base['reconstruction'] else float('nan'):.3f} mm",
                flush=True,
            )
        if name == "sim1280" and "sim640" in ate640.get(prof, {}):
            ate0 = ate640[prof]["sim640"]
            print(f"  (1280x1024 rows: ATE against the 640x512 lock-step run, {ate0:.3f} mm)")
        for rate in [1.0] if name == "sim1280" else rates:
            rep = run(bag, a.cache / f"{tag}_rt{rate:g}", realtime=True, rate=rate, params=pdir, env=penv, extra=pargs)
            lv = rep["live"]
            row = {
                "flight": name,
                "profile": prof,
                "fps_in": lv["input_fps"],
                **{
                    k: lv[k]
                    for k in (
                        "frames_in",
                        "depth_out",
                        "poses_out",
                        "pose_fps",
                        "depth_fps",
                        "latency_pose_p50_ms",
                        "latency_pose_p90_ms",
                        "latency_pose_max_ms",
                        "latency_depth_p50_ms",
                        "ate_mm",
                        "drops",
                        "cpu_ms_per_frame",
                        "cpu_share",
                    )
                },
                "ate_lockstep_mm": ate0,
                "ate_ratio": (lv["ate_mm"] or float("nan")) / ate0 if ate0 else None,
                "tracked": rep["trajectory"]["tracked_frames"],
                "instruments": rep.get("instruments"),
                "map_outliers_2mm": (rep.get("reconstruction") or {}).get("outlier_ratio_2mm"),
            }
            results.append(row)
            print(
                f"  {row['fps_in']:5.1f} fps in: {row['pose_fps']:5.1f} poses/s ({row['poses_out']}/"
                f"{row['frames_in']}), depth {row['depth_fps']:.1f}/s; image->pose p50 "
                f"{row['latency_pose_p50_ms']:.0f} p90 {row['latency_pose_p90_ms']:.0f} max "
                f"{row['latency_pose_max_ms']:.0f} ms; image->depth p50 {row['latency_depth_p50_ms']:.0f} ms; "
                f"ATE {row['ate_mm'] if row['ate_mm'] is not None else float('nan'):.3f} mm "
                f"({row['ate_ratio'] if row['ate_ratio'] is not None else float('nan'):.2f}x lock-step)",
                flush=True,
            )
            if row["instruments"]:
                ins = row["instruments"]
                print(
                    f"        instrument mask IoU {ins['iou_mean']:.3f} (p10 {ins['iou_p10']:.3f}) over "
                    f"{ins['frames']} frames; map > 2 mm {row['map_outliers_2mm']}",
                    flush=True,
                )
            print(
                "        cpu ms/frame: "
                + ", ".join(f"{n} {v:.0f}" for n, v in row["cpu_ms_per_frame"].items())
                + "; drops: "
                + ", ".join(
                    f"{n} {d.get('stale', 0)} stale/{d.get('unmatched', 0)} unmatched"
                    for n, d in row["drops"].items()
                    if n != "localization_node"
                ),
                flush=True,
            )
    if a.json:
        a.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
