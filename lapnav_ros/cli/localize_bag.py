"""Localize every left image of QUERY_BAG against the map MAP_DIR; scores them where the bag has ground-truth
poses and the map records T_world_map (report.json's localization section + runtime_ms.localize*: docs/interfaces.md).

Writes OUT_DIR/report.json and OUT_DIR/queries.json (one entry per query: success, pose, errors, message)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from lapnav.errors import InputError

COMMAND = "localize-bag"
HELP = "localize every left image of a bag against a map directory"


def add_arguments(p):
    p.add_argument("map_dir", help="map directory (lapnav run-bag OUT/map, or a fusion save_map)")
    p.add_argument("query_bag", help="input bag whose left images are the queries")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--params", default=None, help="params directory (default: the package's params/)")
    p.add_argument("--retrieval-n", type=int, default=None, help="override retrieval_n (N)")
    p.add_argument("--every", type=int, default=1, help="localize every k-th frame only")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier OUT_DIR/report.json, queries.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar (tqdm, on stderr)")


def load_localizer(map_dir, params_dir=None):
    from lapnav.localization import Localizer
    from lapnav_ros.node_params import load_stage_config

    if not Path(map_dir).is_dir():
        raise InputError(f"{map_dir}: no such map directory")
    cfg = load_stage_config("localization_node", params_dir)
    print(f"loading map {map_dir}", file=sys.stderr, flush=True)
    return Localizer.load(map_dir, cfg, log=lambda s: print(s, file=sys.stderr, flush=True)), cfg


def localize_queries(loc, bag, every: int = 1, retrieval_n: int | None = None, label: str = "", quiet: bool = False):
    """(results, gt poses or None) for the left images of ``bag``; a progress bar on stderr unless ``quiet``."""
    from lapnav_ros.sequence import read_sequence, sequence_info

    if not Path(bag).exists():
        raise InputError(f"{bag}: no such bag")
    info = sequence_info(bag)
    camera = info.camera
    if (
        camera is not None
        and camera.is_rectified
        and camera.width == loc.camera.width
        and camera.height == loc.camera.height
        and np.allclose(camera.K, loc.camera.K)
    ):
        camera = None  # the map's camera
    from lapnav_ros.progress import bar

    results, gts = [], []
    ok = 0
    progress = bar(
        -(-info.num_frames // max(every, 1)), label.rstrip(": ") or "localize-bag", unit="query", quiet=quiet
    )
    for i, fr in enumerate(read_sequence(bag, with_gt=True)):
        if i % max(every, 1):
            continue
        results.append(loc.localize(fr.left, camera, retrieval_n=retrieval_n))
        gts.append(fr.gt_pose)
        ok += bool(results[-1].success)
        progress.set_postfix_str(f"{ok} localized", refresh=False)
        progress.update()
    progress.close()
    if not results:
        raise InputError(f"{bag}: no left images")
    gt = np.stack(gts) if all(g is not None for g in gts) else None
    return results, gt


def summarize(results, gt, T_world_map, retrieval_n):
    """(localization section or None, runtime_ms dict, per-query list)."""
    from lapnav.metrics.localization import localization_errors

    loc_section, errs = None, None
    if gt is not None and T_world_map is not None:
        errs = localization_errors(
            [r.T_map_cam if r.success else None for r in results], gt, T_world_map, retrieved_n=retrieval_n
        )
        loc_section = {k: v for k, v in errs.items() if not isinstance(v, list)}
    runtime = {
        "localize_coarse": float(np.mean([r.coarse_ms for r in results])),
        "localize_fine": float(np.mean([r.fine_ms for r in results])),
        "localize": float(np.mean([r.elapsed_ms for r in results])),
        "localize_median": float(np.median([r.elapsed_ms for r in results])),
    }
    per = []
    for i, r in enumerate(results):
        per.append(
            {
                "query": i,
                "success": r.success,
                "num_inliers": r.num_inliers,
                "inlier_ratio": round(r.inlier_ratio, 4),
                "elapsed_ms": round(r.elapsed_ms, 2),
                "message": r.message,
                "retrieved": r.retrieved,
                "cluster": r.cluster,
                "T_map_cam": None if r.T_map_cam is None else np.asarray(r.T_map_cam).tolist(),
                "trans_err_mm": errs["trans_err_mm"][i] if errs else None,
                "rot_err_deg": errs["rot_err_deg"][i] if errs else None,
            }
        )
    return loc_section, runtime, per


def write_report_json(out_dir: Path, report: dict) -> Path:
    try:
        from lapnav.report import write_report
    except ImportError:  # the report module is optional here: same keys, plain JSON
        write_report = None
    if write_report is not None:
        return write_report(out_dir, report)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "report.json"
    from lapnav.durable import write_text

    write_text(path, json.dumps(report, indent=1, allow_nan=True))
    return path


def run(args) -> int:
    from lapnav.config import config_to_dict
    from lapnav.durable import refuse_existing, write_text

    for name in ("report.json", "queries.json"):  # before any work: never overwrite silently
        refuse_existing(Path(args.output) / name, args.overwrite)
    loc, cfg = load_localizer(args.map_dir, args.params)
    n = args.retrieval_n or cfg.retrieval_n
    results, gt = localize_queries(loc, args.query_bag, args.every, n, quiet=args.quiet)
    T_wm = loc_T_world_map(args.map_dir)
    section, runtime, per = summarize(results, gt, T_wm, n)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "depth": None,
        "trajectory": None,
        "reconstruction": None,
        "localization": section,
        "runtime_ms": {"rectify": None, "depth": None, "fusion": None, **runtime, "frame_total": None},
        "config": {
            "localization": config_to_dict(cfg),
            "retrieval_n": n,
            "map_dir": str(args.map_dir),
            "query_bag": str(args.query_bag),
        },
    }
    write_report_json(out, report)
    write_text(out / "queries.json", json.dumps(per, indent=1))
    ok = sum(r.success for r in results)
    msg = f"localized {ok}/{len(results)} queries"
    if section:
        msg += (
            f", recall@(2mm,1.5deg) {section['recall_2mm_1.5deg']:.3f}, mean error "
            f"{section['trans_err_mm_mean']:.2f} mm / {section['rot_err_deg_mean']:.2f} deg"
        )
    elif gt is None:
        msg += " (no ground-truth poses in the bag: not scored)"
    else:
        msg += " (the map has no T_world_map: not scored)"
    print(f"{msg}; median {runtime['localize_median']:.1f} ms; wrote {out / 'report.json'}")
    return 0


def loc_T_world_map(map_dir):
    from lapnav.mapdir import read_manifest

    T = read_manifest(map_dir).get("T_world_map")
    return None if T is None else np.asarray(T, float)
