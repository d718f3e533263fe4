"""From what a run collected (in-process or live) to the report.json dict of CONTRACT §4.

Sections are null when their ground truth is absent. Alignment: the estimated trajectory (map frame) is aligned
to the ground truth (world) by SE(3); that T_world_map seeds the reconstruction ICP and maps localization
results into world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class QueryRecord:
    stamp: float
    T_map_cam: np.ndarray | None  # None = localization failed
    gt_T_world_cam: np.ndarray | None
    coarse_ms: float = 0.0
    fine_ms: float = 0.0
    elapsed_ms: float = 0.0
    message: str = ""
    retrieved_n: int = 0


@dataclass
class RunRecord:
    map_stamps: list[float] = field(default_factory=list)  # every map frame fed to the pipeline
    est: dict[float, np.ndarray] = field(default_factory=dict)  # stamp -> T_map_cam (tracked frames)
    gt: dict[float, np.ndarray] = field(default_factory=dict)  # stamp -> T_world_cam
    statuses: dict[float, str] = field(default_factory=dict)
    relocalized: set[float] = field(default_factory=set)  # stamps of the frames posed by relocalization
    depth_acc: object | None = None  # lapnav.metrics.depth.DepthAccumulator
    queries: list[QueryRecord] = field(default_factory=list)
    runtime: dict[str, list[float]] = field(default_factory=dict)  # stage -> ms samples
    surfel_counts: list[int] = field(default_factory=list)
    depth_density: list[float] = field(default_factory=list)  # per map frame: share of pixels with a depth
    confidence: list[float] = field(default_factory=list)  # per map frame: mean confidence where depth is given
    photo_ncc: list[float] = field(default_factory=list)  # per fused frame: texture correlation with the map
    photo_stamps: list[float] = field(default_factory=list)  # ... the stamps of those frames
    residual: list[float] = field(default_factory=list)  # per fused frame: m, ICP point-to-plane residual
    instruments: list[tuple[int, int, int]] = field(default_factory=list)  # per frame: (tp, fp, fn) mask pixels
    # map segments (lapnav.fusion.segments): ``est`` holds the poses in segment 0's frame (``map``) only, the poses
    # of the other (unmerged) segments are in ``est_segments`` {segment: {stamp: T_seg_cam}} (end_segments)
    segment_of: dict[float, int] = field(default_factory=dict)  # stamp -> segment the pose was given in
    unverified: set[float] = field(default_factory=set)  # stamps posed in a segment whose start was not verified
    held: set[float] = field(default_factory=set)  # stamps whose reported pose was a still camera's held pose
    texture_peak: set[float] = field(default_factory=set)  # stamps whose texture passed only by its peak test
    est_segments: dict[int, dict[float, np.ndarray]] = field(default_factory=dict)
    segments_started: int = 0
    segments_merged: int = 0

    def add_segment(self, stamp: float, track) -> None:
        """The segment of a tracked frame's pose (a lapnav.fusion.TrackResult), whether it counts as tracked, and
        what else its pose says about itself (held, passed the texture check by its peak test)."""
        self.segment_of[float(stamp)] = int(getattr(track, "segment", 0))
        if not getattr(track, "segment_verified", True):
            self.unverified.add(float(stamp))
        if getattr(track, "held", False):
            self.held.add(float(stamp))
        if np.isfinite(getattr(getattr(track, "metrics", None), "texture_peak", float("nan"))):
            self.texture_peak.add(float(stamp))

    def end_segments(self, fusion) -> None:
        """After the last frame: every pose recorded in a segment that was merged is mapped into the segment it
        ended in (the fusion's ``segment_links``); those of segments other than 0 leave ``est`` for
        ``est_segments``, so that the trajectory, its files and plots, and the alignment use segment 0 only."""
        links = dict(getattr(fusion, "segment_links", {}))
        self.segments_started = int(getattr(fusion, "segments_started", 0))
        self.segments_merged = int(getattr(fusion, "segments_merged", 0))
        for s, k in list(self.segment_of.items()):
            if k == 0 or s not in self.est:
                continue
            T = np.eye(4)
            while k in links:
                k, T_jk = links[k]
                T = np.asarray(T_jk, float) @ T
            self.segment_of[s] = k
            self.est[s] = T @ self.est[s]
            if k != 0:
                self.est_segments.setdefault(k, {})[s] = self.est.pop(s)

    def add_instruments(self, mask, gt_mask) -> None:
        """A frame's instrument mask as used (None: none) against the bag's exact one (report.json instruments)."""
        if gt_mask is None:
            return
        g = np.asarray(gt_mask, bool)
        m = np.zeros_like(g) if mask is None else np.asarray(mask, bool)
        if m.shape != g.shape:
            return
        self.instruments.append((int((m & g).sum()), int((m & ~g).sum()), int((~m & g).sum())))

    def add_quality(self, depth=None, confidence=None, photo_ncc=None, residual=None, stamp=None) -> None:
        """What a frame says about the run's quality without ground truth (quality_section)."""
        if depth is not None:
            d = np.asarray(depth, np.float32)
            ok = np.isfinite(d) & (d > 0)
            self.depth_density.append(float(ok.mean()) if d.size else 0.0)
            if confidence is not None and ok.any():
                c = np.asarray(confidence, np.float32)
                if c.shape == d.shape:
                    self.confidence.append(float(np.nanmean(c[ok])))
        if photo_ncc is not None and np.isfinite(photo_ncc):
            self.photo_ncc.append(float(photo_ncc))
            self.photo_stamps.append(float("nan") if stamp is None else float(stamp))
        if residual is not None and np.isfinite(residual) and residual > 0:
            self.residual.append(float(residual))

    def add_ms(self, stage: str, ms: float) -> None:
        self.runtime.setdefault(stage, []).append(float(ms))

    def add_depth(self, pred, gt) -> None:
        if gt is None or pred is None:
            return
        if self.depth_acc is None:
            from .metrics.depth import DepthAccumulator

            self.depth_acc = DepthAccumulator()
        self.depth_acc.add(pred, gt)


RUNTIME_KEYS = ("rectify", "depth", "fusion", "localize_coarse", "localize_fine", "localize", "frame_total")


def build_report(
    rec: RunRecord, surfel_points: np.ndarray | None, gt_points: np.ndarray | None, config: dict
) -> tuple[dict, np.ndarray | None]:
    """(report dict, T_world_map or None)."""
    from .metrics.localization import localization_errors
    from .metrics.reconstruction import reconstruction_errors
    from .metrics.trajectory import trajectory_errors

    report: dict = {"depth": None, "trajectory": None, "reconstruction": None, "localization": None}
    if rec.depth_acc is not None:
        report["depth"] = rec.depth_acc.result()

    T_world_map = None
    both = [s for s in rec.map_stamps if s in rec.est and s in rec.gt]
    if len(both) >= 3 and rec.gt:
        est = np.array([rec.est[s] for s in both])
        gt = np.array([rec.gt[s] for s in both])
        # the SE(3) alignment uses positions and orientations (camera axes at 1 cm): a short or nearly straight
        # flight leaves the rotation about its axis ill-determined by positions alone, and this alignment
        # also maps the reconstruction and the localization queries into world
        traj = trajectory_errors(est, gt, degenerate_ratio=1.01)
        T_world_map = np.asarray(traj.pop("T_world_map"), float)
        traj["frames"] = len(rec.map_stamps)
        traj["tracked_frames"] = len([s for s in rec.map_stamps if s in rec.est])
        if rec.est_segments:  # map segments: the figures above are segment 0's (frame map); each other one alone
            traj["segment"] = 0
            traj["segments"] = segment_trajectories(rec)
        report["trajectory"] = traj
    elif rec.gt and rec.map_stamps:
        report["trajectory"] = {
            "ate_mm": None,
            "rte_mm": None,
            "rre_deg": None,
            "frames": len(rec.map_stamps),
            "tracked_frames": len(rec.est),
            "length_mm": None,
        }
        if rec.est and rec.gt:
            s0 = next((s for s in rec.map_stamps if s in rec.est and s in rec.gt), None)
            if s0 is not None:
                T_world_map = rec.gt[s0] @ np.linalg.inv(rec.est[s0])

    if gt_points is not None and surfel_points is not None and len(surfel_points) and T_world_map is not None:
        rr = reconstruction_errors(surfel_points, gt_points, T_world_map)
        rr.pop("T_world_map_refined", None)
        report["reconstruction"] = rr

    if rec.queries and T_world_map is not None and all(q.gt_T_world_cam is not None for q in rec.queries):
        loc = localization_errors(
            [q.T_map_cam for q in rec.queries], np.array([q.gt_T_world_cam for q in rec.queries]), T_world_map
        )
        loc["retrieved_n"] = max((q.retrieved_n for q in rec.queries), default=0)
        report["localization"] = loc

    runtime = {k: (float(np.mean(v)) if v else None) for k, v in rec.runtime.items()}
    report["runtime_ms"] = {k: runtime.get(k) for k in RUNTIME_KEYS} | {
        k: v for k, v in runtime.items() if k not in RUNTIME_KEYS
    }
    report["quality"] = quality_section(rec)
    if rec.instruments:
        report["instruments"] = instruments_section(rec)
    report["config"] = config
    return report, T_world_map


def segment_trajectories(rec: RunRecord) -> list[dict]:
    """ATE of every unmerged segment other than 0, each aligned to the ground truth on its own (its poses are in
    its own frame): [{"segment", "tracked_frames", "ate_mm", "rte_mm", "rre_deg"}] (None figures below 3 poses)."""
    from .metrics.trajectory import trajectory_errors

    out = []
    for k in sorted(rec.est_segments):
        both = [s for s in rec.map_stamps if s in rec.est_segments[k] and s in rec.gt]
        row = {"segment": int(k), "tracked_frames": len(rec.est_segments[k]), "ate_mm": None, "rte_mm": None}
        row["rre_deg"] = None
        if len(both) >= 3:
            est = np.array([rec.est_segments[k][s] for s in both])
            gt = np.array([rec.gt[s] for s in both])
            e = trajectory_errors(est, gt, degenerate_ratio=1.01)
            row.update(ate_mm=e["ate_mm"], rte_mm=e["rte_mm"], rre_deg=e["rre_deg"])
        out.append(row)
    return out


def _reason_kind(status: str) -> str:
    """A frame's status without its figures and details: one key per kind of reason."""
    import re

    s = re.sub(r"\s*\(.*\)", "", status)  # details in parentheses
    s = re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "N", s)
    return s.split(";")[0].strip() or "unknown"


def instruments_section(rec: RunRecord) -> dict:
    """report.json's ``instruments`` (CONTRACT 5, when the bag has ground-truth masks): the mask the run used
    against the exact one. ``iou_mean`` / ``iou_p10`` over the frames with an instrument in view; ``precision`` and
    ``recall`` over all mask pixels; ``false_positive_frames``: frames without an instrument where pixels were
    masked."""
    a = np.array(rec.instruments, np.float64).reshape(-1, 3)
    tp, fp, fn = a[:, 0], a[:, 1], a[:, 2]
    seen = (tp + fn) > 0
    iou = tp[seen] / np.maximum(tp[seen] + fp[seen] + fn[seen], 1)
    return {
        "frames": int(len(a)),
        "iou_mean": float(iou.mean()) if iou.size else None,
        "iou_p10": float(np.percentile(iou, 10)) if iou.size else None,
        "precision": float(tp.sum() / max(tp.sum() + fp.sum(), 1)),
        "recall": float(tp.sum() / max(tp.sum() + fn.sum(), 1)),
        "false_positive_frames": int(((~seen) & (fp > 0)).sum()),
    }


def quality_section(rec: RunRecord) -> dict:
    """report.json's ``quality`` (CONTRACT §5, present with or without ground truth): how much of the run was
    tracked and why not, and what the depth and the fused frames say about themselves. ``tracked_share``: mapping
    frames posed in the map; ``lost_by_reason``: the untracked ones by kind of reason; ``relocalizations``: frames
    posed by relocalization; ``segments``: map segments the run's poses are in at the end (lapnav.fusion.segments:
    1 without a lasting loss), ``segments_started`` / ``segments_merged``: new segments started after a lasting
    loss and merged into an older one; ``unverified_frames``: mapping frames posed in a segment whose start was not
    verified yet (not counted as tracked); ``held_frames``: mapping frames whose reported pose is a still camera's
    held pose (lapnav.fusion.stillness: within hold_radius of the estimate); ``texture_peak_frames``: mapping
    frames posed whose texture correlation with the map was below its limit and passed by the peak test (without
    specular highlights, peaking at the pose: lapnav.fusion.model_check.texture_peak), the least certain poses;
    ``photometric_residual_mean``: 1 - the high-passed texture correlation (NCC) of the fused frames with the map
    at their pose (0 = the map's texture exactly); ``geometric_residual_mm_mean``: their ICP point-to-plane
    residual."""
    n = len(rec.map_stamps)
    posed = {s for s in rec.map_stamps if s in rec.est or any(s in e for e in rec.est_segments.values())}
    tracked = [s for s in rec.map_stamps if s in posed and s not in rec.unverified]
    lost: dict[str, int] = {}
    for s in rec.map_stamps:
        if s not in posed:
            k = _reason_kind(rec.statuses.get(s, "not tracked (no status)"))
            lost[k] = lost.get(k, 0) + 1
    reloc = sum(1 for s in rec.map_stamps if s in posed and s in rec.relocalized)
    segments = {rec.segment_of.get(s, 0) for s in posed}

    def mean(x):
        return float(np.mean(x)) if x else None

    return {
        "frames": n + len(rec.queries),
        "mapping_frames": n,
        "tracked_share": len(tracked) / n if n else None,
        "lost_by_reason": dict(sorted(lost.items(), key=lambda kv: -kv[1])),
        "relocalizations": int(reloc),
        "segments": len(segments),
        "segments_started": int(rec.segments_started),
        "segments_merged": int(rec.segments_merged),
        "unverified_frames": sum(1 for s in rec.map_stamps if s in posed and s in rec.unverified),
        "held_frames": sum(1 for s in rec.map_stamps if s in posed and s in rec.held),
        "texture_peak_frames": sum(1 for s in rec.map_stamps if s in posed and s in rec.texture_peak),
        "depth_density_mean": mean(rec.depth_density),
        "confidence_mean": mean(rec.confidence),
        "photometric_residual_mean": None if not rec.photo_ncc else float(1.0 - np.mean(rec.photo_ncc)),
        "geometric_residual_mm_mean": None if not rec.residual else float(np.mean(rec.residual) * 1e3),
    }
