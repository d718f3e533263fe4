"""Retrieval alone, at scale: does the top-5 of the coarse stage hold a map frame within 5 mm / 10 deg?

The protocol of the localization issue: a map from ONE motion type (every ``--map-stride``-th frame of a
``--frames``-long flight, clean images), queries from the OTHER three motion types (``--query-frames``-long
flights) with photometric changes (gain 0.7-1.3, gamma 0.8-1.2, blur <= 1.2 px), over every motion type as the
map and every ``--seeds`` scene. A query counts as "eligible" when the map HAS a frame within 5 mm whose optical
axis is within 10 deg of the query's (roll free: map frames are described at several in-plane rotations); the
figure is the share of eligible queries whose top-5 holds such a frame (queries without one cannot be hit by any
retrieval; their share is reported).

The same top-5 is also scored by what a frame SEES rather than where it is (``--overlap``, over all queries): does
it hold a map frame whose image contains at least half of the surface the query sees (``view_overlap``: the
query's view sampled at 40 x 32 points on the true surface, projected into each map frame)? A frame 10 mm from
the query can share most of its view, one 4 mm away but tilted 9 deg at a 60 mm working distance little of it;
the fine stage needs the former.

Last row, an oracle: map frames ranked by their TRUE symmetric view overlap with the query (the smaller of "share
of the query's view inside the map frame" and "share of the map frame's view inside the query"), no descriptor:
what a retrieval ranking by "same view" at best achieves on the 5 mm / 10 deg criterion.

Methods (same map frames, same queries, one run): the shipped student with the spatial pyramid the localizer
uses (``retrieval_grid``), the student on the whole image only (the paper's form), its dense-RootSIFT VLAD
teacher, and a tiny-image baseline. Also: where the first eligible frame ranks (top-10 / top-30), and the time
per query descriptor + search and per map frame (all rotations).

Usage: python bench/bench_retrieval.py [--seeds 0 7] [--methods student-grid,student,teacher,tiny] [-o OUT]
Rendered frames are cached under OUT/cache (delete it after changing the simulator).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lapnav.localization import LocalizationConfig  # noqa: E402
from lapnav.localization.classical import DenseSiftVLAD, TinyImage  # noqa: E402
from lapnav.localization.descriptor import DEFAULT_WEIGHTS, StudentDescriptor  # noqa: E402
from lapnav.localization.retrieval import Retriever, rotated_views  # noqa: E402
from lapnav.metrics.localization import frames_near, view_overlap  # noqa: E402
from lapnav.sim import SimConfig, make_camera, make_scene, render_frame, trajectory, view_samples  # noqa: E402
from lapnav.sim.config import MOTIONS  # noqa: E402

PHOTO = {"gain_range": (0.7, 1.3), "gamma_range": (0.8, 1.2), "blur_sigma_max": 1.2}
FOUR = tuple(m for m in MOTIONS if m != "loop")  # the paper's zoom_in, zoom_out, follow, random
ORACLE = "oracle: ranked by the true symmetric view overlap (no descriptor; best a 'same view' ranking does)"


def flight(seed: int, motion: str, a, cache: Path) -> dict:
    """One motion type of scene ``seed`` (cached npz): its map frames (every ``map_stride``-th of a ``frames``-long
    flight, clean) and its query flight (``query_frames`` long, photometric changes), with a 40 x 32 sample of
    the surface each map frame and query sees (world points, for the view-overlap criterion and the oracle)."""
    path = cache / f"s{seed}_{motion}_{a.frames}_{a.map_stride}_{a.query_frames}_{a.width}x{a.height}_v2.npz"
    if path.is_file():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    scene = make_scene(seed)
    cfg = SimConfig(width=a.width, height=a.height, frames=a.frames, motion=motion, seed=seed)
    cam, poses = make_camera(cfg), trajectory(cfg)
    pick = np.arange(0, a.frames, a.map_stride)
    qc = SimConfig(width=a.width, height=a.height, frames=a.query_frames, motion=motion, seed=seed, **PHOTO)
    qp = trajectory(qc)
    out = {
        "map_images": np.stack([render_frame(scene, cam, poses[i], cfg, int(i))[0] for i in pick]),
        "map_poses": poses[pick],
        "K": cam.K,
        "q_images": np.stack([render_frame(scene, cam, qp[i], qc, int(i))[0] for i in range(len(qp))]),
        "q_poses": qp,
        "q_points": view_samples(scene, cam.K, qp, a.width),
        "map_points": view_samples(scene, cam.K, poses[pick], a.width),
    }
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    return out


def methods(names: list[str], grid: int) -> dict:
    out = {}
    for n in filter(None, names):
        if n == "student-grid":
            out[f"student + {grid}x{grid} spatial pyramid (shipped, localizer default)"] = StudentDescriptor.load(
                grid=grid
            )
        elif n == "student":
            out["student, whole image (distilled NetVLAD)"] = StudentDescriptor.load()
        elif n == "teacher":
            out["teacher (dense RootSIFT VLAD)"] = DenseSiftVLAD.load(
                DEFAULT_WEIGHTS.with_name("descriptor_teacher.pt")
            )
        elif n == "tiny":
            out["tiny image 20x16"] = TinyImage()
        else:
            raise SystemExit(f"unknown method {n!r}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 7])
    ap.add_argument("--maps", nargs="+", default=list(FOUR), help="motion types used as the map")
    ap.add_argument("--frames", type=int, default=500, help="frames of the map flight")
    ap.add_argument("--map-stride", type=int, default=2, help="every n-th frame of the map flight is a map frame")
    ap.add_argument("--query-frames", type=int, default=150, help="frames of each query flight")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--rotations", type=int, default=0, help="map rolls (0 = the localizer's retrieval_rotations)")
    ap.add_argument("--overlap", type=float, default=0.5, help="view-overlap criterion: share of the query's view")
    ap.add_argument("--methods", default="student-grid,student,teacher,tiny")
    ap.add_argument(
        "--no-oracle",
        dest="oracle",
        action="store_false",
        help="leave out the row ranking map frames by their true symmetric view overlap",
    )
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench_retrieval"))
    a = ap.parse_args()
    cfg = LocalizationConfig()
    rolls = a.rotations or cfg.retrieval_rotations
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    meth = methods(a.methods.split(","), cfg.retrieval_grid)
    keys = ("hits", "top10", "top30", "eligible", "queries", "ov_hits", "ov_coverable")
    rows = {}
    per = []
    for seed in a.seeds:
        t = time.time()
        fl = {m: flight(seed, m, a, out / "cache") for m in FOUR}
        print(f"seed {seed}: flights ready ({time.time() - t:.0f} s)", flush=True)
        for motion in a.maps:
            mp = fl[motion]
            others = [fl[m] for m in FOUR if m != motion]
            q_images = np.concatenate([f["q_images"] for f in others])
            q_poses = np.concatenate([f["q_poses"] for f in others])
            q_points = np.concatenate([f["q_points"] for f in others])
            near = np.stack([frames_near(T, mp["map_poses"]) for T in q_poses])  # (Q, F)
            overlap = np.stack([view_overlap(P, mp["map_poses"], mp["K"], a.width, a.height) for P in q_points])
            eligible = near.any(1)
            coverable = overlap.max(1) >= a.overlap
            print(
                f"seed {seed} map {motion}: {len(mp['map_poses'])} map frames, {len(q_poses)} queries, "
                f"{int(eligible.sum())} with a frame within 5 mm / 10 deg, {int(coverable.sum())} with a frame "
                f"seeing >= {a.overlap:.0%} of their view",
                flush=True,
            )
            rankers = dict(meth)
            if a.oracle:  # map frames ranked by the TRUE symmetric view overlap (what both see of each other)
                back = np.stack([view_overlap(P, q_poses, mp["K"], a.width, a.height) for P in mp["map_points"]])
                oracle = np.minimum(overlap, back.T)
                rankers[ORACLE] = None
            for name, d in rankers.items():
                t = time.perf_counter()
                r = (
                    None
                    if d is None
                    else Retriever(np.stack([d.describe(rotated_views(im, rolls)) for im in mp["map_images"]]))
                )
                map_ms = (time.perf_counter() - t) * 1000 / max(len(mp["map_images"]), 1)
                ranks, ov_hit, qms = [], [], []
                for i, im in enumerate(q_images):
                    t = time.perf_counter()
                    idx = r.query(d.describe_one(im), len(r))[0] if r else np.argsort(-oracle[i], kind="stable")
                    qms.append((time.perf_counter() - t) * 1000)
                    if eligible[i]:
                        ranks.append(int(np.flatnonzero(near[i][idx])[0]))
                    ov_hit.append(bool(overlap[i][idx[:5]].max() >= a.overlap))
                ranks, ov_hit = np.array(ranks, int), np.array(ov_hit)
                row = rows.setdefault(name, {k: 0 for k in keys} | {"query_ms": [], "map_ms": []})
                for k, v in (
                    ("hits", (ranks < 5).sum()),
                    ("top10", (ranks < 10).sum()),
                    ("top30", (ranks < 30).sum()),
                    ("eligible", eligible.sum()),
                    ("queries", len(q_poses)),
                    ("ov_hits", ov_hit.sum()),
                    ("ov_coverable", coverable.sum()),
                ):
                    row[k] += int(v)
                if d is not None:
                    row["query_ms"] += qms
                    row["map_ms"].append(map_ms)
                per.append(
                    {
                        "seed": seed,
                        "map": motion,
                        "method": name,
                        "eligible": int(eligible.sum()),
                        "queries": len(q_poses),
                        "top5": float((ranks < 5).mean()) if len(ranks) else None,
                        "top5_overlap": float(ov_hit.mean()),
                    }
                )
                print(
                    f"  {name}: top-5 (5 mm / 10 deg, eligible) {per[-1]['top5']}, "
                    f"top-5 (overlap, all) {per[-1]['top5_overlap']:.3f}",
                    flush=True,
                )
    table = []
    for name, r in rows.items():
        e, n = max(r["eligible"], 1), max(r["queries"], 1)
        table.append(
            {
                "method": name,
                "eligible_queries": r["eligible"],
                "queries": r["queries"],
                "eligible_share": r["eligible"] / n,
                "top5_recall_eligible": r["hits"] / e,
                "top10_recall_eligible": r["top10"] / e,
                "top30_recall_eligible": r["top30"] / e,
                "top5_recall_all": r["hits"] / n,
                "overlap_coverable_share": r["ov_coverable"] / n,
                "top5_overlap_all": r["ov_hits"] / n,
                "query_ms_median": float(np.median(r["query_ms"])) if r["query_ms"] else None,
                "map_ms_per_frame": float(np.mean(r["map_ms"])) if r["map_ms"] else None,
            }
        )
    result = {"protocol": vars(a) | {"rotations": rolls, "grid": cfg.retrieval_grid}, "table": table, "per_map": per}
    (out / "bench_retrieval.json").write_text(json.dumps(result, indent=1))
    print(
        f"\n| method | top-5 within 5 mm / 10 deg (eligible queries) | top-10 | top-30 | same, over all queries "
        f"| top-5 holds a frame seeing >= {a.overlap:.0%} of the query's view (all queries) | query ms "
        f"| map ms/frame ({rolls} rolls) |\n|---|---|---|---|---|---|---|---|"
    )
    for t in table:
        print(
            f"| {t['method']} | {t['top5_recall_eligible']:.3f} ({t['eligible_queries']}) | "
            f"{t['top10_recall_eligible']:.3f} | {t['top30_recall_eligible']:.3f} | {t['top5_recall_all']:.3f} "
            f"({t['queries']}) | {t['top5_overlap_all']:.3f} (any frame: {t['overlap_coverable_share']:.3f}) | "
            f"{t['query_ms_median'] or 0:.1f} | {t['map_ms_per_frame'] or 0:.0f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
