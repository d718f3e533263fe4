#!/usr/bin/env python3
"""Benchmark of the CPU instrument mask (lapnav.instruments, issue 28 part 2) against the simulator's exact masks.

Flights (lapnav.sim, held-out seeds: the method was developed on seeds 0-1): procedural and real-texture
(``scene_from`` SCARED d1k2) scenes x N = 1, 2, 3 instruments x coverage default (0.05 + 0.025 N) and 0.3; each
setting flies ``--seeds`` (one flight per seed, the motion cycling through zoom_in, zoom_out, follow, random,
loop), every ``--stride``-th frame scored. Modes, on the same frames:

* ``mono``   : the left image alone (appearance and the region rules);
* ``stereo`` : + the depth stage's disparity of the pair (lapnav.stereo.depth, DepthConfig());
* ``model``  : + the tissue's exact depth as ``model_depth`` (what the fusion model's rendering at the tracked
  pose gives at best).

Per setting and mode: IoU mean and 10th percentile over the frames, precision and recall (means over the frames),
ms per compute() (mean, 90th percentile). Clean flights (no instrument) give the share of the view masked (false
positives; their specular highlights included). Stress rows: the same flights with a red colour cast (green and
blue x 0.85: a white balance off by 15 %) and desaturated (colour halved towards grey: pale tissue), stereo mode
(the depth recomputed on the stressed pair). Real video: the SurgT da Vinci clip in ../shared/data (rectified,
640x512, stereo; no masks: the share masked per frame), and any labelled frames given with ``--labelled IMAGE
MASK`` (mask nonzero = instrument; e.g. an EndoVis 2017 frame, cropped with ``--crop X,Y,W,H``): IoU.

Timing: the CPU is shared, so every time comes with a reference workload measured in the same run (``ref_ms``: 60
element-wise NumPy ops over 1M float32, best of 3, before and after; as bench_fusion) and as a ratio to it.

    python bench/bench_instrument_mask.py                      # 640x512, 2 flights x 30 frames per setting
    python bench/bench_instrument_mask.py --quick              # 1 flight x 12 frames per setting
    python bench/bench_instrument_mask.py --overlays /tmp/instmask   # + PNG overlays of a few frames
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from overrides import add_set_option, parse_overrides  # noqa: E402
from reference import ref_ms  # noqa: E402

from lapnav.instruments import InstrumentMaskConfig, InstrumentMasker  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402
from lapnav.stereo.config import DepthConfig  # noqa: E402
from lapnav.stereo.depth import DepthEstimator  # noqa: E402

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
MOTIONS = ("zoom_in", "zoom_out", "follow", "random", "loop")
MODES = ("mono", "stereo", "model")
STRESS = {
    "red cast": lambda im: np.clip(im * np.float32([1.0, 0.85, 0.85]), 0, 255).astype(np.uint8),
    "desaturated": lambda im: np.clip(
        im.mean(axis=2, keepdims=True) + 0.5 * (im - im.mean(axis=2, keepdims=True)), 0, 255
    ).astype(np.uint8),
}


def scores(mask: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    """(IoU, precision, recall); an empty prediction has precision 1, an empty truth recall 1."""
    inter = float(np.count_nonzero(mask & gt))
    union = float(np.count_nonzero(mask | gt))
    n_m, n_g = float(np.count_nonzero(mask)), float(np.count_nonzero(gt))
    return (inter / union if union else 1.0), (inter / n_m if n_m else 1.0), (inter / n_g if n_g else 1.0)


def summary(rows: list[tuple[float, float, float, float]]) -> dict:
    a = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return {
        "frames": len(a),
        "iou_mean": float(a[:, 0].mean()),
        "iou_p10": float(np.percentile(a[:, 0], 10)),
        "precision": float(a[:, 1].mean()),
        "recall": float(a[:, 2].mean()),
        "ms_mean": float(a[:, 3].mean()),
        "ms_p90": float(np.percentile(a[:, 3], 90)),
    }


def settings(args) -> list[tuple[str, dict]]:
    out = []
    real = SHARED / "scared_d1k2"
    for scene in ("procedural", "real-texture"):
        if scene == "real-texture" and not real.is_dir():
            print(f"  real-texture flights skipped: {real} not found", flush=True)
            continue
        for n in (1, 2, 3):
            for cov in (0.0, 0.3):
                kw = dict(instruments=n, instrument_coverage=cov)
                if scene == "real-texture":
                    kw["scene_from"] = str(real)
                out.append((f"{scene} N={n} cov={'0.3' if cov else 'default'}", kw))
    return out


def flight(args, kw: dict, i: int, setting: int = 0):
    """Flight i of a setting: seed args.seeds[i], the motion cycling over the settings and flights."""
    w, h = (int(x) for x in args.size.lower().split("x"))
    seed = args.seeds[i % len(args.seeds)]
    motion = MOTIONS[(setting + i) % len(MOTIONS)]
    cfg = SimConfig(width=w, height=h, frames=args.frames, motion=motion, seed=seed, instrument_seed=seed, **kw)
    return simulate(cfg), f"seed {seed} {motion}"


def run_setting(args, index: int, name: str, kw: dict, masker: InstrumentMasker, out_dir: Path | None) -> dict:
    rows = {m: [] for m in MODES}
    stress = {s: [] for s in STRESS}
    for i in range(len(args.seeds)):
        seq, what = flight(args, kw, i, index)
        est = DepthEstimator(DepthConfig())
        shown = (0, len(seq.frames) // args.stride // 2)  # the frames written with --overlays
        for j, fr in enumerate(seq.frames[:: args.stride]):
            disp = est.compute(fr.left, fr.right, seq.camera).disparity
            gt = fr.gt_instrument_mask
            for mode in MODES:
                r = masker.compute(
                    fr.left,
                    None if mode == "mono" else disp,
                    seq.camera,
                    fr.tissue_depth if mode == "model" else None,
                )
                rows[mode].append((*scores(r.mask, gt), r.ms))
                if out_dir is not None and mode == "stereo" and i == 0 and j in shown:
                    save_overlay(out_dir / f"sim_{slug(name)}_{j}.png", fr.left, r.mask, gt)
            if args.stress:
                for s, f in STRESS.items():
                    left, right = f(fr.left), f(fr.right)
                    d = DepthEstimator(DepthConfig()).compute(left, right, seq.camera).disparity
                    r = masker.compute(left, d, seq.camera)
                    stress[s].append((*scores(r.mask, gt), r.ms))
        print(f"  {name}: {what} done", flush=True)
    res = {m: summary(v) for m, v in rows.items()}
    if args.stress:
        res["stress"] = {s: summary(v) for s, v in stress.items()}
    return res


def clean_flights(args, masker: InstrumentMasker) -> dict:
    """Share of the view masked on flights without instruments (every pixel masked is a false positive)."""
    out = {}
    real = SHARED / "scared_d1k2"
    for scene, kw in (("procedural", {}), ("real-texture", {"scene_from": str(real)})):
        if scene == "real-texture" and not real.is_dir():
            continue
        shares = {m: [] for m in ("mono", "stereo")}
        for i in range(len(args.seeds)):
            seq, _ = flight(args, dict(instruments=0, **kw), i, 2 * i + (scene != "procedural"))
            est = DepthEstimator(DepthConfig())
            for fr in seq.frames[:: args.stride]:
                disp = est.compute(fr.left, fr.right, seq.camera).disparity
                shares["mono"].append(masker.compute(fr.left).mask.mean())
                shares["stereo"].append(masker.compute(fr.left, disp, seq.camera).mask.mean())
        out[scene] = {
            m: {"frames": len(v), "masked_mean": float(np.mean(v)), "masked_max": float(np.max(v))}
            for m, v in shares.items()
        }
    return out


def surgt(args, masker: InstrumentMasker, out_dir: Path | None) -> dict | None:
    """The SurgT da Vinci clip, rectified and decimated to 640x512, stereo depth: share masked per frame."""
    d = SHARED / "surgt_davinci_1280x1024"
    if not (d / "video.mp4").is_file():
        return None
    from lapnav.datasets.calibration_io import load_stereo_camera
    from lapnav.datasets.video import StereoVideo, VideoConfig
    from lapnav.stereo.rectify import Rectifier

    cam = load_stereo_camera(d / "calibration.yaml", (1280, 1024))
    rect, est = Rectifier(), DepthEstimator(DepthConfig())
    shares, ms = [], []
    for i, fr in enumerate(StereoVideo([str(d / "video.mp4")], VideoConfig()).frames()):
        left, right, rc = rect.rectify(fr.left, fr.right, cam)
        left = cv2.resize(left, (640, 512), interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, (640, 512), interpolation=cv2.INTER_AREA)
        rc = rc.resized(640, 512)
        r = masker.compute(left, est.compute(left, right, rc).disparity, rc)
        shares.append(float(r.mask.mean()))
        ms.append(r.ms)
        if out_dir is not None and i in (0, 9):
            save_overlay(out_dir / f"surgt_{i}.png", left, r.mask)
    return {"frames": len(shares), "masked_share": [round(s, 5) for s in shares], "ms_mean": float(np.mean(ms))}


def labelled(args, masker: InstrumentMasker, out_dir: Path | None) -> list[dict]:
    """IoU on labelled real frames (--labelled IMAGE MASK), appearance only (no stereo pair), at --size."""
    w, h = (int(x) for x in args.size.lower().split("x"))
    out = []
    for k, (img_path, mask_path) in enumerate(args.labelled):
        img = cv2.imread(img_path, cv2.IMREAD_COLOR)
        gt = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE)
        if img is None or gt is None:
            raise SystemExit(f"cannot read {img_path} or {mask_path}")
        if args.crop:
            x, y, cw, ch = (int(v) for v in args.crop.split(","))
            img, gt = img[y : y + ch, x : x + cw], gt[y : y + ch, x : x + cw]
        rgb = cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
        g = cv2.resize((gt > 0).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        r = masker.compute(rgb)
        iou, p, rc = scores(r.mask, g)
        out.append({"image": Path(img_path).name, "iou": iou, "precision": p, "recall": rc, "ms": r.ms})
        if out_dir is not None:
            save_overlay(out_dir / f"labelled_{k}.png", rgb, r.mask, g)
    return out


def slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s)


def save_overlay(path: Path, rgb: np.ndarray, mask: np.ndarray, gt: np.ndarray | None = None) -> None:
    """Green: masked (and true), magenta: masked but not instrument, blue: instrument missed."""
    o = rgb.astype(np.float32)
    if gt is None:
        o[mask] = 0.5 * o[mask] + [0, 110, 0]
    else:
        for sel, col in ((mask & gt, [0, 110, 0]), (mask & ~gt, [150, 0, 150]), (~mask & gt, [0, 0, 160])):
            o[sel] = 0.45 * o[sel] + col
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.hstack([rgb, o.clip(0, 255).astype(np.uint8)]), cv2.COLOR_RGB2BGR))


def table(results: dict) -> list[str]:
    lines = [
        f"{'setting':34s} {'mode':7s} {'frames':>6s} {'IoU':>6s} {'p10':>6s} {'prec':>6s} {'recall':>6s} "
        f"{'ms':>6s} {'ms p90':>6s}"
    ]
    for name, res in results["settings"].items():
        for mode, s in list(res.items()):
            groups = s.items() if mode == "stress" else [(mode, s)]
            for m, v in groups:
                lines.append(
                    f"{name:34s} {m[:7]:7s} {v['frames']:6d} {v['iou_mean']:6.3f} {v['iou_p10']:6.3f} "
                    f"{v['precision']:6.3f} {v['recall']:6.3f} {v['ms_mean']:6.2f} {v['ms_p90']:6.2f}"
                )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x512", help="WIDTHxHEIGHT")
    ap.add_argument("--frames", type=int, default=30, help="frames per flight")
    ap.add_argument("--stride", type=int, default=3, help="score every this-th frame")
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4], help="one flight per seed and setting")
    ap.add_argument("--quick", action="store_true", help="12 frames, one seed")
    ap.add_argument("--no-stress", dest="stress", action="store_false", help="leave out the stress rows")
    ap.add_argument("--labelled", nargs=2, action="append", default=[], metavar=("IMAGE", "MASK"))
    ap.add_argument("--crop", default="", help="X,Y,W,H crop of the labelled frames (EndoVis: 320,28,1280,1024)")
    ap.add_argument("--overlays", default="", help="write PNG overlays of a few frames into this folder")
    ap.add_argument("--json", default="", help="write all figures to this file")
    add_set_option(ap, InstrumentMaskConfig, "min_known=0.2")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.seeds = 12, args.seeds[:1]
    out_dir = Path(args.overlays) if args.overlays else None
    masker = InstrumentMasker(InstrumentMaskConfig(**parse_overrides(ap, InstrumentMaskConfig, args.set)))
    masker.compute(np.zeros((64, 80, 3), np.uint8))  # warm-up
    ref0 = ref_ms()
    t0 = time.perf_counter()
    results: dict = {"size": args.size, "frames_per_flight": args.frames, "stride": args.stride, "seeds": args.seeds}
    results["settings"] = {
        name: run_setting(args, i, name, kw, masker, out_dir) for i, (name, kw) in enumerate(settings(args))
    }
    results["clean"] = clean_flights(args, masker)
    results["surgt"] = surgt(args, masker, out_dir)
    results["labelled"] = labelled(args, masker, out_dir)
    ref1 = ref_ms()
    results["ref_ms"] = 0.5 * (ref0 + ref1)
    every = [v for res in results["settings"].values() for m, v in res.items() if m in MODES]
    for mode in MODES:
        rs = [res[mode] for res in results["settings"].values()]
        n = sum(r["frames"] for r in rs)
        results.setdefault("all", {})[mode] = {
            "frames": n,
            "iou_mean": sum(r["iou_mean"] * r["frames"] for r in rs) / n,
            "iou_p10_worst_setting": min(r["iou_p10"] for r in rs),
            "precision": sum(r["precision"] * r["frames"] for r in rs) / n,
            "recall": sum(r["recall"] * r["frames"] for r in rs) / n,
            "ms_mean": sum(r["ms_mean"] * r["frames"] for r in rs) / n,
        }
        results["all"][mode]["ms_per_ref"] = results["all"][mode]["ms_mean"] / results["ref_ms"]
    results["wall_s"] = time.perf_counter() - t0
    print("\n".join(table(results)))
    for mode, a in results["all"].items():
        print(
            f"all {mode:7s}: {a['frames']} frames, IoU {a['iou_mean']:.3f} (worst setting p10 "
            f"{a['iou_p10_worst_setting']:.3f}), precision {a['precision']:.3f}, recall {a['recall']:.3f}, "
            f"{a['ms_mean']:.2f} ms ({a['ms_per_ref']:.2f} x ref {results['ref_ms']:.1f} ms)"
        )
    for scene, c in results["clean"].items():
        print(
            f"clean {scene}: masked share mono {c['mono']['masked_mean']:.5f} (max {c['mono']['masked_max']:.5f}), "
            f"stereo {c['stereo']['masked_mean']:.5f} (max {c['stereo']['masked_max']:.5f})"
        )
    if results["surgt"]:
        print(f"SurgT da Vinci (no masks): share masked per frame {results['surgt']['masked_share']}")
    for lab in results["labelled"]:
        print(f"labelled {lab['image']}: IoU {lab['iou']:.3f} prec {lab['precision']:.3f} rec {lab['recall']:.3f}")
    print(f"wall {results['wall_s']:.0f} s; {len(every)} setting x mode rows")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
