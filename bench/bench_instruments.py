#!/usr/bin/env python3
"""Benchmark of lapnav with surgical instruments in the view (issue 28): procedural and real-texture flights with
instruments (lapnav.sim: shafts, wrists, jaws, moving on their own), scored against the simulator's exact poses
and tissue.

For each flight it runs, in the same process, on the same depth maps (the depth stage's, or exact with
``--depth gt``):

* ``clean``     : the same flight without instruments (the baseline);
* ``clean hidden``: the flight without instruments, with the instrument flight's exact masks: the tissue the
                  instruments hide is ignored and nothing is rendered over it (what hiding that much of the view
                  costs by itself, whatever the instruments look like);
* ``no mask``   : with instruments, nothing told about them (what lapnav did before masks);
* ``gt mask``   : with instruments and their exact mask (/ground_truth/instrument_mask: the best a mask can do);
* ``computed``  : with instruments and lapnav.instruments' CPU mask of each left image and its depth (its IoU,
                  precision and recall against the exact one are reported, and its ms per frame);
* ``gt_mask_occl``, ``computed_occl``: the same, and the depth of the tissue that the right view sees only behind
                  an instrument dropped (lapnav.instruments.occlusion, from the exact right-view mask / from the
                  right image's computed one, as depth_node does; stereo depth only);

and reports the ATE (RMS and max, mm) and its ratio to ``clean``, poses >= 0.5 mm off that were reported as
tracked, the share of map points > 2 mm from the tissue, /localize recall@(2 mm, 1.5 deg) over the held-back
frames (every 4th; their queries carry the same mask) and fusion ms per frame (with a reference workload measured
in the same run, as bench_fusion). Mask quality (IoU / precision / recall) needs a computed mask and is reported
when one exists. With stereo depth, a table of the depth beside the instruments: the instrument flight's depth
RMSE on the tissue outside the computed mask over the clean flight's (same frames), without and with the
half-occlusion band, and the band against the exact one (its recall, and what it takes besides).

    python bench/bench_instruments.py                                   # 640x512, 60 frames, 6 flights
    python bench/bench_instruments.py --size 320x256 --frames 30        # reduced
    python bench/bench_instruments.py --only "real ~30%" --seeds 0-5 --variants computed_occl

A single flight's ATE ratio moves with small changes of its depth (0.6-1.8x between seeds of the same flight, at
ATEs of 0.05-0.1 mm): ``--seeds`` runs every flight with each seed and ends with each variant's ratios per seed
and their geometric mean; ``--variants`` runs only the named ones (``clean`` always; mask figures need a computed
variant).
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
from lapnav.instruments import InstrumentMasker  # noqa: E402
from lapnav.instruments.occlusion import right_occluded  # noqa: E402
from lapnav.localization import Localizer  # noqa: E402
from lapnav.mapdir import write_map  # noqa: E402
from lapnav.metrics.localization import localization_errors  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402
from lapnav.sim.instruments import half_occlusion  # noqa: E402
from lapnav.stereo.config import DepthConfig  # noqa: E402
from lapnav.stereo.depth import DepthEstimator  # noqa: E402

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
VARIANTS = ("clean", "clean_hidden", "no_mask", "gt_mask", "gt_mask_occl", "computed", "computed_occl")


def depth_maps(seq, source: str) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
    """(depth maps, the stage's disparities or None for exact depth)."""
    if source == "gt":
        return [fr.gt_depth.astype(np.float32) for fr in seq.frames], None
    est = DepthEstimator(DepthConfig())
    res = [est.compute(fr.left, fr.right, seq.camera) for fr in seq.frames]
    return [r.depth.astype(np.float32) for r in res], [r.disparity for r in res]


def depth_beside(clean, inst, d_clean, d_inst, masks, bands) -> dict:
    """The published depth's error on the tissue outside the computed mask: the instrument flight's stereo depth
    against the clean flight's (same frames, same exact depth), with and without the band; and the band against
    the exact one (the right view's exact instruments at x - the tissue's exact disparity)."""
    fb = inst.camera.fx * inst.camera.baseline
    se = {"before": [0.0, 0.0], "after": [0.0, 0.0]}  # (instrument flight, clean flight) sums of squared errors
    hit = exact_n = extra = 0
    for fc, fi, dc, di, m, b in zip(clean.frames, inst.frames, d_clean, d_inst, masks, bands):
        g = fc.gt_depth
        b = np.zeros_like(m) if b is None else b
        exact = half_occlusion(fi.gt_instrument_mask_right, fb / g, fi.gt_instrument_mask)
        hit, exact_n, extra = hit + int((b & exact).sum()), exact_n + int(exact.sum()), extra + int((b & ~exact).sum())
        for k, keep in (("before", ~m), ("after", ~m & ~b)):
            ok = keep & np.isfinite(dc) & np.isfinite(di) & np.isfinite(g)
            se[k][0] += float(np.sum((di[ok] - g[ok]) ** 2))
            se[k][1] += float(np.sum((dc[ok] - g[ok]) ** 2))
    ratio = {k: float(np.sqrt(v[0] / v[1])) if v[1] > 0 else None for k, v in se.items()}
    n = sum(fr.gt_depth.size for fr in inst.frames)
    return {
        "depth_rmse_x_clean_outside_mask": ratio["before"],
        "depth_rmse_x_clean_outside_mask_and_band": ratio["after"],
        "band_recall": hit / max(exact_n, 1),
        "band_extra_share": extra / n,
    }


def without(depths, bands):
    """The depth maps NaN on each frame's band (None: unchanged)."""
    return [d if b is None else np.where(b, np.float32(np.nan), d) for d, b in zip(depths, bands)]


def run(seq, depths, masks, query_every: int = 4) -> dict:
    """Fuse every frame but the held-back ones, localize those (``masks``: per frame, or None); the figures of one
    variant."""
    f = Fusion(FusionConfig(), seq.camera)
    T0 = seq.frames[0].gt_pose
    errs, wrong, ms = [], 0, []
    queries = []
    r_ms = ref_ms()
    for i, (fr, d) in enumerate(zip(seq.frames, depths)):
        mask = None if masks is None else masks[i]
        if i % query_every == query_every - 1:
            queries.append((fr, mask))
            continue
        t = time.perf_counter()
        r = f.process(d, fr.left, fr.stamp, mask=mask)
        ms.append((time.perf_counter() - t) * 1e3)
        if r.tracked:
            e = 1e3 * float(np.linalg.norm((inv_T(fr.gt_pose) @ T0 @ r.T_map_cam)[:3, 3]))
            errs.append(e)
            wrong += e >= 0.5
    r_ms = min(r_ms, ref_ms())
    a = f.surfel_arrays(f.cfg.confidence_stable)["positions"].astype(np.float64)
    dist, _ = cKDTree(seq.gt_points).query(a @ T0[:3, :3].T + T0[:3, 3])
    with tempfile.TemporaryDirectory() as tmp:
        m = f.to_map_data()
        m.T_world_map = T0
        loc = Localizer.load(write_map(Path(tmp) / "map", m))
        est = [loc.localize(fr.left, mask=mk) for fr, mk in queries]
        le = localization_errors(
            [r.T_map_cam if r.success else None for r in est], np.stack([fr.gt_pose for fr, _ in queries]), T0
        )
    e = np.array(errs)
    return {
        "tracked": len(errs),
        "fused_frames": len(ms),
        "ate_rms_mm": float(np.sqrt(np.mean(e**2))) if len(e) else None,
        "ate_max_mm": float(e.max()) if len(e) else None,
        "wrong_tracked": int(wrong),
        "map_outliers_2mm": float((dist > 0.002).mean()) if len(dist) else None,
        "map_points": int(len(dist)),
        "loc_recall": float(le["recall_2mm_1.5deg"]),
        "loc_queries": len(queries),
        "fusion_ms_median": float(np.median(ms)),
        "ref_ms": r_ms,
    }


def mask_scores(masks, mms, inst) -> dict:
    """The computed masks' IoU (mean, p10 over frames with an instrument), precision and recall against the exact
    ones, and their ms per frame."""
    tp = sum(int((m & fr.gt_instrument_mask).sum()) for m, fr in zip(masks, inst.frames))
    fp = sum(int((m & ~fr.gt_instrument_mask).sum()) for m, fr in zip(masks, inst.frames))
    fn = sum(int((~m & fr.gt_instrument_mask).sum()) for m, fr in zip(masks, inst.frames))
    ious = [
        (m & fr.gt_instrument_mask).sum() / max((m | fr.gt_instrument_mask).sum(), 1)
        for m, fr in zip(masks, inst.frames)
        if fr.gt_instrument_mask.any()
    ]
    return {
        "iou_mean": float(np.mean(ious)),
        "iou_p10": float(np.percentile(ious, 10)),
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "ms_median": float(np.median(mms)),
    }


def parse_seeds(text: str) -> list[int]:
    """'0-5' -> 0..5, '0,3' -> [0, 3]."""
    out = []
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def flights(args, seed: int) -> list[tuple[str, SimConfig, dict]]:
    """(name, flight without instruments, the instruments' SimConfig fields) per flight; ``--only`` filters."""
    w, h = (int(x) for x in args.size.lower().split("x"))
    out = []
    real = SHARED / "scared_d1k2"
    for scene in ("procedural", "real"):
        if scene == "real" and not real.is_dir():
            print(f"  real-texture flights skipped: {real} not found", flush=True)
            continue
        base = dict(width=w, height=h, frames=args.frames, motion=args.motion, seed=seed)
        if scene == "real":
            base["scene_from"] = str(real)
        out.append((f"{scene} ~10%", SimConfig(**base), {}))
        out.append((f"{scene} large", SimConfig(**base), {"instrument_coverage": 0.30}))
        # the instruments nearer the lens (tips down to 20 % of the tissue's distance): ~30 % of the view
        out.append((f"{scene} ~30%", SimConfig(**base), {"instrument_coverage": 0.30, "instrument_nearest": 0.2}))
    only = [o.strip() for o in args.only.split(",") if o.strip()]
    return [f for f in out if not only or f[0] in only]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x512", help="WIDTHxHEIGHT")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--motion", default="follow")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", default="", help="seeds to run each flight with: '0-5', '0,3' (overrides --seed)")
    ap.add_argument("--variants", default="", help=f"a comma-separated subset of {', '.join(VARIANTS[1:])}")
    ap.add_argument("--instruments", type=int, default=2)
    ap.add_argument("--depth", default="stereo", choices=("stereo", "gt"))
    ap.add_argument("--json", default="", help="write all figures to this file")
    ap.add_argument(
        "--only", default="", help="comma-separated flight names (e.g. 'procedural ~30%%,real ~30%%'); default: all"
    )
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    want = {v.strip() for v in args.variants.split(",") if v.strip()} or set(VARIANTS)
    if want - set(VARIANTS):
        ap.error(f"unknown variants: {', '.join(sorted(want - set(VARIANTS)))}")
    rows = []
    for seed, (name, cfg, inst_fields) in ((s, f) for s in seeds for f in flights(args, s)):
        t = time.perf_counter()
        clean = simulate(cfg)
        icfg = SimConfig(**{**cfg.__dict__, "instruments": args.instruments, **inst_fields})
        inst = simulate(icfg)
        cover = float(np.mean([fr.gt_instrument_mask.mean() for fr in inst.frames]))
        d_clean, _ = depth_maps(clean, args.depth)
        row = {"flight": name, "seed": seed, "coverage": cover, "clean": run(clean, d_clean, None)}
        if "clean_hidden" in want:
            row["clean_hidden"] = run(clean, d_clean, [fr.gt_instrument_mask for fr in inst.frames])
        d, disp = depth_maps(inst, args.depth)
        if "no_mask" in want:
            row["no_mask"] = run(inst, d, None)
        gt_masks = [fr.gt_instrument_mask for fr in inst.frames]
        if "gt_mask" in want:
            row["gt_mask"] = run(inst, d, gt_masks)
        computed = want & {"computed", "computed_occl"}
        masker, masks, mms, bands = InstrumentMasker(), [], [], []
        for i, (fr, dm) in enumerate(zip(inst.frames, d) if computed else ()):
            t0 = time.perf_counter()
            res = masker.compute(fr.left, dm, inst.camera, kind="depth")
            masks.append(res.mask)
            mms.append(res.ms)
            bands.append(None if disp is None else masker.occluded(fr.right, disp[i], res.mask))
            row.setdefault("_occl_ms", []).append((time.perf_counter() - t0) * 1e3 - res.ms)
        if "computed" in want:
            row["computed"] = run(inst, d, masks)
        if disp is not None:  # the depth's half-occlusion band dropped (lapnav.instruments.occlusion)
            if "gt_mask_occl" in want:
                gt_bands = [
                    right_occluded(fr.gt_instrument_mask_right, disp[i], fr.gt_instrument_mask)
                    for i, fr in enumerate(inst.frames)
                ]
                row["gt_mask_occl"] = run(inst, without(d, gt_bands), gt_masks)
            if "computed_occl" in want:
                row["computed_occl"] = run(inst, without(d, bands), masks)
            if computed:
                row["occlusion"] = {
                    "band_share": float(np.mean([0 if b is None else b.mean() for b in bands])),
                    "ms_median": float(np.median(row.pop("_occl_ms"))),
                    **depth_beside(clean, inst, d_clean, d, masks, bands),
                }
        row.pop("_occl_ms", None)
        if computed:
            row["mask"] = mask_scores(masks, mms, inst)
        base = row["clean"]["ate_rms_mm"]
        for k in VARIANTS[1:]:
            if k not in row:
                continue
            a = row[k]["ate_rms_mm"]
            row[k]["ate_ratio"] = a / base if a is not None and base else None
        rows.append(row)
        print(f"[{name}, seed {seed}] {100 * cover:.1f} % of the view, {time.perf_counter() - t:.0f} s", flush=True)
    print(f"\n{args.size}, {args.frames} frames, {args.motion}, {args.instruments} instruments, depth {args.depth}\n")
    print(
        "| flight | cover | variant | ATE rms / max mm | x clean | wrong tracked | map > 2 mm | loc recall | ms/frame |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for k in (k for k in VARIANTS if k in r):
            v = r[k]
            ratio = f"{v['ate_ratio']:.2f}" if v.get("ate_ratio") is not None else "-"
            ms = f"{v['fusion_ms_median']:.0f} ({v['fusion_ms_median'] / v['ref_ms']:.2f} ref)"
            ate = f"{v['ate_rms_mm']:.3f} / {v['ate_max_mm']:.3f}" if v["ate_rms_mm"] is not None else "-"
            out = f"{100 * v['map_outliers_2mm']:.2f} %" if v["map_outliers_2mm"] is not None else "- (no map)"
            print(
                f"| {r['flight']} ({r['seed']}) | {100 * r['coverage']:.1f} % | {k} | {ate} | {ratio} | "
                f"{v['wrong_tracked']} | {out} | {v['loc_recall']:.2f} ({v['loc_queries']}) | {ms} |"
            )
    occl = [r for r in rows if "occlusion" in r]
    if occl:
        print(
            "\n| flight | depth RMSE outside the mask, x clean | outside mask and band | band share | band recall "
            "| band extra | band ms |"
        )
        print("|---|---|---|---|---|---|---|")
        for r in occl:
            o = r["occlusion"]
            print(
                f"| {r['flight']} ({r['seed']}) | {o['depth_rmse_x_clean_outside_mask']:.2f} | "
                f"{o['depth_rmse_x_clean_outside_mask_and_band']:.2f} | {100 * o['band_share']:.1f} % | "
                f"{o['band_recall']:.3f} | {100 * o['band_extra_share']:.2f} % | {o['ms_median']:.1f} |"
            )
    print("\n| flight | mask IoU mean / p10 | precision | recall | mask ms |")
    print("|---|---|---|---|---|")
    for r in (r for r in rows if "mask" in r):
        m = r["mask"]
        print(
            f"| {r['flight']} ({r['seed']}) | {m['iou_mean']:.3f} / {m['iou_p10']:.3f} | {m['precision']:.3f} | "
            f"{m['recall']:.3f} | {m['ms_median']:.1f} |"
        )
    if len(seeds) > 1:
        print_over_seeds(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    return 0


def print_over_seeds(rows) -> None:
    """Each flight's ATE ratio to ``clean`` per seed and its geometric mean over the seeds, per variant."""
    print("\n| flight | variant | ATE x clean per seed | geometric mean | seeds <= 1.2x |")
    print("|---|---|---|---|---|")
    for name in dict.fromkeys(r["flight"] for r in rows):
        mine = [r for r in rows if r["flight"] == name]
        for k in VARIANTS[1:]:
            ratios = [r[k]["ate_ratio"] for r in mine if k in r and r[k].get("ate_ratio")]
            if not ratios:
                continue
            gm = float(np.exp(np.mean(np.log(ratios))))
            per = ", ".join(f"{x:.2f}" for x in ratios)
            print(f"| {name} | {k} | {per} | {gm:.2f} | {sum(x <= 1.2 for x in ratios)} of {len(ratios)} |")


if __name__ == "__main__":
    sys.exit(main())
