#!/usr/bin/env python3
"""How well the model check tells a right pose from a wrong one, per configuration IN THE SAME RUN.

For each flight (640x512 20 fps follow flights, seed 1: procedural and real texture from ../shared/data/scared_d1k2,
each without and with two instruments and their exact mask; exact depth, so that only the check is measured) and
each ``--steps`` N, every N-th frame is fused (as a live graph whose depth stage finishes every N-th camera
frame). At each tracked frame, the next fed frame is judged by ``ModelView.judge`` (with the tracker's recent
history, as the tracker would) at its true pose and at poses moved off it: 0.25 / 0.5 / 1 mm along x, 1 mm along
y and along z, 0.5 / 1 deg about y, 2 mm along x; and a frame of another flight at the true pose ("foreign").

Per flight, step and variant (``--variants``: ';'-separated sets of FusionConfig KEY=VALUE): frames lost by the
tracker, and how many of the judged poses passed, per offset ("true" should pass, every other >= 0.5 mm should
not), with how many passed by the texture's peak test (lapnav.fusion.model_check.texture_peak). With ``--surface``,
the peak test's figures at every judged pose too: the best shifted correlation minus the one at the pose (min /
median / max).

    python bench/bench_model_check.py                                    # the peak test off against the default
    python bench/bench_model_check.py --steps 4 --surface --flights "real texture+instruments"
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from overrides import parse_variants  # noqa: E402

from lapnav.fusion import Fusion, FusionConfig  # noqa: E402
from lapnav.geometry import inv_T  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
OFFSETS = {  # name: (translation mm, axis, rotation deg about y)
    "true": (0.0, 0, 0.0),
    "0.25mm": (0.25, 0, 0.0),
    "0.5mm": (0.5, 0, 0.0),
    "1mm": (1.0, 0, 0.0),
    "1mm y": (1.0, 1, 0.0),
    "1mm z": (1.0, 2, 0.0),
    "0.5deg": (0.0, 0, 0.5),
    "1deg": (0.0, 0, 1.0),
    "2mm": (2.0, 0, 0.0),
}


def moved(T: np.ndarray, t_mm: float, axis: int, r_deg: float) -> np.ndarray:
    D = np.eye(4)
    D[axis, 3] = t_mm * 1e-3
    a = np.radians(r_deg)
    D[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return T @ D


def flights(frames: int, wanted: str) -> dict:
    base = dict(width=640, height=512, frames=frames, motion="follow", fps=20.0, seed=1)
    scenes = {"procedural": {}}
    if (SHARED / "scared_d1k2").is_dir():
        scenes["real texture"] = {"scene_from": str(SHARED / "scared_d1k2")}
    else:
        print(f"real texture: skipped ({SHARED / 'scared_d1k2'} not found)")
    out = {}
    for name, kw in scenes.items():
        for inst in (0, 2):
            label = name + ("+instruments" if inst else "")
            if not wanted or label in wanted.split(","):
                out[label] = (
                    SimConfig(**base, instruments=inst, **kw),
                    SimConfig(**{**base, "frames": 12, "seed": 5, "motion": "random"}, **kw),  # foreign
                )
    return out


def masked(fr):
    m = fr.gt_instrument_mask.astype(bool) if fr.gt_instrument_mask is not None else None
    d = fr.gt_depth.astype(np.float32)
    return (np.where(m, np.float32(np.nan), d) if m is not None else d), m


def run(seq, foreign, step: int, cfg: FusionConfig, surface: bool) -> dict:
    f = Fusion(cfg, seq.camera.rectified_view())

    def levels(fr):
        d, m = masked(fr)
        d, im, cf, m = f.frames.on_grid(d, fr.left, None, m)
        dv, frac = f.frames.depth_in_range(d)
        return f.frames.build(dv, im, cf, frac, m).levels

    fr = seq.frames
    passed = {k: [0, 0, 0] for k in (*OFFSETS, "foreign")}  # passed, of them by the peak test, judged
    gaps = {k: [] for k in passed}
    lost = 0
    for i in range(0, len(fr) - step, step):
        d, m = masked(fr[i])
        r = f.process(d, fr[i].left, fr[i].stamp, mask=m)
        lost += not r.tracked
        if i < 10 or not r.tracked:
            continue
        j = i + step
        T_true = inv_T(fr[0].gt_pose) @ fr[j].gt_pose
        lv = levels(fr[j])
        for name in passed:
            T = T_true if name == "foreign" else moved(T_true, *OFFSETS[name])
            L = levels(foreign[(i // step) % len(foreign)]) if name == "foreign" else lv
            info: dict = {}
            why = f.model.judge(L, T, info, f.t.nccs, f.t.sharps)
            p = passed[name]
            p[0] += why is None
            p[1] += why is None and "texture_peak" in info
            p[2] += 1
            if surface:
                mc = f.model.check(L, T, True)
                if np.isfinite(mc.side_ncc - mc.peak_ncc):
                    gaps[name].append(mc.side_ncc - mc.peak_ncc)
    out = {"lost": lost, "passed": passed}
    if surface:
        out["side_minus_peak"] = {
            k: [float(np.min(v)), float(np.median(v)), float(np.max(v))] for k, v in gaps.items() if v
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--steps", default="2,6", help="comma-separated: every N-th frame is fused")
    ap.add_argument("--variants", default="check_highlight_rise=0;", help="';'-separated sets of KEY=VALUE,...")
    ap.add_argument("--flights", default="", help="comma-separated names (default: all)")
    ap.add_argument("--surface", action="store_true", help="also the peak test's shifted - at-the-pose figures")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cfgs = parse_variants(ap, FusionConfig, a.variants)
    rows = []
    for name, (sim, other) in flights(a.frames, a.flights).items():
        seq, foreign = simulate(sim), simulate(other).frames
        for step in (int(s) for s in a.steps.split(",")):
            for label, cfg in cfgs.items():
                r = {"flight": name, "step": step, "variant": label, **run(seq, foreign, step, cfg, a.surface)}
                rows.append(r)
                cells = "  ".join(
                    f"{k} {p}/{n}" + (f" ({b} peak)" if b else "") for k, (p, b, n) in r["passed"].items()
                )
                print(f"{name:26s} every {step}  {label:24s} lost {r['lost']:3d}  passed: {cells}", flush=True)
                for k, (lo, med, hi) in r.get("side_minus_peak", {}).items():
                    print(f"    {k:8s} shifted - at the pose: min {lo:+.3f} median {med:+.3f} max {hi:+.3f}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
