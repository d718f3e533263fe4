"""The run report: report.json (keys fixed by CONTRACT.md §4), report.md (tables laid out like the paper's) and
trajectory plots.

``report`` is a dict with every top-level key of ``REPORT_KEYS``; each of the sections depth, trajectory,
reconstruction, localization is either None (its ground truth is absent) or a dict holding at least that
section's keys; runtime_ms is a dict (a stage that did not run is None); config is a dict. Extra keys are kept.
NumPy scalars/arrays become plain JSON; NaN and infinities become null (strict JSON).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from .fileperm import as_created

REPORT_KEYS: dict[str, tuple[str, ...] | None] = {
    "depth": ("abs_rel", "sq_rel", "rmse_mm", "rmse_log", "delta1", "delta2", "delta3", "density", "frames"),
    "trajectory": ("ate_mm", "rte_mm", "rre_deg", "frames", "tracked_frames", "length_mm"),
    "reconstruction": ("rmse_mm", "points", "gt_points", "median_mm", "outlier_ratio_2mm"),
    "localization": (
        "queries",
        "success_rate",
        "trans_err_mm_mean",
        "rot_err_deg_mean",
        "recall_2mm_1.5deg",
        "retrieved_n",
    ),
    "runtime_ms": ("rectify", "depth", "fusion", "localize_coarse", "localize_fine", "localize", "frame_total"),
    "config": None,  # free-form: the parameters used
}
GT_SECTIONS = ("depth", "trajectory", "reconstruction", "localization")
# optional sections: present only for some runs, validated when present
OPTIONAL_KEYS: dict[str, tuple[str, ...]] = {
    "live": (
        "frames_in",
        "depth_out",
        "poses_out",
        "pose_fps",
        "latency_pose_p50_ms",
        "latency_pose_p90_ms",
        "latency_pose_max_ms",
        "latency_depth_p50_ms",
        "drops",
        "ate_mm",
    ),  # run-bag --live --realtime
    "quality": (
        "frames",
        "mapping_frames",
        "tracked_share",
        "lost_by_reason",
        "relocalizations",
        "segments",
        "depth_density_mean",
        "confidence_mean",
        "photometric_residual_mean",
    ),  # every run-bag (CONTRACT §5), with or without ground truth
}
NA = "n/a (no ground truth)"


class ReportError(ValueError):
    """A report dict does not follow CONTRACT.md §4."""


def validate_report(report: dict) -> None:
    """Raises ReportError naming the first missing key or malformed section."""
    if not isinstance(report, dict):
        raise ReportError(f"report must be a dict, got {type(report).__name__}")
    for sec, keys in REPORT_KEYS.items():
        if sec not in report:
            raise ReportError(f"report is missing section {sec!r}")
        val = report[sec]
        if val is None and sec in GT_SECTIONS:
            continue
        if not isinstance(val, dict):
            kind = "a dict or null" if sec in GT_SECTIONS else "a dict"
            raise ReportError(f"report section {sec!r} must be {kind}, got {type(val).__name__}")
        missing = [k for k in (keys or ()) if k not in val]
        if missing:
            raise ReportError(f"report section {sec!r} is missing key(s) {', '.join(map(repr, missing))}")
    for sec, keys in OPTIONAL_KEYS.items():
        if sec in report:
            if not isinstance(report[sec], dict):
                raise ReportError(f"report section {sec!r} must be a dict, got {type(report[sec]).__name__}")
            missing = [k for k in keys if k not in report[sec]]
            if missing:
                raise ReportError(f"report section {sec!r} is missing key(s) {', '.join(map(repr, missing))}")


def to_jsonable(x):
    """Plain-JSON copy of ``x``: numpy -> Python, tuples -> lists, NaN/inf -> None, Paths -> str."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return x


def runtime_summary(samples: dict[str, list[float]]) -> dict:
    """runtime_ms section from per-stage samples in milliseconds: the mean of each stage (None when a stage
    has no sample), plus ``<stage>_p95`` and ``<stage>_n`` for the stages that ran."""
    out: dict = {}
    for stage in REPORT_KEYS["runtime_ms"]:
        v = np.asarray(samples.get(stage, ()), dtype=np.float64)
        out[stage] = float(v.mean()) if v.size else None
    for stage, vals in samples.items():
        v = np.asarray(vals, dtype=np.float64)
        if v.size:
            if stage not in out:
                out[stage] = float(v.mean())
            out[f"{stage}_p95"] = float(np.percentile(v, 95))
            out[f"{stage}_n"] = int(v.size)
    return out


def make_report(
    depth=None, trajectory=None, reconstruction=None, localization=None, runtime_ms=None, config=None, **extra
) -> dict:
    """A report dict with every contract section: missing ground-truth sections are None, runtime_ms gets
    None for each stage not given, config defaults to {}. Extra top-level keys are kept."""
    rt = {k: None for k in REPORT_KEYS["runtime_ms"]}
    rt.update(runtime_ms or {})
    return {
        "depth": depth,
        "trajectory": trajectory,
        "reconstruction": reconstruction,
        "localization": localization,
        "runtime_ms": rt,
        "config": dict(config or {}),
        **extra,
    }


def _atomic_write(path: Path, data: bytes) -> None:
    from .durable import write_bytes  # the project's one durable-write discipline

    write_bytes(path, data)


def read_report(out_dir) -> dict:
    """report.json of ``out_dir`` (validated)."""
    with open(Path(out_dir) / "report.json", encoding="utf-8") as f:
        rep = json.load(f)
    validate_report(rep)
    return rep


# ---------------------------------------------------------------- markdown
def _fmt(v, digits: int = 3, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int) and scale == 1.0:
        return str(v)
    if isinstance(v, (int, float)):
        return f"{v * scale:.{digits}f}"
    return str(v)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _section(title: str, sec: dict | None, header: list[str], cells) -> list[str]:
    out = [f"## {title}", ""]
    out += [NA] if sec is None else _table(header, [cells(sec)])
    return out + [""]


def render_markdown(report: dict, title: str = "lapnav report", images: list[str] | None = None) -> str:
    """report.md text: one paper-style table per section."""
    r = to_jsonable(report)
    md = [f"# {title}", ""]
    md += _depth_md(r["depth"])
    md += _trajectory_md(r["trajectory"])
    md += _alignment_note(r["trajectory"])
    md += _reconstruction_md(r["reconstruction"])
    md += _localization_md(r["localization"])
    lv = r.get("live")
    if isinstance(lv, dict):
        md += _live_md(lv)
    q = r.get("quality")
    if isinstance(q, dict):
        md += _quality_md(q)
    md += _runtime_md(r["runtime_ms"])
    if images:
        md += ["## Plots", ""] + [f"![{Path(p).stem}]({p})" for p in images] + [""]
    md += ["## Configuration", "", "```json", json.dumps(r["config"], indent=2, sort_keys=True), "```", ""]
    return "\n".join(md)


def _depth_md(sec: dict | None) -> list[str]:
    """The depth section of report.md (Table III metrics)."""
    return _section(
        "Depth (Table III metrics)",
        sec,
        ["Abs Rel", "Sq Rel", "RMSE (mm)", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³", "Density", "Frames"],
        lambda s: [
            _fmt(s["abs_rel"]),
            _fmt(s["sq_rel"]),
            _fmt(s["rmse_mm"]),
            _fmt(s["rmse_log"]),
            _fmt(s["delta1"]),
            _fmt(s["delta2"]),
            _fmt(s["delta3"]),
            _fmt(s["density"]),
            _fmt(s["frames"]),
        ],
    )


def _trajectory_md(sec: dict | None) -> list[str]:
    """The trajectory section of report.md (without the alignment note: ``_alignment_note``); with map segments
    the figures are segment 0's, each other (unmerged) segment's ATE in a table of its own (aligned alone)."""
    md = _section(
        "Trajectory (pose in reconstruction)",
        sec,
        ["Number of Frames", "Tracked", "Trajectory Length (mm)", "ATE (mm)", "RTE (mm)", "RRE (deg)"],
        lambda s: [
            _fmt(s["frames"]),
            _fmt(s["tracked_frames"]),
            _fmt(s["length_mm"]),
            _fmt(s["ate_mm"]),
            _fmt(s["rte_mm"]),
            _fmt(s["rre_deg"]),
        ],
    )
    segs = sec.get("segments") if isinstance(sec, dict) else None
    if segs:
        md += [
            "The figures above are map segment 0's (frame `map`, with the segments merged into it). Segments not "
            "merged are in frames of their own: each is aligned to the ground truth alone.",
            "",
        ]
        md += _table(
            ["Segment (frame)", "Tracked", "ATE (mm)", "RTE (mm)", "RRE (deg)"],
            [
                [f"{g['segment']} (map_{g['segment']})", _fmt(g["tracked_frames"]), _fmt(g["ate_mm"]),
                 _fmt(g["rte_mm"]), _fmt(g["rre_deg"])]
                for g in segs
            ],
        ) + [""]  # fmt: skip
    return md


def _reconstruction_md(sec: dict | None) -> list[str]:
    """The reconstruction section of report.md (point counts in millions)."""
    return _section(
        "Reconstruction (3D structure)",
        sec,
        ["SL-Points (10⁶)", "SR-Points (10⁶)", "RMSE (mm)", "Median (mm)", "RMSE to surface (mm)", "Points > 2 mm off"],
        lambda s: [
            _fmt(s["gt_points"], 2, 1e-6),
            _fmt(s["points"], 2, 1e-6),
            _fmt(s["rmse_mm"]),
            _fmt(s.get("median_mm")),
            _fmt(s.get("surface_rmse_mm")),
            _fmt(s.get("outlier_ratio_2mm")),
        ],
    )


def _localization_md(sec: dict | None) -> list[str]:
    """The localization section of report.md."""
    return _section(
        "Localization",
        sec,
        ["Queries", "Success", "Trans err (mm)", "Rot err (°)", "Recall@(2.0 mm, 1.5°)", "Retrieved N"],
        lambda s: [
            _fmt(s["queries"]),
            _fmt(s["success_rate"]),
            _fmt(s["trans_err_mm_mean"]),
            _fmt(s["rot_err_deg_mean"]),
            _fmt(s["recall_2mm_1.5deg"]),
            _fmt(s["retrieved_n"]),
        ],
    )


def _live_md(lv: dict) -> list[str]:
    """The live section of report.md (run-bag --live --realtime): feed counts and latencies, then the drops per
    node when there were any."""
    md = ["## Live (real-time feed at the camera's rate; wall-clock latencies from a probe subscriber)", ""]
    md += _table(
        [
            "Frames in",
            "Depth out",
            "Poses out",
            "Poses/s",
            "Image→pose p50 / p90 / max (ms)",
            "Image→depth p50 (ms)",
            "ATE live (mm)",
        ],
        [
            [
                _fmt(lv.get("frames_in")),
                _fmt(lv.get("depth_out")),
                _fmt(lv.get("poses_out")),
                _fmt(lv.get("pose_fps"), 1),
                " / ".join(
                    _fmt(lv.get(k), 0) for k in ("latency_pose_p50_ms", "latency_pose_p90_ms", "latency_pose_max_ms")
                ),
                _fmt(lv.get("latency_depth_p50_ms"), 0),
                _fmt(lv.get("ate_mm")),
            ]
        ],
    ) + [""]
    drops = lv.get("drops") or {}
    if drops:
        md += _table(
            ["Node", "Stale (newer input came first)", "Unmatched", "Invalid"],
            [[n, _fmt(d.get("stale")), _fmt(d.get("unmatched")), _fmt(d.get("invalid"))] for n, d in drops.items()],
        ) + [""]
    return md


def _quality_md(q: dict) -> list[str]:
    """The quality section of report.md (without ground truth): a one-row table, then the frames not tracked
    by reason when there were any."""
    md = ["## Quality (without ground truth)", ""]
    cols = (  # (header, key) of the one-row table
        ("Mapping frames", "mapping_frames"),
        ("Tracked share", "tracked_share"),
        ("Relocalizations", "relocalizations"),
        ("Depth density", "depth_density_mean"),
        ("Confidence", "confidence_mean"),
        ("Photometric residual (1 - NCC)", "photometric_residual_mean"),
        ("ICP residual (mm)", "geometric_residual_mm_mean"),
    )
    md += _table([h for h, _ in cols], [[_fmt(q.get(k)) for _, k in cols]]) + [""]
    started = q.get("segments_started") or 0
    if started:
        md += [
            f"Map segments: {started} started after a lasting loss (relocalization failing), "
            f"{_fmt(q.get('segments_merged') or 0)} merged into an older one, {_fmt(q.get('segments'))} at the end "
            f"(map, map_1, ...). The tracked share counts a frame only when it is posed in a segment whose start was "
            f"verified ({_fmt(q.get('unverified_frames') or 0)} posed frames were not).",
            "",
        ]
    held = q.get("held_frames") or 0
    if held:
        md += [
            f"A still camera: {_fmt(held)} mapping frames report the held pose of a camera that did not move "
            "(within hold_radius of the tracker's estimate; docs/architecture.md, the pose hold).",
            "",
        ]
    peak = q.get("texture_peak_frames") or 0
    if peak:
        md += [
            f"Texture: {_fmt(peak)} mapping frames correlated with the map below the texture check's limit and were "
            "tracked because, without specular highlights, the correlation peaks at their pose (wet tissue's "
            "glitter; docs/architecture.md, the texture check).",
            "",
        ]
    lost = q.get("lost_by_reason") or {}
    if lost:
        md += _table(["Frames not tracked", "Why"], [[_fmt(n), w] for w, n in lost.items()]) + [""]
    return md


def _runtime_md(rt: dict) -> list[str]:
    """The runtime section of report.md: the mean of each contract stage."""
    md = ["## Runtime (ms per call, mean)", ""]
    return md + _table(["Stage", "ms"], [[k, _fmt(rt.get(k), 2)] for k in REPORT_KEYS["runtime_ms"]]) + [""]


def _alignment_note(tr) -> list[str]:
    """How the ATE was aligned (evo_ape reproduces it from the two TUM files without --align)."""
    if not isinstance(tr, dict) or tr.get("alignment") is None:
        return []
    how = {
        "positions": "the estimated camera positions",
        "poses": "the estimated camera positions and "
        "orientations (points 1 cm along each camera axis take part in the fit)",
    }
    what = how.get(tr["alignment"], tr["alignment"])
    return [
        f"ATE after a rigid SE(3) alignment (Umeyama least squares, no scale) of {what} "
        "to the ground truth; `trajectory_gt_tum.txt` is the ground truth mapped into `map` with that alignment, "
        "so `evo_ape tum trajectory_gt_tum.txt trajectory_tum.txt` (without --align) gives the same ATE.",
        "",
    ]


def write_report(out_dir, report: dict, title: str = "lapnav report", images: list[str] | None = None) -> Path:
    """Validates ``report`` and writes OUT_DIR/report.json and OUT_DIR/report.md atomically; returns the path
    of report.json. ``images``: paths (relative to OUT_DIR) of plots to show in report.md."""
    validate_report(report)
    out = Path(out_dir)
    clean = to_jsonable(report)
    _atomic_write(out / "report.json", (json.dumps(clean, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    _atomic_write(out / "report.md", render_markdown(clean, title, images).encode("utf-8"))
    return out / "report.json"


# ---------------------------------------------------------------- plots
def plot_trajectory(
    path_png, est_positions, gt_positions, title: str = "trajectory", query_est=None, query_gt=None, query_ok=None
) -> None:
    """Top view (x-y) and side view (x-z) of the estimated (already aligned into ``world``) and true camera
    positions ((N,3), metres; NaN rows = lost; ``gt_positions`` None = no ground truth), drawn in mm.
    Optional query positions: estimates (M,3) with NaN for failures, truths (M,3), and success flags (M,)
    (default: finite estimate). Written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    est = np.asarray(est_positions, dtype=np.float64).reshape(-1, 3) * 1e3
    gt = np.zeros((0, 3)) if gt_positions is None else np.asarray(gt_positions, dtype=np.float64).reshape(-1, 3) * 1e3
    qe = None if query_est is None else np.asarray(query_est, dtype=np.float64).reshape(-1, 3) * 1e3
    qg = None if query_gt is None else np.asarray(query_gt, dtype=np.float64).reshape(-1, 3) * 1e3
    fig = Figure(figsize=(11, 5), dpi=100)
    FigureCanvasAgg(fig)
    for ax, (a, b), name in zip(fig.subplots(1, 2), ((0, 1), (0, 2)), ("top view (x-y)", "side view (x-z)")):
        if len(gt):
            ax.plot(gt[:, a], gt[:, b], "-", color="tab:red", lw=1.5, label="ground truth")
        ax.plot(est[:, a], est[:, b], "-", color="tab:blue", lw=1.2, label="estimate")
        start = gt if len(gt) else est
        if len(start):
            ax.plot(start[:1, a], start[:1, b], "ko", ms=5, label="start")
        if qg is not None:
            ax.plot(qg[:, a], qg[:, b], "x", color="tab:red", ms=6, label="query truth")
        if qe is not None:
            ok = np.all(np.isfinite(qe), axis=1) if query_ok is None else np.asarray(query_ok, dtype=bool)
            ax.plot(qe[ok, a], qe[ok, b], "+", color="tab:green", ms=7, label="query localized")
            if qg is not None and (~ok).any():
                ax.plot(qg[~ok, a], qg[~ok, b], "s", mfc="none", color="tab:orange", ms=7, label="query failed")
        ax.set_xlabel(f"{'xyz'[a]} (mm)")
        ax.set_ylabel(f"{'xyz'[b]} (mm)")
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    fig.axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save_png(fig, path_png)


def _save_png(fig, path_png) -> None:
    """``fig`` written to ``path_png`` atomically (a temporary file beside it, renamed into place)."""
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        as_created(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def plot_timeline(
    path_png, stamps, statuses: list[str], tracked, photo_residual=None, residual_stamps=None, relocalized=None
) -> None:
    """The run over time without ground truth: a strip per mapping frame (tracked, relocalized, or the kind of
    reason it was not: each its colour, named in the legend; ``relocalized``: per frame, posed by relocalization)
    and, below, the fused frames' photometric residual
    (1 - NCC with the map) at their stamps (``residual_stamps``). Written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .evaluation import _reason_kind

    t = np.asarray(stamps, float)
    t = t - t[0] if len(t) else t
    kinds = [
        ("relocalized" if rl else "tracked") if ok else _reason_kind(s)
        for s, ok, rl in zip(statuses, tracked, relocalized or [False] * len(statuses), strict=True)
    ]
    names = list(dict.fromkeys(kinds))
    colors = {"tracked": "tab:green", "relocalized": "tab:blue"}
    palette = iter(["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive"])
    fig = Figure(figsize=(11, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(1, 2))
    for name in names:
        sel = [i for i, k in enumerate(kinds) if k == name]
        c = colors.get(name) or next(palette, "black")
        ax.scatter(t[sel], np.zeros(len(sel)), marker="|", s=400, color=c, label=f"{name} ({len(sel)})")
    ax.set_yticks([])
    ax.set_title("tracking state per mapping frame")
    ax.legend(loc="upper left", fontsize=7, bbox_to_anchor=(1.0, 1.0))
    if photo_residual is not None and len(photo_residual) and residual_stamps is not None:
        pr = np.asarray(photo_residual, float)
        ts = np.asarray(residual_stamps, float) - float(np.asarray(stamps, float)[0])
        ax2.plot(ts, pr, ".", ms=4)
    ax2.set_ylabel("photometric residual\n(1 - NCC with the map)")
    ax2.set_xlabel("s from the first mapping frame")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    _save_png(fig, path_png)
