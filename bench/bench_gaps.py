#!/usr/bin/env python3
"""Tracking through the gaps a live graph leaves between its depth frames, in process, per configuration IN THE
SAME RUN.

A live graph fuses the depth frames its depth stage finishes: at 30 frames/s in and 7-15 depth maps/s, every 2nd
to 4th camera frame, and at a start or on a busy host more. Here every ``--steps``-th frame of a 640x512 flight
(20 fps, follow: the bench_live flights, procedural, with two instruments and their computed mask, and real
texture from ../shared/data/scared_d1k2, without and with two instruments) goes through the in-process pipeline
(rectify, depth stage, fusion: what run-bag does; no image-only poses between them), for each ``--variants`` set
of FusionConfig fields.

Per flight, step and variant: frames tracked (ok or relocalized), map restarts, relocalizations, lost frames, new
segments; the pose error of every tracked frame against the simulator's truth, relative to its map's start (a
restart or a new segment starts a new map: its origin is anchored again), its median and max, and how many
tracked frames were >= 0.5 mm off (wrong poses reported as tracked).

    python bench/bench_gaps.py                        # young_confirm_motion 0 against the default
    python bench/bench_gaps.py --steps 1,6 --variants "young_confirm_motion=0.1"
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from overrides import parse_variants  # noqa: E402

from lapnav.fusion import FusionConfig, Status  # noqa: E402
from lapnav.geometry import inv_T  # noqa: E402
from lapnav.pipeline import MappingPipeline  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402
from lapnav_ros.harness.configs import load_run_configs  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
STARTS = (Status.INITIALISED, Status.RESTARTED, Status.NEW_SEGMENT)


def flights(frames: int) -> dict:
    base = dict(width=640, height=512, frames=frames, motion="follow", fps=20.0, seed=1)
    out = {"procedural": (SimConfig(**base), "none"), "instruments": (SimConfig(**base, instruments=2), "computed")}
    if (SHARED / "scared_d1k2").is_dir():
        out["real texture"] = (SimConfig(**base, scene_from=str(SHARED / "scared_d1k2")), "none")
        out["real instruments"] = (SimConfig(**base, scene_from=str(SHARED / "scared_d1k2"), instruments=2), "computed")
    else:
        print(f"real texture: skipped ({SHARED / 'scared_d1k2'} not found)")
    return out


def run(seq, mask: str, step: int, fusion_cfg) -> dict:
    cfg = load_run_configs()
    pipe = MappingPipeline(seq.camera, cfg.depth, fusion_cfg, "stereo", cfg.rectify, mask)
    counts = {"fed": 0, "tracked": 0, "restarted": 0, "relocalized": 0, "lost": 0, "new_segment": 0}
    errs, anchor = [], None
    for i, fr in enumerate(seq.frames):
        if i % step:
            continue
        tr = pipe.process(fr).track
        counts["fed"] += 1
        counts["restarted"] += tr.status is Status.RESTARTED
        counts["relocalized"] += tr.status is Status.RELOCALIZED
        counts["new_segment"] += tr.status is Status.NEW_SEGMENT
        counts["lost"] += tr.status is Status.LOST
        if tr.status in STARTS:
            anchor = (fr.gt_pose, tr.T_map_cam)
        if tr.tracked and anchor is not None:
            counts["tracked"] += 1
            gt = anchor[1] @ inv_T(anchor[0]) @ fr.gt_pose
            errs.append(float(np.linalg.norm(gt[:3, 3] - tr.T_map_cam[:3, 3]) * 1e3))
    e = np.array(errs)
    return {
        **counts,
        "err_median_mm": float(np.median(e)) if e.size else None,
        "err_max_mm": float(e.max()) if e.size else None,
        "wrong_tracked": int((e >= 0.5).sum()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--steps", default="1,4,6,8", help="comma-separated: every N-th frame is fed")
    ap.add_argument("--variants", default="young_confirm_motion=0;", help="';'-separated sets of KEY=VALUE,...")
    ap.add_argument("--flights", default="", help="comma-separated names (default: all)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cfgs = parse_variants(ap, FusionConfig, a.variants)
    rows = []
    for name, (sim, mask) in flights(a.frames).items():
        if a.flights and name not in a.flights.split(","):
            continue
        seq = simulate(sim)
        for step in (int(s) for s in a.steps.split(",")):
            for label, fc in cfgs.items():
                r = {"flight": name, "step": step, "variant": label, **run(seq, mask, step, fc)}
                rows.append(r)
                med, mx = r["err_median_mm"], r["err_max_mm"]
                print(
                    f"{name:12s} every {step:2d}  {label:24s} tracked {r['tracked']}/{r['fed']}  restarts "
                    f"{r['restarted']}  relocalized {r['relocalized']}  lost {r['lost']}  new segments "
                    f"{r['new_segment']}  error median {med if med is None else round(med, 3)} max "
                    f"{mx if mx is None else round(mx, 3)} mm  >= 0.5 mm tracked {r['wrong_tracked']}",
                    flush=True,
                )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
