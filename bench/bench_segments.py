#!/usr/bin/env python3
"""Map segments (issue 30 item 4, lapnav.fusion.segments): flights where the camera goes on to new tissue after a
frame gap, with segments (the default ``new_segment_after``) against the code without them
(``new_segment_after: 0``) IN THE SAME RUN, on the same rendered frames (ground-truth depth, or ``--depth stereo``:
the depth stage's on the rendered pairs, with its confidence).

Flights (test/test_segments.py's ``segment_flight``, exact poses and surface):

* ``new_tissue``: over tissue A, a gap (frames left out: the stamps jump), then over tissue B that A's views never
  saw;
* ``return``: the same gap, then from B back over A (the segments can merge);
* ``clean``: A to B continuously (must start no segment);
* ``blackout``: ``clean`` with a gap over A (relocalized: must start no segment).

Per flight and variant: ``verified``: share of the frames posed in a segment whose start was verified (the tracked
share a report counts); segments started / merged; ATE (mm) of each segment at the end, aligned to the ground truth
on its own (SE(3), positions and orientations); ``map_err``: the median / p90 distance (mm) of segment 0's stable
surfels to the true surface (after the merge: the merged map, placed by the first frame's exact pose, no fit) and
the share > 2 mm; ms per frame.

``--recoverable``: the losses relocalization ends by itself (the default's measurement): flights with glitches
(blackout, reinsert, foreign frames of 1-8 frames; lapnav.sim.glitch) without segments, the longest run of frames
relocalization failed on before the camera was found again (frames and seconds of stamps); the default
``new_segment_after`` must lie above it.

    python bench/bench_segments.py                                    # procedural, 320x256
    python bench/bench_segments.py --scene-from ../shared/data/scared_d1k2 --altitude 0.04 --lateral 0.8
    python bench/bench_segments.py --recoverable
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
sys.path.insert(0, str(ROOT / "test"))

from test_segments import FLIGHTS, final_segment, segment_flight, surface_error  # noqa: E402

from lapnav.fusion import Fusion, FusionConfig, Status  # noqa: E402
from lapnav.metrics import trajectory_errors  # noqa: E402


def stereo_depths(frames, camera) -> list:
    """(depth, confidence) of every frame from the depth stage (lapnav.stereo, its default backend)."""
    from lapnav.stereo.config import DepthConfig
    from lapnav.stereo.depth import DepthEstimator

    est = DepthEstimator(DepthConfig())
    out = []
    for fr in frames:
        r = est.compute(fr.left, fr.right, camera)
        out.append((r.depth, r.confidence))
    return out


def run_variant(frames, camera, scene, cfg: FusionConfig, depths=None) -> dict:
    f = Fusion(cfg, camera)
    t0 = time.perf_counter()
    if depths is None:
        res = [f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp) for fr in frames]
    else:
        res = [f.process(d, fr.left, fr.stamp, confidence=c) for fr, (d, c) in zip(frames, depths)]
    ms = (time.perf_counter() - t0) * 1e3 / len(frames)
    groups: dict[int, list] = {}
    for fr, r in zip(frames, res):
        if r.tracked:
            k, T = final_segment(f, r.segment)
            groups.setdefault(k, []).append((fr.gt_pose, T @ r.T_map_cam))
    ate = {}
    for k, pairs in sorted(groups.items()):
        if len(pairs) >= 3:
            est, gt = np.array([p[1] for p in pairs]), np.array([p[0] for p in pairs])
            e = trajectory_errors(est, gt, degenerate_ratio=1.01)
            ate[k] = {"frames": len(pairs), "ate_mm": float(e["ate_mm"])}
        else:
            ate[k] = {"frames": len(pairs), "ate_mm": None}
    m = f.to_map_data()
    T0 = frames[0].gt_pose  # segment 0's frame = the first frame's camera
    p = m.positions.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
    d = map_error(scene, p)
    return {
        "frames": len(frames),
        "verified": sum(r.verified for r in res) / len(res),
        "tracked": sum(r.tracked for r in res) / len(res),
        "started": f.segments_started,
        "merged": f.segments_merged,
        "segments_end": f.segment_indices(),
        "ate": ate,
        "map_points": int(len(p)),
        "map_err_median_mm": float(np.nanmedian(d) * 1e3) if len(d) else None,
        "map_err_p90_mm": float(np.nanpercentile(d, 90) * 1e3) if len(d) else None,
        "map_off2mm": float(np.nanmean(d > 2e-3)) if len(d) else None,
        "ms_per_frame": ms,
        "new_segment_at": [fr.index for fr, r in zip(frames, res) if r.status is Status.NEW_SEGMENT],
        "merged_at": [fr.index for fr, r in zip(frames, res) if r.merged is not None],
    }


def map_error(scene, p: np.ndarray) -> np.ndarray:
    """m: the distance of world points from the true surface (procedural: the height field; a keyframe scene: the
    nearest mesh vertex)."""
    if hasattr(scene, "sample_height"):
        return surface_error(scene, p)
    from scipy.spatial import cKDTree

    v = scene.vertices[np.isfinite(scene.vertices).all(1)]
    return cKDTree(v).query(p)[0]


def recoverable(size, seed: int) -> list[dict]:
    """The longest relocalization-failing loss that ended by relocalization on glitch flights (segments off)."""
    from lapnav.sim import SimConfig, simulate
    from lapnav.sim.glitch import apply_to_trajectory
    from lapnav.sim.motion import trajectory
    from lapnav.sim.sequence import iter_frames

    n, start = 60, 30
    out = []
    for motion in ("follow", "random"):
        base = SimConfig(width=size[0], height=size[1], frames=n, motion=motion, seed=seed)
        seq = simulate(base)
        specs = ["blackout:{s}:8", "blackout:{s}:20", "reinsert:{s}:8:9", "reinsert:{s}:8:20"]
        specs += [f"foreign:{{s}}:{k}" for k in (1, 2, 4, 8)] + ["blur:{s}:8:4"]
        for spec in specs:
            spec = spec.format(s=start)
            cfg = SimConfig(width=size[0], height=size[1], frames=n, motion=motion, seed=seed, glitches=(spec,))
            g = cfg.glitches[0]
            poses = apply_to_trajectory(trajectory(cfg), cfg.glitches)
            last = n if g.kind == "reinsert" else g.end
            new = list(iter_frames(cfg, seq.scene, seq.camera, poses, indices=range(g.start, last)))
            frames = seq.frames[: g.start] + new + seq.frames[last:]
            f = Fusion(FusionConfig(new_segment_after=0.0), seq.camera)
            res = [f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp) for fr in frames]
            worst_n, worst_s, run_n, since, ended = 0, 0.0, 0, None, True
            for r in res:
                if r.tracked:
                    if run_n:
                        worst_n, worst_s = max(worst_n, run_n), max(worst_s, r.stamp - since)
                    run_n, since = 0, None
                elif r.status is Status.LOST and r.metrics.reloc_ms > 0:
                    run_n += 1
                    since = r.stamp if since is None else since
            if run_n:
                ended = False
            out.append(
                {
                    "motion": motion,
                    "glitch": spec,
                    "reloc_failed_frames": worst_n,
                    "until_found_s": worst_s,
                    "found_again": ended,
                    "tracked": sum(r.tracked for r in res) / len(res),
                }
            )
            print(json.dumps(out[-1]), flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="320x256", help="WIDTHxHEIGHT")
    ap.add_argument("--flights", default=",".join(FLIGHTS))
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--depth", default="gt", choices=("gt", "stereo"), help="ground-truth depth or the depth stage's")
    ap.add_argument("--gap", type=int, default=15, help="frames left out (the stamp gap; 15 = 1 s at 15 fps)")
    ap.add_argument("--scene-from", default="", help="a keyframe folder: its real texture (lapnav.sim.keyframe)")
    ap.add_argument("--altitude", type=float, default=0.045, help="m above the tissue")
    ap.add_argument("--lateral", type=float, default=1.0, help="scale of the flights' x/y path")
    ap.add_argument(
        "--after",
        default="",
        help="comma list of other new_segment_after values (s) to run beside the default and off",
    )
    ap.add_argument("--recoverable", action="store_true", help="measure the losses relocalization ends instead")
    ap.add_argument("--json", default="", help="write all figures to this file")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    args.after = [float(a) for a in args.after.split(",") if a.strip()]
    if args.recoverable:
        rows = recoverable(size, int(args.seeds.split(",")[0]))
        worst = max((r for r in rows if r["found_again"]), key=lambda r: r["until_found_s"], default=None)
        print(f"longest loss relocalization ended: {worst}")
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for kind in args.flights.split(","):
            frames, camera, scene = segment_flight(
                kind, seed, *size, args.gap, args.scene_from, args.altitude, args.lateral
            )
            depths = stereo_depths(frames, camera) if args.depth == "stereo" else None
            variants = [("segments", FusionConfig())]
            variants += [(f"after={a:g}", FusionConfig(new_segment_after=a)) for a in args.after]
            for name, cfg in [*variants, ("off", FusionConfig(new_segment_after=0.0))]:
                r = run_variant(frames, camera, scene, cfg, depths)
                r.update(flight=kind, seed=seed, variant=name, scene=args.scene_from or "procedural", depth=args.depth)
                rows.append(r)
                print(json.dumps(r, default=str), flush=True)
    print()
    print("| flight | seed | variant | frames | verified | tracked | started | merged | ATE mm per segment (poses) | "
          "map err median / p90 mm | > 2 mm | ms/frame |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ate = ", ".join(
            f"{k}: {v['ate_mm']:.3f} ({v['frames']})" if v["ate_mm"] is not None else f"{k}: - ({v['frames']})"
            for k, v in r["ate"].items()
        )
        me = f"{r['map_err_median_mm']:.4f} / {r['map_err_p90_mm']:.4f}" if r["map_err_median_mm"] is not None else "-"
        print(
            f"| {r['flight']} | {r['seed']} | {r['variant']} | {r['frames']} | {100 * r['verified']:.1f} % | "
            f"{100 * r['tracked']:.1f} % | {r['started']} | {r['merged']} | {ate} | {me} | "
            f"{100 * (r['map_off2mm'] or 0):.2f} % | {r['ms_per_frame']:.0f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
