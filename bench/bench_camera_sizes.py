#!/usr/bin/env python3
"""Camera sizes (issue 26): the in-process run-bag over flights at 320x256, 640x512 and 1280x1024 (procedural and,
with ../shared/data, SCARED real texture), each with the default parameters and the variants that decide the
keyframe resolution: fusion at full resolution (``working_width 0``, the baseline of the issue) and keyframes at
the fused grid / at the camera's full size (``keyframe_width``). Reported per flight and variant: localization of
the held-back frames (recall at 2 mm / 1.5 deg, success rate, mean ms per query: the same code as /localize),
tracked share, ATE, fusion ms per frame, keyframe size and the map's recorded camera; ratios against
``working_width 0`` of the same run.

    python bench/bench_camera_sizes.py [--frames 40] [--seeds 1 2] [--sizes 320 640 1280] [--motion follow]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data" / "scared_d1k2"

VARIANTS = {  # name: FusionConfig overrides
    "default": {},
    "working_width=0": {"working_width": 0},
    "keyframe_width=320": {"keyframe_width": 320},
    "keyframe_width=0": {"keyframe_width": 0},
}


def make_bag(path: Path, width: int, texture: str, frames: int, seed: int, motion: str) -> Path:
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    kw = {"scene_from": str(SHARED)} if texture == "real" else {}
    seq = simulate(SimConfig(width=width, height=width * 4 // 5, frames=frames, motion=motion, seed=seed, **kw))
    write_sequence_bag(path, seq.camera, seq.frames, seq.gt_points)
    return path


def run(bag: Path, out: Path, overrides: dict) -> dict:
    from lapnav_ros.harness.configs import load_run_configs
    from lapnav_ros.harness.offline import run_offline

    cfg = load_run_configs()
    cfg.fusion = dataclasses.replace(cfg.fusion, **overrides)
    cfg.pipeline = dataclasses.replace(cfg.pipeline, rerun=False)
    with contextlib.redirect_stdout(io.StringIO()):
        run_offline(bag, out, cfg, log=lambda *_: None, quiet=True)
    rep = json.loads((out / "report.json").read_text())
    man = json.loads((out / "map" / "manifest.json").read_text())
    loc, tr = rep["localization"], rep["trajectory"]
    return {
        "recall": loc["recall_2mm_1.5deg"],
        "success": loc["success_rate"],
        "ms_query": rep["runtime_ms"]["localize"],
        "tracked": tr["tracked_frames"] / max(tr["frames"], 1),
        "ate_mm": tr["ate_mm"],
        "fusion_ms": rep["runtime_ms"]["fusion"],
        "keyframes": man["keyframes"],
        "kf_size": "x".join(map(str, man.get("keyframe_size") or ["?"])),
        "map_camera": f"{man['camera']['left']['width']}x{man['camera']['left']['height']}",
    }


def cross(map_dir: Path, bag: Path) -> dict:
    """localize-bag: every left image of another flight over the same tissue against ``map_dir``."""
    import subprocess

    out = map_dir.parent / f"cross_{bag.name}"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lapnav_ros.cli.main",
            "localize-bag",
            str(map_dir),
            str(bag),
            "-o",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    if r.returncode:
        raise SystemExit(f"localize-bag failed: {r.stderr[-2000:]}")
    return json.loads((out / "report.json").read_text())["localization"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--sizes", type=int, nargs="+", default=[320, 640, 1280])
    ap.add_argument("--motion", default="follow")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--textures", nargs="+", default=["procedural", "real"], choices=["procedural", "real"])
    a = ap.parse_args()
    textures = [t for t in a.textures if t != "real" or SHARED.is_dir()]
    if not SHARED.is_dir():
        print(f"note: {SHARED} not found, real-texture flights skipped")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sizes_") as tmp:
        tmp = Path(tmp)
        for width in a.sizes:
            for texture in textures:
                for seed in a.seeds:
                    bag = make_bag(tmp / f"bag_{width}_{texture}_{seed}", width, texture, a.frames, seed, a.motion)
                    res = {}
                    for v in a.variants:
                        res[v] = run(bag, tmp / f"out_{width}_{texture}_{seed}_{v}", VARIANTS[v])
                        r = res[v]
                        print(
                            f"{width:5d} {texture:10s} seed {seed} {v:20s} recall {r['recall']:.2f} "
                            f"success {r['success']:.2f} {r['ms_query']:6.1f} ms/query tracked {r['tracked']:.2f} "
                            f"ATE {r['ate_mm']:.3f} mm fusion {r['fusion_ms']:5.1f} ms keyframes {r['keyframes']} "
                            f"at {r['kf_size']} map camera {r['map_camera']}",
                            flush=True,
                        )
                    rows.append((width, texture, seed, res))
                if texture == "real" and len(a.seeds) >= 2:  # the same tissue, another flight: other viewpoints
                    for v in a.variants:
                        q = cross(
                            tmp / f"out_{width}_{texture}_{a.seeds[0]}_{v}" / "map",
                            tmp / f"bag_{width}_{texture}_{a.seeds[1]}",
                        )
                        print(
                            f"{width:5d} {texture:10s} map of seed {a.seeds[0]}, queries of seed {a.seeds[1]} {v:20s} "
                            f"recall {q['recall_2mm_1.5deg']:.2f} success {q['success_rate']:.2f} "
                            f"({q['queries']} queries)",
                            flush=True,
                        )
    base = "working_width=0"
    if base in a.variants:
        print(f"\nratios against {base} of the same flight (recall difference, ms/query ratio):")
        for v in a.variants:
            if v == base:
                continue
            for width in a.sizes:
                sel = [r for w, _, _, r in rows if w == width]
                drec = [r[v]["recall"] - r[base]["recall"] for r in sel]
                ms = [r[v]["ms_query"] / r[base]["ms_query"] for r in sel if r[base]["ms_query"] > 0]
                mn = min(r[v]["recall"] for r in sel)
                print(
                    f"  {v:20s} {width:5d} px: recall min {mn:.2f}, minus baseline {min(drec):+.2f}..{max(drec):+.2f}, "
                    f"ms/query x{min(ms):.2f}..{max(ms):.2f}"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
