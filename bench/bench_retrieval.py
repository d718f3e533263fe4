"""Retrieval alone, at scale: does the top-5 of the coarse stage hold a map frame within 5 mm / 10 deg?

The protocol of the localization issue: a map from ONE motion type (every ``--map-stride``-th frame of a
``--frames``-long flight, clean images), queries from the OTHER three motion types (``--query-frames``-long
flights) with photometric changes (gain 0.7-1.3, gamma 0.8-1.2, blur <= 1.2 px), over every motion type as the
map and every ``--seeds`` scene. A query counts as "eligible" when the map HAS a frame within 5 mm whose optical
axis is within 10 deg of the query's (roll free: map frames are described at several in-plane rotations); the
figure is the share of eligible queries whose top-5 holds such a frame (queries without one cannot be hit by any
retrieval; their share is reported). Only eligible queries are rendered.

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
from lapnav.metrics.localization import frames_near  # noqa: E402
from lapnav.sim import SimConfig, make_camera, make_scene, render_frame, trajectory  # noqa: E402
from lapnav.sim.config import MOTIONS  # noqa: E402

PHOTO = {"gain_range": (0.7, 1.3), "gamma_range": (0.8, 1.2), "blur_sigma_max": 1.2}
FOUR = tuple(m for m in MOTIONS if m != "loop")      # the paper's zoom_in, zoom_out, follow, random


def scenario(seed: int, motion: str, a, cache: Path) -> dict:
    """Map images/poses of ``motion`` and the eligible queries of the other three motions (cached npz)."""
    path = cache / f"s{seed}_{motion}_{a.frames}_{a.map_stride}_{a.query_frames}_{a.width}x{a.height}.npz"
    if path.is_file():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    scene = make_scene(seed)
    cfg = SimConfig(width=a.width, height=a.height, frames=a.frames, motion=motion, seed=seed)
    cam, poses = make_camera(cfg), trajectory(cfg)
    pick = np.arange(0, a.frames, a.map_stride)
    mimg = np.stack([render_frame(scene, cam, poses[i], cfg, int(i))[0] for i in pick])
    mposes = poses[pick]
    qimg, qposes, qmotion, total = [], [], [], {}
    for qm in FOUR:
        if qm == motion:
            continue
        qc = SimConfig(width=a.width, height=a.height, frames=a.query_frames, motion=qm, seed=seed, **PHOTO)
        qp = trajectory(qc)
        ok = [i for i in range(len(qp)) if frames_near(qp[i], mposes).any()]
        total[qm] = len(qp)
        for i in ok:
            qimg.append(render_frame(scene, cam, qp[i], qc, int(i))[0])
            qposes.append(qp[i])
            qmotion.append(qm)
    out = {"map_images": mimg, "map_poses": mposes, "q_images": np.array(qimg).reshape(-1, *mimg.shape[1:]),
           "q_poses": np.array(qposes).reshape(-1, 4, 4), "q_motion": np.array(qmotion, dtype="U8"),
           "q_total": np.array([total[m] for m in FOUR if m != motion])}
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    return out


def methods(names: list[str], grid: int) -> dict:
    out = {}
    for n in names:
        if n == "student-grid":
            out[f"student + {grid}x{grid} spatial pyramid (shipped, localizer default)"] = StudentDescriptor.load(
                grid=grid)
        elif n == "student":
            out["student, whole image (distilled NetVLAD)"] = StudentDescriptor.load()
        elif n == "teacher":
            out["teacher (dense RootSIFT VLAD)"] = DenseSiftVLAD.load(DEFAULT_WEIGHTS.with_name("descriptor_teacher.pt"))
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
    ap.add_argument("--methods", default="student-grid,student,teacher,tiny")
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench_retrieval"))
    a = ap.parse_args()
    cfg = LocalizationConfig()
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    meth = methods(a.methods.split(","), cfg.retrieval_grid)
    rows = {name: {"hits": 0, "top10": 0, "top30": 0, "eligible": 0, "queries": 0, "query_ms": [], "map_ms": []}
            for name in meth}
    per = []
    for seed in a.seeds:
        for motion in a.maps:
            t = time.time()
            sc = scenario(seed, motion, a, out / "cache")
            n_all, n_el = int(sc["q_total"].sum()), len(sc["q_poses"])
            print(f"seed {seed} map {motion}: {len(sc['map_poses'])} map frames, {n_el}/{n_all} eligible queries "
                  f"({time.time() - t:.0f} s)", flush=True)
            for name, d in meth.items():
                t = time.perf_counter()
                r = Retriever(np.stack([d.describe(rotated_views(im, cfg.retrieval_rotations))
                                        for im in sc["map_images"]]))
                map_ms = (time.perf_counter() - t) * 1000 / max(len(sc["map_images"]), 1)
                ranks, qms = [], []
                for im, T in zip(sc["q_images"], sc["q_poses"]):
                    t = time.perf_counter()
                    idx, _ = r.query(d.describe_one(im), len(r))
                    qms.append((time.perf_counter() - t) * 1000)
                    ranks.append(int(np.flatnonzero(frames_near(T, sc["map_poses"])[idx])[0]))
                ranks = np.array(ranks, int)
                row = rows[name]
                row["hits"] += int((ranks < 5).sum())
                row["top10"] += int((ranks < 10).sum())
                row["top30"] += int((ranks < 30).sum())
                row["eligible"] += n_el
                row["queries"] += n_all
                row["query_ms"] += qms
                row["map_ms"].append(map_ms)
                per.append({"seed": seed, "map": motion, "method": name, "eligible": n_el, "queries": n_all,
                            "top5": float((ranks < 5).mean()) if n_el else None})
                print(f"  {name}: top-5 {per[-1]['top5']}", flush=True)
    table = []
    for name, r in rows.items():
        e = max(r["eligible"], 1)
        table.append({"method": name, "eligible_queries": r["eligible"], "queries": r["queries"],
                      "eligible_share": r["eligible"] / max(r["queries"], 1),
                      "top5_recall_eligible": r["hits"] / e, "top10_recall_eligible": r["top10"] / e,
                      "top30_recall_eligible": r["top30"] / e, "top5_recall_all": r["hits"] / max(r["queries"], 1),
                      "query_ms_median": float(np.median(r["query_ms"])) if r["query_ms"] else None,
                      "map_ms_per_frame": float(np.mean(r["map_ms"])) if r["map_ms"] else None})
    result = {"protocol": vars(a) | {"rotations": cfg.retrieval_rotations, "grid": cfg.retrieval_grid},
              "table": table, "per_map": per}
    (out / "bench_retrieval.json").write_text(json.dumps(result, indent=1))
    print(f"\n| method | top-5 within 5 mm / 10 deg (eligible queries) | top-10 | top-30 | top-5 over all queries "
          f"| query ms | map ms/frame ({cfg.retrieval_rotations} rolls) |\n|---|---|---|---|---|---|---|")
    for t in table:
        print(f"| {t['method']} | {t['top5_recall_eligible']:.3f} ({t['eligible_queries']}) | "
              f"{t['top10_recall_eligible']:.3f} | {t['top30_recall_eligible']:.3f} | {t['top5_recall_all']:.3f} "
              f"({t['queries']}) | {t['query_ms_median'] or 0:.1f} | {t['map_ms_per_frame'] or 0:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
