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
    depth_acc: object | None = None  # lapnav.metrics.depth.DepthAccumulator
    queries: list[QueryRecord] = field(default_factory=list)
    runtime: dict[str, list[float]] = field(default_factory=dict)  # stage -> ms samples
    surfel_counts: list[int] = field(default_factory=list)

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
    report["config"] = config
    return report, T_world_map
