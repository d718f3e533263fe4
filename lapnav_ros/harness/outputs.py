"""Everything ``run-bag`` writes into OUT_DIR, the same for in-process and live runs:
report.json, report.md, outputs.mcap, map/ (+ T_world_map in its manifest), trajectory_tum.txt,
trajectory.png and run.rrd."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import msg_adapters as ma
from lapnav.evaluation import RunRecord, build_report
from lapnav.geometry import T_to_pose, transform_points
from lapnav.mapdir import read_map, set_world_alignment

from ..bags import McapFileWriter


def write_tum(path: Path, est: dict[float, np.ndarray]) -> None:
    lines = ["# timestamp tx ty tz qx qy qz qw  (left optical frame in map, metres)"]
    for s in sorted(est):
        p, q = T_to_pose(est[s])
        lines.append(f"{s:.9f} " + " ".join(f"{v:.9f}" for v in (*p, *q)))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def finish_run(out: Path, rec: RunRecord, map_dir: Path | None, gt_points, config: dict, recorder=None,
               log=print, live: dict | None = None) -> dict:
    """Evaluate, write the report/trajectory/plots, record T_world_map in the map. Returns the report.
    ``live``: the real-time run's section (its ``ate_mm`` is the ATE of the poses the graph published)."""
    surfels = None
    if map_dir is not None and (map_dir / "manifest.json").is_file():
        m = read_map(map_dir, load_images=False)
        surfels = m.positions.astype(np.float64)
        if recorder is not None:
            recorder.log_map(m.positions, m.colors, m.normals)
    report, T_world_map = build_report(rec, surfels, gt_points, config)
    if live is not None:
        live["ate_mm"] = (report.get("trajectory") or {}).get("ate_mm")
        report["live"] = live
    if map_dir is not None and T_world_map is not None and (map_dir / "manifest.json").is_file():
        set_world_alignment(map_dir, T_world_map)
    from lapnav.report import plot_trajectory, write_report
    write_report(out, report)
    write_tum(out / "trajectory_tum.txt", rec.est)
    stamps = [s for s in rec.map_stamps if s in rec.est and s in rec.gt]
    if T_world_map is not None and stamps:
        est_w = np.array([(T_world_map @ rec.est[s])[:3, 3] for s in stamps])
        gt_w = np.array([rec.gt[s][:3, 3] for s in stamps])
        plot_trajectory(out / "trajectory.png", est_w, gt_w, "camera path (aligned to ground truth)")
    elif rec.est:
        est_m = np.array([rec.est[s][:3, 3] for s in sorted(rec.est)])
        plot_trajectory(out / "trajectory.png", est_m, None, "camera path (map frame, no ground truth)")
    if recorder is not None:
        if gt_points is not None:
            pts = gt_points if T_world_map is None else transform_points(np.linalg.inv(T_world_map), gt_points)
            recorder.log_gt_points(pts)
        recorder.close()
    return report


def map_frames(bag: Path, n: int, is_query, rec: RunRecord, queries: list):
    """The first ``n`` frames of ``bag``: records their ground-truth poses in ``rec``, sets the held-back
    (``is_query``) frames aside in ``queries`` and yields the map frames (their stamps added to rec.map_stamps)."""
    from ..sequence import read_sequence
    for frame in read_sequence(bag):
        if frame.index >= n:
            break
        if frame.gt_pose is not None:
            rec.gt[frame.stamp] = frame.gt_pose
        if is_query[frame.index]:
            queries.append(frame)
            continue
        rec.map_stamps.append(frame.stamp)
        yield frame


class OutputBag:
    """outputs.mcap: /lapnav/pose, /lapnav/path, /stereo/depth (every k-th frame), /lapnav/localize_results."""

    def __init__(self, path: Path, depth_every: int = 5):
        self.w = McapFileWriter(path)
        self.depth_every = max(0, int(depth_every))
        self.poses: list[tuple[float, np.ndarray]] = []

    def pose(self, stamp: float, T: np.ndarray) -> None:
        self.poses.append((stamp, T))
        self.w.write("/lapnav/pose", ma.matrix_to_pose_stamped(T, stamp, "map"), stamp)

    def depth(self, i: int, stamp: float, depth: np.ndarray) -> None:
        if self.depth_every and i % self.depth_every == 0:
            self.w.write("/stereo/depth", ma.array_to_image(depth.astype(np.float32), "32FC1", stamp,
                                                            "left_camera_optical_frame"), stamp)

    def query(self, stamp: float, T: np.ndarray | None) -> None:
        if T is not None:
            self.w.write("/lapnav/localized_pose", ma.matrix_to_pose_stamped(T, stamp, "map"), stamp)

    def close(self) -> None:
        if self.poses:
            st = [s for s, _ in self.poses]
            self.w.write("/lapnav/path", ma.matrices_to_path([T for _, T in self.poses], st, "map"), st[-1])
        self.w.close()
