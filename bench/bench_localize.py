"""Localization benchmark: a 500-frame 640x512 map, queries from the other motions with photometric changes.

Measures (one run, same machine, so ratios are meaningful on a shared CPU):
  * median localize time per query vs two baselines: "brute-force matching against every map frame + PnP"
    (no retrieval) and the single-pass fine stage (query described at feature_max_width only, fast_width 0);
  * recall@(2 mm, 1.5 deg), success rate, false successes (wrong pose reported as success);
  * retrieval alone (top-5 holds a map frame within 5 mm / 10 deg) for the distilled student, its VLAD teacher
    and a tiny-image baseline, with the time per descriptor, over the queries that HAVE such a map frame (their
    share is reported: the other motions often fly > 5 mm from every frame of the loop);
  * the N = 3/5/10 ablation.
Usage: python bench/bench_localize.py [--frames 500] [--queries 10] [-o out/bench_localize]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lapnav.geometry import inv_T  # noqa: E402
from lapnav.localization import LocalizationConfig, Localizer, build_database  # noqa: E402
from lapnav.localization.classical import DenseSiftVLAD, TinyImage  # noqa: E402
from lapnav.localization.descriptor import DEFAULT_WEIGHTS  # noqa: E402
from lapnav.localization.pnp import solve_pnp, verify_pose  # noqa: E402
from lapnav.localization.reference_map import map_from_ground_truth  # noqa: E402
from lapnav.localization.retrieval import Retriever, rotated_views  # noqa: E402
from lapnav.mapdir import write_map  # noqa: E402
from lapnav.metrics.localization import frames_near, localization_errors  # noqa: E402

PHOTO = {"gain_range": (0.7, 1.3), "gamma_range": (0.8, 1.2), "blur_sigma_max": 1.2}


def render(seed, motion, n, pick, photo, width, height):
    """StereoFrames (left only) of frames ``pick`` of an ``n``-frame ``motion`` flight of scene ``seed``."""
    from lapnav.frames import StereoFrame
    from lapnav.sim import SimConfig, make_camera, make_scene, render_frame, trajectory

    scene = make_scene(seed)
    cfg = SimConfig(width=width, height=height, frames=n, motion=motion, seed=seed, **(PHOTO if photo else {}))
    cam, poses = make_camera(cfg), trajectory(cfg)
    for k, i in enumerate(pick):
        left, right, depth = render_frame(scene, cam, poses[i], cfg, int(i))
        if not photo and k % 50 == 0:
            print(f"  map frame {k}/{len(pick)}", flush=True)
        yield StereoFrame(i / cfg.fps, left, None, poses[i], depth, int(i))


def sequences(seed, frames, queries, width, height, map_motion="loop"):
    """(source, camera, map frames (generator), query frames) from lapnav.sim: the map along a ``frames``-long
    ``map_motion`` flight, queries spread along 150-frame flights of the other motions among zoom_in / zoom_out /
    follow / random, with photometric changes."""
    from lapnav.sim import SimConfig, make_camera

    cam = make_camera(SimConfig(width=width, height=height, frames=2, seed=seed))
    q = [
        f
        for mo in ("zoom_in", "zoom_out", "follow", "random")
        if mo != map_motion
        for f in render(seed, mo, 150, np.linspace(0, 149, queries).round().astype(int), True, width, height)
    ]
    return "lapnav.sim", cam, render(seed, map_motion, frames, range(frames), False, width, height), q


def held_back(seed, frames, count, stride, width, height, map_motion="loop"):
    """``count`` frames of the map's own flight that are NOT among its every-``stride``-th frames (the paper's
    protocol: held-back frames of the mapped sequence), with photometric changes."""
    pick = [i for i in np.linspace(0, frames - 1, count * 2).round().astype(int) if i % stride][:count]
    return list(render(seed, map_motion, frames, pick, True, width, height))


def fusion_map(cam, frames):
    """The map as lapnav builds it: Fusion over the frames (GT depth in, poses estimated), aligned to world at
    the first tracked frame (T_world_map recorded for scoring)."""
    from lapnav.fusion import Fusion
    from lapnav.fusion.config import FusionConfig

    fusion, first = Fusion(FusionConfig(), cam), None
    for f in frames:
        fusion.process(f.gt_depth, f.left, f.stamp)
        first = first if first is not None else f.gt_pose
    m = fusion.to_map_data()
    m.T_world_map = first @ inv_T(fusion.trajectory[0][1])
    return m


def brute_force(loc: Localizer, image):
    """Baseline: local feature matches against EVERY map frame, merged, one PnP RANSAC (no retrieval)."""
    t0 = time.perf_counter()
    q = loc.extractor.extract(image)
    qi, xyz = loc._correspondences(q.descriptors, list(range(loc.db.num_frames)))
    res = solve_pnp(xyz, q.keypoints[qi], loc.camera.K, loc.cfg.pnp_reprojection_px, loc.cfg.pnp_iterations)
    ok = (
        res.ok
        and verify_pose(
            res,
            loc.db.poses,
            loc.cfg.min_inliers,
            loc.cfg.min_inlier_ratio,
            loc.cfg.max_reprojection_px,
            loc.cfg.max_pose_distance,
            180,
        )
        == ""
    )
    return (res.T_map_cam if ok else None), (time.perf_counter() - t0) * 1000


def retrieval_table(map_images, map_poses, T_map_world, query_sets: dict, student, rotations: int, stride: int) -> list:
    """Retrieval alone for the student, its teacher and a tiny-image baseline, per named query set: share of the
    queries whose top-5 (over every ``stride``-th map frame) holds a frame within 5 mm / 10 deg, over the queries
    that have such a frame ("eligible"); and, measurable for every query, the share whose top-5 holds a frame at
    most 5 mm farther than the nearest map frame (of the subset) with its axis within 10 deg of the query's."""
    sub = np.arange(0, len(map_images), stride)
    methods = {"student (distilled NetVLAD)": student}
    teacher_path = DEFAULT_WEIGHTS.with_name("descriptor_teacher.pt")
    if teacher_path.is_file():
        methods["teacher (dense RootSIFT VLAD)"] = DenseSiftVLAD.load(teacher_path)
    methods["tiny image 20x16"] = TinyImage()
    poses = map_poses[sub]
    table = []
    for name, d in methods.items():
        t = time.perf_counter()
        r = Retriever(np.stack([d.describe(rotated_views(map_images[i], rotations)) for i in sub]))
        per_map = (time.perf_counter() - t) * 1000 / len(sub)
        for qname, queries in query_sets.items():
            hits, eligible, rel_hits, qms = 0, 0, 0, []
            for f in queries:
                t = time.perf_counter()
                idx, _ = r.query(d.describe_one(f.left), 5)
                qms.append((time.perf_counter() - t) * 1000)
                Tq = T_map_world @ f.gt_pose
                ok = frames_near(Tq, poses)
                eligible += bool(ok.any())
                hits += bool(ok[idx].any())
                dist = np.linalg.norm(poses[:, :3, 3] - Tq[:3, 3], axis=1)
                ang = np.degrees(np.arccos(np.clip(poses[:, :3, 2] @ Tq[:3, 2], -1, 1)))
                rel_hits += bool(((dist[idx] <= dist.min() + 0.005) & (ang[idx] < 10.0)).any())
            table.append(
                {
                    "method": name,
                    "queries_from": qname,
                    "top5_recall_5mm_10deg": hits / max(eligible, 1),
                    "eligible_queries": eligible,
                    "queries": len(queries),
                    "eligible_share": eligible / max(len(queries), 1),
                    "top5_within_5mm_of_nearest": rel_hits / max(len(queries), 1),
                    "map_frames": len(sub),
                    "query_ms_median": float(np.median(qms)),
                    "map_ms_per_frame": per_map,
                }
            )
            print(table[-1], flush=True)
    print(
        "\n| method | queries | top-5 within 5 mm / 10 deg (eligible queries) | top-5 within nearest + 5 mm, "
        "10 deg (all) | query ms | map ms/frame |\n|---|---|---|---|---|---|"
    )
    for row in table:
        print(
            f"| {row['method']} | {row['queries_from']} | {row['top5_recall_5mm_10deg']:.2f} "
            f"({row['eligible_queries']}/{row['queries']}) | {row['top5_within_5mm_of_nearest']:.2f} | "
            f"{row['query_ms_median']:.1f} | {row['map_ms_per_frame']:.1f} |",
            flush=True,
        )
    return table


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--queries", type=int, default=8, help="per motion (4 motions)")
    ap.add_argument("--baseline-queries", type=int, default=4)
    ap.add_argument("--features", default=None, help="override the local feature type (orb / sift)")
    ap.add_argument(
        "--map",
        choices=("gt", "fusion"),
        default="gt",
        help="map from ground-truth poses + depth (every frame a keyframe), or lapnav's Fusion "
        "(estimated poses, fed the simulator's depth; its own keyframe selection)",
    )
    ap.add_argument(
        "--map-motion",
        default="loop",
        choices=("loop", "zoom_in", "zoom_out", "follow", "random"),
        help="motion type of the map's flight; queries come from the other ones of zoom_in / zoom_out "
        "/ follow / random",
    )
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument(
        "--table-queries", type=int, default=25, help="queries per motion for the retrieval table (0 = no table)"
    )
    ap.add_argument("--table-stride", type=int, default=2, help="every n-th map frame is used in the retrieval table")
    ap.add_argument(
        "--table-held-back",
        type=int,
        default=0,
        help="also: this many held-back frames of the map's own flight (not among the table's map "
        "frames, photometric changes) as retrieval queries (the paper's protocol)",
    )
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench_localize"))
    a = ap.parse_args()
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    t = time.time()
    source, cam, mframes, qframes = sequences(a.seed, a.frames, a.queries, a.width, a.height, a.map_motion)
    m = map_from_ground_truth(cam, mframes, stride=4, voxel=0.0005) if a.map == "gt" else fusion_map(cam, mframes)
    print(
        f"rendered {len(m.keyframes)} map + {len(qframes)} query frames from {source} ({time.time() - t:.0f} s)",
        flush=True,
    )
    path = write_map(out / "map", m)
    cfg = LocalizationConfig() if a.features is None else LocalizationConfig(features=a.features)
    t = time.time()
    build_database(path, cfg, force=True)
    build_s = time.time() - t
    loc = Localizer.load(path, cfg)
    print(
        f"map: {m.num_surfels} surfels, {loc.db.num_frames} frames, {len(loc.db.kp_xy)} keypoints; "
        f"database built in {build_s:.1f} s",
        flush=True,
    )
    T_map_world = inv_T(m.T_world_map)
    gt = np.stack([f.gt_pose for f in qframes])
    for f in qframes[:2]:
        loc.localize(f.left)  # warm-up
    single = Localizer(loc.db, replace(cfg, fast_width=0), loc.descriptor, path)  # baseline: one pass
    res, res1 = [], []
    for f in qframes:  # interleaved: both see the same machine load
        res.append(loc.localize(f.left))
        res1.append(single.localize(f.left))
    times = np.array([r.elapsed_ms for r in res])
    times1 = np.array([r.elapsed_ms for r in res1])
    e1 = localization_errors([r.T_map_cam if r.success else None for r in res1], gt, m.T_world_map)
    e = localization_errors([r.T_map_cam if r.success else None for r in res], gt, m.T_world_map)
    wrong = sum(
        1 for r, te, re in zip(res, e["trans_err_mm"], e["rot_err_deg"]) if r.success and not (te < 2.0 and re < 1.5)
    )
    base = [brute_force(loc, f.left) for f in qframes[: a.baseline_queries]]
    base_ms = np.array([b[1] for b in base])
    ours_same = times[: a.baseline_queries]
    result = {
        "source": source,
        "image": f"{a.width}x{a.height}",
        "map_frames": loc.db.num_frames,
        "queries": len(qframes),
        "database_build_s": build_s,
        "localize_ms_median": float(np.median(times)),
        "localize_ms_p90": float(np.percentile(times, 90)),
        "coarse_ms_median": float(np.median([r.coarse_ms for r in res])),
        "fine_ms_median": float(np.median([r.fine_ms for r in res])),
        "baseline_bruteforce_ms_median": float(np.median(base_ms)),
        "ours_ms_median_same_queries": float(np.median(ours_same)),
        "speedup_vs_bruteforce": float(np.median(base_ms) / np.median(ours_same)),
        "single_pass_ms_median": float(np.median(times1)),
        "ratio_to_single_pass": float(np.median(times) / np.median(times1)),
        "single_pass_recall": e1["recall_2mm_1.5deg"],
        "baseline_success": sum(b[0] is not None for b in base) / len(base),
        "recall_2mm_1.5deg": e["recall_2mm_1.5deg"],
        "success_rate": e["success_rate"],
        "trans_err_mm_mean": e["trans_err_mm_mean"],
        "rot_err_deg_mean": e["rot_err_deg_mean"],
        "trans_err_mm_median": e["trans_err_mm_median"],
        "rot_err_deg_median": e["rot_err_deg_median"],
        "wrong_successes": wrong,
        "per_query": [r.message for r in res],
    }
    (out / "bench_localize.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "per_query"}, indent=1), flush=True)
    # retrieval table: every a.table_stride-th map frame (the dense-SIFT teacher is slow), its own queries
    sets = {}
    if a.table_queries:
        sets["other flights"] = sequences(a.seed, a.frames, a.table_queries, a.width, a.height, a.map_motion)[3]
    if a.table_held_back:
        sets["held-back frames of the map flight"] = held_back(
            a.seed, a.frames, a.table_held_back, a.table_stride, a.width, a.height, a.map_motion
        )
    if sets:
        result["retrieval"] = retrieval_table(
            [k.image for k in m.keyframes],
            loc.db.poses,
            T_map_world,
            sets,
            loc.descriptor,
            cfg.retrieval_rotations,
            a.table_stride,
        )
    (out / "bench_localize.json").write_text(json.dumps(result, indent=1))
    ablation = []
    for n in (3, 5, 10):
        rr = [loc.localize(f.left, retrieval_n=n) for f in qframes]
        en = localization_errors([r.T_map_cam if r.success else None for r in rr], gt, m.T_world_map)
        ablation.append(
            {
                "N": n,
                "recall_2mm_1.5deg": en["recall_2mm_1.5deg"],
                "trans_err_mm_mean": en["trans_err_mm_mean"],
                "rot_err_deg_mean": en["rot_err_deg_mean"],
                "runtime_ms_median": float(np.median([r.elapsed_ms for r in rr])),
            }
        )
    result["ablation"] = ablation
    (out / "bench_localize.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(ablation, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
