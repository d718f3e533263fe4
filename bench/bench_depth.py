#!/usr/bin/env python3
"""Depth-stage timing: ms per frame per backend at 640x512 and 1280x1024, against plain OpenCV SGBM.

The baseline is the data README's reference SGBM (3-way, block 5, P1 600, P2 2400, uniqueness 5, speckle
100/2, LR check 1 px, 128 disparities from 0, no padding, no filling) as the bare OpenCV call
(``StereoSGBM.compute``, int16 out), measured in the same run, interleaved round-robin with the other methods
so that load changes on a shared machine hit all of them alike; each method's wall time and CPU time (of the
whole process, all threads: OpenCV's and numba's) per call, medians.  Also timed: the same settings through the
``sgbm`` backend (+ conversion to px, checks, confidence; the baseline of earlier reports), the tuned path
through ``DepthEstimator.compute`` (range from the camera, padding, matching, checks, confidence, filling,
smoothing, disparity -> depth), its matching alone (``SgbmBackend.matched_disparity``), its post-processing
alone (``SgbmBackend.refine`` on a fixed matched map), and the tuned path with the NumPy reference
post-processing (``sgbm_compiled: false``).  The rig is laparoscope-like: fx = 0.81·width px, baseline 4.3 mm,
depth 20-200 mm.

``--flights``: accuracy instead of timing, on simulated 640x512 flights (the four motions over the real texture
of shared/data/scared_d1k2 via ``SimConfig(scene_from=...)`` when it is there, and over the procedural
tissue): plain SGBM's depth RMSE over its own answered pixels against that of the published depth (what
/stereo/depth carries), with both densities over the ground-truth pixels. ``--backends`` there adds each listed
backend's published depth (``NAME[:KEY=VALUE...]``: a backend with DepthConfig fields set, flat names, e.g.
``dis:dis_vr_iterations=5`` or ``sgbm:working_width=0``; ``sgbm`` alone is the default row), with its median ms
and CPU ms per frame in the stream and their ratio to the bare OpenCV call of plain SGBM (``StereoSGBM.compute``
over the camera's range, at the frames' size, CPU time of the whole process) timed on the same frames,
interleaved; ``--flight-size`` (1280x1024) and ``--glitch`` (``blackout:60:8``, lapnav.sim.glitch) change the
flights.

Images: the SCARED pair of shared/data resized to each size when it is there, else a synthetic textured
slanted plane.  Usage: ``python bench/bench_depth.py [--repeats N] [--json OUT] [--backends sgbm,hsm]
[--sizes 640x512,1280x1024] [--set KEY=VALUE ...]`` (``--set``: a DepthConfig field of the tuned
configurations, e.g. ``--set debias_refresh=10``); ``python bench/bench_depth.py --flights --backends
sgbm,dis [--motions follow,random] [--flight-size 1280x1024] [--glitch blackout:60:8]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from overrides import add_set_option, parse_overrides  # noqa: E402  (bench/, the script's folder)

from lapnav.camera import StereoCamera  # noqa: E402
from lapnav.datasets.pairs import load_pair  # noqa: E402
from lapnav.errors import LapnavError  # noqa: E402
from lapnav.params import flat_dict  # noqa: E402
from lapnav.stereo.config import DepthConfig  # noqa: E402
from lapnav.stereo.depth import DepthEstimator  # noqa: E402
from lapnav.stereo.evaluation import plain_sgbm_config  # noqa: E402
from lapnav.stereo.sgbm import SgbmBackend, search_range  # noqa: E402

SIZES = ((640, 512), (1280, 1024))
BASELINE_M = 0.0043


def rig(width: int, height: int) -> StereoCamera:
    f = 0.81 * width
    return StereoCamera.rectified(width, height, f, f, width / 2, height / 2, BASELINE_M)


def images(width: int, height: int):
    try:
        p = load_pair("scared")
        return (
            cv2.resize(p.left, (width, height), interpolation=cv2.INTER_AREA),
            cv2.resize(p.right, (width, height), interpolation=cv2.INTER_AREA),
            "scared_d1k2 resized",
        )
    except LapnavError:
        rng = np.random.default_rng(0)
        tex = cv2.GaussianBlur(rng.integers(0, 255, (height, width * 2, 3), dtype=np.uint8), (3, 3), 0)
        cam = rig(width, height)
        d = cam.fx * cam.baseline / np.linspace(0.06, 0.09, width, dtype=np.float32)[None].repeat(height, 0)
        xs = np.arange(width, dtype=np.float32)[None] + 40
        left = tex[:, 40 : 40 + width]
        right = cv2.remap(
            tex,
            (xs + d).astype(np.float32)[:, :],
            np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width)).copy(),
            cv2.INTER_LINEAR,
        )
        return left, right, "synthetic slanted plane"


def make_methods(width: int, height: int, backends: list[str], overrides: dict | None = None):
    """[(label, fn() -> None)] for one image size; the first is the baseline. ``overrides``: DepthConfig fields
    set in the tuned configurations (``--set``)."""
    left, right, _src = images(width, height)
    cam = rig(width, height)
    plain = SgbmBackend(plain_sgbm_config())
    bare = plain.matcher(0, 128)
    methods = [
        ("plain OpenCV SGBM, 128 disp (baseline)", lambda: bare.compute(left, right)),
        ("plain SGBM via sgbm backend", lambda: plain.disparity(left, right, 0.0, 128.0)),
    ]
    for name in backends:
        cfg = dataclasses.replace(DepthConfig(**(overrides or {})), backend=name)
        try:
            est = DepthEstimator(cfg)
        except LapnavError as e:
            print(f"  {name}: unavailable ({e})", file=sys.stderr)
            continue
        methods.append((f"{name} (DepthEstimator)", lambda est=est: est.compute(left, right, cam)))
        if name == "sgbm":
            rng = est.disparity_range(cam)
            matched = est.backend.matched_disparity(left, right, *rng)
            methods.append(
                ("  its matching (pad, SGBM, checks)", lambda be=est.backend: be.matched_disparity(left, right, *rng))
            )
            methods.append(("  its post-processing (refine)", lambda be=est.backend: be.refine(matched)))
            ref = DepthEstimator(dataclasses.replace(cfg, sgbm_compiled=False))
            methods.append(("sgbm, NumPy post-processing", lambda est=ref: est.compute(left, right, cam)))
            if width > 640:
                small = DepthEstimator(dataclasses.replace(cfg, sgbm_max_width=640))
                methods.append(("sgbm, matched at 640 wide", lambda est=small: est.compute(left, right, cam)))
    return methods


def bench(repeats: int, backends: list[str], sizes=SIZES, overrides: dict | None = None) -> list[dict]:
    rows = []
    for w, h in sizes:
        methods = make_methods(w, h, backends, overrides)
        times = {label: [] for label, _ in methods}
        cpu = {label: [] for label, _ in methods}
        for _label, fn in methods:  # warm-up (matcher creation, lazy imports, torch init)
            fn()
        for _ in range(repeats):
            for label, fn in methods:
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                times[label].append((time.perf_counter() - t0) * 1e3)
                cpu[label].append((time.process_time() - c0) * 1e3)
        base = statistics.median(times[methods[0][0]])
        base_cpu = statistics.median(cpu[methods[0][0]])
        for label, _ in methods:
            ts = times[label]
            med = statistics.median(ts)
            med_cpu = statistics.median(cpu[label])
            rows.append(
                {
                    "size": f"{w}x{h}",
                    "method": label,
                    "ms_median": med,
                    "ms_min": min(ts),
                    "ratio_to_baseline": med / base,
                    "cpu_ms_median": med_cpu,  # CPU time of the process (all its threads) per call
                    "cpu_ratio_to_baseline": med_cpu / base_cpu,
                    "repeats": len(ts),
                }
            )
    return rows


def backend_specs(text: str) -> list[tuple[str, dict]]:
    """[(label, DepthConfig fields)] of ``--backends`` in --flights: ``NAME[:KEY=VALUE[:KEY=VALUE...]]`` items,
    each value converted to the type of the field's default (flat names); ValueError for a bad item."""
    defaults = flat_dict(DepthConfig())
    out = []
    for item in (t for t in text.split(",") if t):
        name, *pairs = item.split(":")
        kw: dict = {"backend": name}
        for pair in pairs:
            key, sep, value = pair.partition("=")
            if not sep or key not in defaults:
                raise ValueError(f"--backends: {pair!r} of {item!r} is not KEY=VALUE with KEY a DepthConfig field")
            kind = type(defaults[key])
            kw[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
        DepthConfig(**kw)  # refuses a bad value
        out.append((item, kw))
    return out


def _bare_plain(cam) -> tuple:
    """The bare OpenCV matcher of plain SGBM over ``cam``'s whole disparity range (what the flights' ratios are
    taken against) and its (minDisparity, numDisparities)."""
    est = DepthEstimator(plain_sgbm_config())
    lo, num = search_range(*est.disparity_range(cam), cam.width)
    return est.backend.matcher(lo, num)


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def flight_accuracy(
    scene_from: str,
    motion: str,
    frames: int = 150,
    every: int = 15,
    overrides: dict | None = None,
    backends: list[tuple[str, dict]] | None = None,
    size: tuple[int, int] = (640, 512),
    glitches: tuple = (),
    stream: int = 0,
) -> dict:
    """Depth accuracy on one simulated flight (every ``every``-th of ``frames`` frames, ``size``, 640x512 by
    default): plain SGBM's RMSE (mm) over its own answered pixels against the RMSE of what /stereo/depth carries
    (DepthEstimator's published depth, NaN below min_confidence), both over the ground-truth pixels, with their
    densities; and the median ms per frame of each on the same frames (the stream's figure: the search window
    follows the scene). ``overrides``: DepthConfig fields set in the tuned configurations (``--set``);
    ``backends``: more published depths (``backend_specs``: label, DepthConfig fields over ``overrides``), each
    timed (wall and CPU ms) on the same frames, interleaved with the bare OpenCV call of plain SGBM. ``stream``
    N > 0: the first N frames of the flight one after the other, every one scored (``every`` unused), without
    the whole-range row (a temporal backend needs consecutive frames; the flight's own speed)."""
    from lapnav.sim import SimConfig
    from lapnav.sim.sequence import iter_frames, prepare

    cfg = SimConfig(
        frames=frames, motion=motion, scene_from=scene_from, width=size[0], height=size[1], glitches=glitches
    )
    scene, cam, poses, _ = prepare(cfg)
    kw = overrides or {}
    est, plain = DepthEstimator(DepthConfig(**kw)), DepthEstimator(plain_sgbm_config())
    whole = None if stream else DepthEstimator(DepthConfig(**{**kw, "search_track": False}))
    extra = [(label, DepthEstimator(DepthConfig(**{**kw, **fields}))) for label, fields in (backends or [])]
    bare = _bare_plain(cam)
    g, p, t, u, ms, ms_whole, ms_plain = [], [], [], [], [], [], []
    cpu, cpu_plain, cpu_bare, ms_bare = [], [], [], []
    ex = {label: ([], [], []) for label, _ in extra}  # depths, ms, CPU ms
    # with glitches the frames are rendered by their index in the flight (where the glitches are); without, as
    # before (the every-th poses, numbered 0, 1, ...: the figures of docs/figures.md)
    if stream:
        rendered = iter_frames(cfg, scene, cam, poses, indices=range(min(stream, frames)))
    elif cfg.glitches:
        rendered = iter_frames(cfg, scene, cam, poses, indices=range(0, frames, every))
    else:
        rendered = iter_frames(cfg, scene, cam, poses[::every])
    for fr in rendered:
        ok = np.isfinite(fr.gt_depth)
        g.append(fr.gt_depth[ok])
        _, w_ms, c_ms = _timed(lambda fr=fr: bare.compute(fr.left, fr.right))
        ms_bare.append(w_ms)
        cpu_bare.append(c_ms)
        r, _, c_ms = _timed(lambda fr=fr: plain.compute(fr.left, fr.right, cam))
        p.append(r.depth[ok])
        ms_plain.append(r.ms)
        cpu_plain.append(c_ms)
        r, _, c_ms = _timed(lambda fr=fr: est.compute(fr.left, fr.right, cam))
        t.append(r.depth[ok])
        ms.append(r.ms)
        cpu.append(c_ms)
        if whole is not None:
            r = whole.compute(fr.left, fr.right, cam)
            u.append(r.depth[ok])
            ms_whole.append(r.ms)
        else:
            u.append(np.full(int(ok.sum()), np.nan, np.float32))
            ms_whole.append(float("nan"))
        for label, e in extra:
            r, _, c_ms = _timed(lambda fr=fr, e=e: e.compute(fr.left, fr.right, cam))
            ex[label][0].append(r.depth[ok])
            ex[label][1].append(r.ms)
            ex[label][2].append(c_ms)
    g, p, t, u = (np.concatenate(x).astype(np.float64) for x in (g, p, t, u))
    pv, tv, uv = np.isfinite(p), np.isfinite(t), np.isfinite(u)
    rmse = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2)) * 1e3) if a.size else float("nan")  # noqa: E731
    out = {
        "scene": Path(scene_from).name if scene_from else "procedural",
        "motion": motion,
        "size": f"{size[0]}x{size[1]}",
        "glitches": [str(x) for x in cfg.glitches],
        "frames": len(ms),
        "stream": int(stream),
        "plain_density": float(pv.mean()),
        "plain_rmse_mm": rmse(p[pv], g[pv]),
        "density": float(tv.mean()),
        "rmse_mm": rmse(t[tv], g[tv]),
        "whole_range_density": float(uv.mean()),
        "whole_range_rmse_mm": rmse(u[uv], g[uv]),
        "ms_median": float(np.median(ms)),
        "cpu_ms_median": float(np.median(cpu)),
        "cpu_ms_mean": float(np.mean(cpu)),
        "whole_range_ms_median": float(np.median(ms_whole)),
        "plain_ms_median": float(np.median(ms_plain)),
        "plain_cpu_ms_median": float(np.median(cpu_plain)),
        "bare_ms_median": float(np.median(ms_bare)),
        "bare_cpu_ms_median": float(np.median(cpu_bare)),
        "full_range_frames": est.window.full_frames if est.window else 0,
        "window_resets": est.window.resets if est.window else 0,
    }
    out["ratio"] = out["rmse_mm"] / out["plain_rmse_mm"]
    out["ms_ratio_to_plain"] = out["ms_median"] / out["plain_ms_median"]
    out["cpu_ratio_to_bare"] = out["cpu_ms_median"] / out["bare_cpu_ms_median"]
    out["backends"] = []
    for label, e in extra:
        d = np.concatenate(ex[label][0]).astype(np.float64)
        dv = np.isfinite(d)
        row = {
            "backend": label,
            "density": float(dv.mean()),
            "rmse_mm": rmse(d[dv], g[dv]),
            "ms_median": float(np.median(ex[label][1])),
            "cpu_ms_median": float(np.median(ex[label][2])),
            "cpu_ms_mean": float(np.mean(ex[label][2])),
            "cpu_ms_p90": float(np.percentile(ex[label][2], 90)),
            "cpu_ms_max": float(np.max(ex[label][2])),
            "full_search_frames": int(getattr(e.backend, "full_frames", len(ms))),
            "full_range_frames": e.window.full_frames if e.window else 0,
            "window_resets": e.window.resets if e.window else 0,
        }
        row["rmse_ratio_to_sgbm"] = row["rmse_mm"] / out["rmse_mm"]
        row["density_minus_sgbm"] = row["density"] - out["density"]
        row["cpu_ratio_to_bare"] = row["cpu_ms_median"] / out["bare_cpu_ms_median"]
        row["cpu_mean_ratio_to_bare"] = row["cpu_ms_mean"] / out["bare_cpu_ms_median"]
        row["cpu_ratio_to_sgbm"] = row["cpu_ms_median"] / out["cpu_ms_median"]
        row["ms_ratio_to_bare"] = row["ms_median"] / out["bare_ms_median"]
        out["backends"].append(row)
    return out


def flights(
    motions: list[str],
    frames: int,
    every: int,
    overrides: dict | None = None,
    backends: list[tuple[str, dict]] | None = None,
    size: tuple[int, int] = (640, 512),
    glitches: tuple = (),
    stream: int = 0,
    kinds: tuple = ("real", "procedural"),
) -> list[dict]:
    from lapnav.datasets.pairs import shared_data_dir

    scenes = [""] if "procedural" in kinds else []
    kf = shared_data_dir() / "scared_d1k2"
    if "real" not in kinds:
        pass
    elif kf.is_dir():
        scenes.insert(0, str(kf))
    else:
        print(f"  real-texture flights skipped: {kf} not found", file=sys.stderr)
    rows = []
    for sc in scenes:
        for m in motions:
            r = flight_accuracy(sc, m, frames, every, overrides, backends, size, glitches, stream)
            rows.append(r)
            print(
                f"{r['scene']:12s} {m:9s} plain SGBM {r['plain_rmse_mm']:.3f} mm (density {r['plain_density']:.3f}) "
                f"| /stereo/depth {r['rmse_mm']:.3f} mm (density {r['density']:.3f}) ratio {r['ratio']:.2f}, "
                f"{r['ms_median']:.0f} ms ({r['ms_ratio_to_plain']:.2f}x plain SGBM's {r['plain_ms_median']:.0f} ms) "
                f"| whole range every frame {r['whole_range_rmse_mm']:.3f} mm (density "
                f"{r['whole_range_density']:.3f}) {r['whole_range_ms_median']:.0f} ms | window: "
                f"{r['full_range_frames']}/{r['frames']} full, {r['window_resets']} resets",
                flush=True,
            )
            print(
                f"{'':22s} bare OpenCV SGBM {r['bare_ms_median']:.1f} ms, CPU {r['bare_cpu_ms_median']:.1f} ms | "
                f"sgbm CPU {r['cpu_ms_median']:.1f} ms ({r['cpu_ratio_to_bare']:.2f}x bare)",
                flush=True,
            )
            for b in r["backends"]:
                print(
                    f"{'':22s} {b['backend']:36s} {b['rmse_mm']:.3f} mm ({b['rmse_ratio_to_sgbm']:.2f}x sgbm) "
                    f"density {b['density']:.4f} ({b['density_minus_sgbm']:+.4f}) {b['ms_median']:.1f} ms, CPU "
                    f"{b['cpu_ms_median']:.1f} ms ({b['cpu_ratio_to_bare']:.2f}x bare, "
                    f"{b['cpu_ratio_to_sgbm']:.2f}x sgbm; "
                    f"mean {b['cpu_ms_mean']:.1f}, p90 {b['cpu_ms_p90']:.1f}, max {b['cpu_ms_max']:.1f}; "
                    f"{b['full_search_frames']} full searches) | window: "
                    f"{b['full_range_frames']}/{r['frames']} full, {b['window_resets']} resets",
                    flush=True,
                )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument(
        "--flights",
        action="store_true",
        help="accuracy instead of timing: plain SGBM vs the published depth on simulated flights "
        "(real texture from shared/data/scared_d1k2 when present, and procedural)",
    )
    ap.add_argument("--motions", default="zoom_in,zoom_out,follow,random")
    ap.add_argument("--flight-frames", type=int, default=150)
    ap.add_argument("--every", type=int, default=15, help="--flights: score every N-th frame (default 15)")
    ap.add_argument(
        "--backends",
        default=None,
        help="comma-separated backends to time (default sgbm,hsm); --flights: backends whose published depth is "
        "scored beside sgbm's, NAME[:KEY=VALUE...] each (e.g. sgbm,dis,dis:dis_vr_iterations=5; default none)",
    )
    ap.add_argument("--flight-size", default="640x512", help="--flights: WxH of the simulated frames")
    ap.add_argument("--scenes", default="real,procedural", help="--flights: real (texture), procedural or both")
    ap.add_argument(
        "--stream",
        type=int,
        default=0,
        metavar="N",
        help="--flights: the first N frames of each flight one after the other, all scored (for temporal backends; "
        "no whole-range row); 0 = every --every-th frame",
    )
    ap.add_argument(
        "--glitch", action="append", default=[], help="--flights: a lapnav.sim glitch, e.g. blackout:60:8; repeatable"
    )
    ap.add_argument(
        "--sizes",
        default=",".join(f"{w}x{h}" for w, h in SIZES),
        help="comma-separated WxH image sizes (default 640x512,1280x1024)",
    )
    add_set_option(ap, DepthConfig, "debias_refresh=10 (timing and --flights)")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args(argv)
    overrides = parse_overrides(ap, DepthConfig, args.set)
    try:
        sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    except ValueError:
        ap.error(f"--sizes: expected WxH[,WxH...], got {args.sizes!r}")
    if args.flights:
        try:
            specs = backend_specs(args.backends or "")
            fw, fh = (int(v) for v in args.flight_size.split("x"))
        except ValueError as e:
            ap.error(str(e) if "--backends" in str(e) else f"--flight-size: expected WxH, got {args.flight_size!r}")
        rows = flights(
            args.motions.split(","),
            args.flight_frames,
            args.every,
            overrides,
            specs,
            (fw, fh),
            tuple(args.glitch),
            args.stream,
            tuple(args.scenes.split(",")),
        )
        if args.json:
            Path(args.json).write_text(
                json.dumps({"flights": rows, "overrides": overrides, "backends": [b for b, _ in specs]}, indent=2)
            )
        return 0
    cv2.setNumThreads(cv2.getNumThreads())
    rows = bench(args.repeats, [b for b in (args.backends or "sgbm,hsm").split(",") if b], sizes, overrides)
    print(
        f"{'size':10s} {'method':40s} {'ms median':>10s} {'ms min':>8s} {'x baseline':>10s} {'CPU ms':>8s} "
        f"{'x baseline':>10s}"
    )
    for r in rows:
        print(
            f"{r['size']:10s} {r['method']:40s} {r['ms_median']:10.1f} {r['ms_min']:8.1f} "
            f"{r['ratio_to_baseline']:10.3f} {r['cpu_ms_median']:8.1f} {r['cpu_ratio_to_baseline']:10.3f}"
        )
    out = {"rows": rows, "cpu_threads": cv2.getNumThreads(), "images": images(64, 64)[2], "overrides": overrides}
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
