#!/usr/bin/env python3
"""Benchmark of lapnav over breathing tissue (issue 31): procedural and real-texture flights whose tissue deforms
(lapnav.sim.deformation: a smooth non-rigid field along the tissue normal, its mean translation removed, so the
simulator's pose is the camera relative to the anatomy), with a moving (``follow``) and a still camera, scored
against the exact poses and the exact current surface of every frame.

Deformations (``--deformations``): ``none`` (the rigid flight, the baseline of the ratios), ``breath`` (+-1.5 mm
at 0.25 Hz + 0.4 mm heartbeat at 1.2 Hz), ``strong`` (+-4 mm at 0.25 Hz + the same heartbeat), ``push`` (breath +
2 instrument pushes of 2-10 mm). Fusion variants (``--variants``, the same depth maps in the same run): ``rigid``
(today's fusion) and ``deform`` (``deform: true``: the embedded deformation graph, lapnav.fusion.deformation).

Per flight and variant:

* ATE (RMS / max, mm) of the tracked poses, anchored at frame 0 as the map is (no alignment), and its ratio to the
  same camera's rigid flight;
* the pose error's amplitude at the breathing frequency (largest over x / y / z of the camera position error's
  sinusoid at that frequency, least squares, mm) and as a share of the breathing amplitude; still camera: the
  reported camera's extent on each axis (mm);
* the published map (stable surfels) against the CURRENT surface, frame by frame (every ``--map-every``-th frame,
  no re-alignment: the map frame is frame 0's camera): RMSE (mm, point to the surface's local plane) and the share
  of points > 2 mm, averaged over those frames;
* /localize recall@(2 mm, 1.5 deg) over the held-back frames (every 4th, so at every breathing phase);
* fusion ms per frame (median) and its ratio to ``rigid`` on the same flight, with the reference workload.

    python bench/bench_deformation.py                                        # 640x512, 120 frames
    python bench/bench_deformation.py --frames 60 --depth gt --scenes procedural
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference import ref_ms  # noqa: E402

from lapnav.fusion import Fusion, FusionConfig  # noqa: E402
from lapnav.geometry import inv_T  # noqa: E402
from lapnav.localization import Localizer  # noqa: E402
from lapnav.mapdir import write_map  # noqa: E402
from lapnav.metrics.localization import localization_errors  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402
from lapnav.stereo.config import DepthConfig  # noqa: E402
from lapnav.stereo.depth import DepthEstimator  # noqa: E402

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
DEFORMATIONS = {
    "none": {},
    "breath": dict(breathing_amplitude=0.0015, breathing_hz=0.25, heartbeat=0.0004, heartbeat_hz=1.2),
    "strong": dict(breathing_amplitude=0.004, breathing_hz=0.25, heartbeat=0.0004, heartbeat_hz=1.2),
    "push": dict(breathing_amplitude=0.0015, breathing_hz=0.25, heartbeat=0.0004, heartbeat_hz=1.2, pushes=2),
}


def fusion_config(variant: str) -> FusionConfig:
    """``rigid``, ``deform`` or either with ``:KEY=VALUE[:KEY=VALUE...]`` (FusionConfig parameters by their flat
    names, e.g. ``rigid:hold_window=0``: without the still camera's pose hold)."""
    if variant == "rigid":
        return FusionConfig()
    kw = {"deform": variant.split(":")[0] == "deform"}
    for item in variant.split(":")[1:]:
        k, v = item.split("=", 1)
        kw[k] = type(getattr(FusionConfig(), k))(v) if not isinstance(getattr(FusionConfig(), k), bool) else v == "true"
    return FusionConfig(**kw)


def depth_maps(seq, source: str) -> list[np.ndarray]:
    if source == "gt":
        return [fr.gt_depth.astype(np.float32) for fr in seq.frames]
    est = DepthEstimator(DepthConfig())
    return [est.compute(fr.left, fr.right, seq.camera).depth.astype(np.float32) for fr in seq.frames]


def path_length(p: np.ndarray) -> float | None:
    """Length of a path of positions (N,3), None with fewer than two."""
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else None


def amplitude_at(t: np.ndarray, x: np.ndarray, hz: float) -> float:
    """Amplitude of the sinusoid at ``hz`` in x(t) (least squares with a constant and a linear drift)."""
    if len(t) < 6:
        return float("nan")
    w = 2 * np.pi * hz
    A = np.stack([np.sin(w * t), np.cos(w * t), np.ones_like(t), t - t.mean()], -1)
    c, *_ = np.linalg.lstsq(A, x, rcond=None)
    return float(np.hypot(c[0], c[1]))


def surface_distance(points: np.ndarray, surface: np.ndarray, tree: cKDTree, normals: np.ndarray) -> np.ndarray:
    """Distance of points to a dense surface cloud: to the local plane of the nearest cloud point (its normal from
    its neighbours), the point distance where that is more than 2 mm away (off the sampled surface)."""
    d, idx = tree.query(points)
    plane = np.abs(np.einsum("ij,ij->i", points - surface[idx], normals[idx]))
    return np.where(d < 0.002, plane, d)


def cloud_normals(surface: np.ndarray, tree: cKDTree, k: int = 10) -> np.ndarray:
    _, nn = tree.query(surface, k=k)
    P = surface[nn] - surface[nn].mean(axis=1, keepdims=True)
    C = np.einsum("nki,nkj->nij", P, P)
    _, vec = np.linalg.eigh(C)
    return vec[:, :, 0]


def run(seq, depths, variant: str, map_every: int, query_every: int = 4) -> dict:
    """Fuse every frame but the held-back ones, score the poses and the map frame by frame, localize the
    held-back frames; the figures of one variant."""
    f = Fusion(fusion_config(variant), seq.camera)
    T0 = seq.frames[0].gt_pose
    pos_err, ms, stamps, cams, queries, map_rmse, map_out, gts = [], [], [], [], [], [], [], []
    r_ms = ref_ms()
    for i, (fr, d) in enumerate(zip(seq.frames, depths)):
        if i % query_every == query_every - 1:
            queries.append(fr)
            continue
        t = time.perf_counter()
        r = f.process(d, fr.left, fr.stamp)
        ms.append((time.perf_counter() - t) * 1e3)
        if r.tracked:
            gt_map = inv_T(T0) @ fr.gt_pose
            pos_err.append(r.T_map_cam[:3, 3] - gt_map[:3, 3])
            stamps.append(fr.stamp)
            cams.append(r.T_map_cam[:3, 3].copy())
            gts.append(gt_map[:3, 3])
        if i % map_every == 0 and i > 0 and r.tracked:
            a = f.surfel_arrays(f.cfg.association.confidence_stable)["positions"].astype(np.float64)
            if len(a) > 100:
                surface = (fr.gt_surface if fr.gt_surface is not None else seq.gt_points).astype(np.float64)
                tree = cKDTree(surface)
                dist = surface_distance(a @ T0[:3, :3].T + T0[:3, 3], surface, tree, cloud_normals(surface, tree))
                map_rmse.append(float(np.sqrt(np.mean(dist**2))))
                map_out.append(float((dist > 0.002).mean()))
    r_ms = min(r_ms, ref_ms())
    with tempfile.TemporaryDirectory() as tmp:
        m = f.to_map_data()
        m.T_world_map = T0
        loc = Localizer.load(write_map(Path(tmp) / "map", m))
        est = [loc.localize(fr.left) for fr in queries]
        le = localization_errors(
            [r.T_map_cam if r.success else None for r in est], np.stack([fr.gt_pose for fr in queries]), T0
        )
    e = np.array(pos_err).reshape(-1, 3) * 1e3
    en = np.linalg.norm(e, axis=1)
    st = np.array(stamps)
    cfg = seq.config
    hz = cfg.breathing_hz
    amp = max((amplitude_at(st, e[:, k], hz) for k in range(3)), default=float("nan")) if len(e) else float("nan")
    c = np.array(cams).reshape(-1, 3) * 1e3
    return {
        "tracked": len(en),
        "fused_frames": len(ms),
        "ate_rms_mm": float(np.sqrt(np.mean(en**2))) if len(en) else None,
        "ate_max_mm": float(en.max()) if len(en) else None,
        "breath_amp_mm": amp,
        "breath_amp_share": amp / (cfg.breathing_amplitude * 1e3) if cfg.breathing_amplitude > 0 else None,
        "extent_mm": (c.max(0) - c.min(0)).tolist() if len(c) else None,
        # the reported camera's path (mm) and the true one's: a still camera's should be ~0
        "path_mm": path_length(c),
        "gt_path_mm": path_length(np.array(gts).reshape(-1, 3) * 1e3),
        "map_rmse_mm": 1e3 * float(np.mean(map_rmse)) if map_rmse else None,
        "map_outliers_2mm": float(np.mean(map_out)) if map_out else None,
        "map_frames": len(map_rmse),
        "loc_recall": float(le["recall_2mm_1.5deg"]),
        "loc_queries": len(queries),
        "fusion_ms_median": float(np.median(ms)),
        "ref_ms": r_ms,
    }


def flights(args) -> list[tuple[str, str, str, SimConfig]]:
    w, h = (int(x) for x in args.size.lower().split("x"))
    out = []
    real = SHARED / "scared_d1k2"
    for scene in args.scenes.split(","):
        if scene == "real" and not real.is_dir():
            print(f"  real-texture flights skipped: {real} not found", flush=True)
            continue
        for camera in args.cameras.split(","):
            motion = "still" if camera == "still" else args.motion
            base = dict(width=w, height=h, frames=args.frames, motion=motion, seed=args.seed)
            if scene == "real":
                base["scene_from"] = str(real)
            for name in args.deformations.split(","):
                out.append((scene, camera, name, SimConfig(**base, **DEFORMATIONS[name])))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x512", help="WIDTHxHEIGHT")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--motion", default="follow", help="the moving camera's motion")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="procedural,real")
    ap.add_argument("--cameras", default="moving,still")
    ap.add_argument("--deformations", default="none,breath,strong", help=f"of {', '.join(DEFORMATIONS)}")
    ap.add_argument("--variants", default="rigid", help="rigid, deform, deform:KEY=VALUE[:KEY=VALUE] (comma-separated)")
    ap.add_argument("--depth", default="stereo", choices=("stereo", "gt"))
    ap.add_argument("--map-every", type=int, default=10, help="score the map every N-th frame")
    ap.add_argument("--json", default="", help="write all figures to this file")
    args = ap.parse_args()
    variants = args.variants.split(",")
    rows = []
    for scene, camera, name, cfg in flights(args):
        t = time.perf_counter()
        seq = simulate(cfg)
        d = depth_maps(seq, args.depth)
        row = {"scene": scene, "camera": camera, "deformation": name}
        for v in variants:
            row[v] = run(seq, d, v, args.map_every)
        rows.append(row)
        print(f"[{scene} {camera} {name}] {time.perf_counter() - t:.0f} s", flush=True)
        del seq, d
    base = {(r["scene"], r["camera"]): r for r in rows if r["deformation"] == "none"}
    for r in rows:
        b = base.get((r["scene"], r["camera"]))
        for v in variants:
            x = r[v]
            ref = b["rigid"] if b is not None and "rigid" in b else None
            x["ate_ratio"] = (
                x["ate_rms_mm"] / ref["ate_rms_mm"] if ref and ref["ate_rms_mm"] and x["ate_rms_mm"] else None
            )
            x["map_ratio"] = (
                x["map_rmse_mm"] / ref["map_rmse_mm"] if ref and ref["map_rmse_mm"] and x["map_rmse_mm"] else None
            )
            x["ms_ratio"] = x["fusion_ms_median"] / r["rigid"]["fusion_ms_median"] if "rigid" in r else None
    print(f"\n{args.size}, {args.frames} frames, moving = {args.motion}, depth {args.depth}\n")
    print(
        "| scene | camera | deformation | variant | ATE rms / max mm | x rigid flight | amp @f_b mm (share) | "
        "extent x/y/z mm | path mm (true) | map RMSE mm (x rigid) | map > 2 mm | loc recall | ms/frame (x rigid) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for v in variants:
            x = r[v]
            f2 = lambda a, k=3: "-" if a is None or not np.isfinite(a) else f"{a:.{k}f}"  # noqa: E731
            share = f" ({100 * x['breath_amp_share']:.0f} %)" if x["breath_amp_share"] is not None else ""
            ext = "/".join(f"{a:.2f}" for a in x["extent_mm"]) if x["extent_mm"] else "-"
            mp = f"{f2(x['map_rmse_mm'])} ({f2(x['map_ratio'], 2)})"
            out = f"{100 * x['map_outliers_2mm']:.2f} %" if x["map_outliers_2mm"] is not None else "-"
            print(
                f"| {r['scene']} | {r['camera']} | {r['deformation']} | {v} | {f2(x['ate_rms_mm'])} / "
                f"{f2(x['ate_max_mm'])} | {f2(x['ate_ratio'], 2)} | {f2(x['breath_amp_mm'])}{share} | {ext} | "
                f"{f2(x['path_mm'], 2)} ({f2(x['gt_path_mm'], 2)}) | {mp} | "
                f"{out} | {x['loc_recall']:.2f} ({x['loc_queries']}) | {x['fusion_ms_median']:.1f} "
                f"({f2(x['ms_ratio'], 2)}; {x['fusion_ms_median'] / x['ref_ms']:.2f} ref) |"
            )
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
