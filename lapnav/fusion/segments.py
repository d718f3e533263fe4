"""Map segments (in the spirit of ORB-SLAM3's Atlas): what ``Fusion`` keeps of a map when tracking stays lost and
relocalization keeps failing (the camera went on to tissue outside the map), and how a newer segment is joined
to an older one once a frame is relocalized, and verified, in both.

A segment is one map: its surfels, keyframes (for the map directory), relocalization keyframes, the trajectory
tracked in it and its own update counter; its frame is ``map`` for segment 0 and ``map_<k>`` for segment k
(lapnav.tf_frames.segment_frame). ``Fusion`` tracks in ONE segment at a time (the current one, in its own
attributes); the others are ``Segment`` objects here, kept as they were when tracking left them.

Merging (``Fusion._try_merge``): a frame tracked in the current (newer) segment k at ``T_k_cam`` is relocalized
in an older segment j and verified there (the same verification as any relocalization) at ``T_j_cam``, so
``T_j_k = T_j_cam @ inv(T_k_cam)``. The current segment is moved into j's frame (``transform_surfels``,
``KeyframeDatabase.transform``, the keyframes' and the trajectory's poses) and j's surfels, keyframes and
relocalization keyframes join it (``join_surfels``: j's surfels enter as not updated for longer than the active
window, so they are archived by the next window pass and re-activated where the camera sees them); the merged
map is segment j. No global optimisation runs over the join (no pose graph, no bundle adjustment): the seam is
as accurate as that one verified relocalization.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from .surfel_map import NRM, POS, SurfelMap


@dataclass
class Segment:
    """A map segment tracking has left (unmerged): everything ``Fusion`` needs to relocalize in it, merge it,
    or write it as a map directory."""

    index: int
    surfels: SurfelMap
    keyframes: object  # lapnav.fusion.keyframes.KeyframeSelector
    reloc_db: object | None  # lapnav.fusion.relocalization.KeyframeDatabase
    model: object  # lapnav.fusion.model_check.ModelView over ``surfels``
    trajectory: list = field(default_factory=list)  # (stamp, T_seg_cam) of its tracked frames
    frame: int = 0  # its map updates (the surfels' timestamps count them)
    verified: bool = True  # its start was verified (segment 0: always)
    start_stamp: float = float("nan")


def transform_surfels(surfels: SurfelMap, T: np.ndarray) -> None:
    """Move every surfel (live and dead rows, archive batches' boxes) by the rigid transform ``T`` in place."""
    n = len(surfels)
    if n == 0:
        return
    f = surfels.storage()[0]
    R = torch.as_tensor(np.asarray(T, np.float64)[:3, :3], dtype=torch.float64, device=f.device)
    t = torch.as_tensor(np.asarray(T, np.float64)[:3, 3], dtype=torch.float64, device=f.device)
    p = f[:n, POS].to(torch.float64)
    nr = f[:n, NRM].to(torch.float64)
    f[:n, POS] = (p @ R.T + t).to(torch.float32)
    f[:n, NRM] = (nr @ R.T).to(torch.float32)
    surfels.transform_batches(T)


def join_surfels(dst: SurfelMap, src: SurfelMap, stamp_frame: int) -> int:
    """Append the live surfels of ``src`` (already in ``dst``'s frame) to ``dst``'s working set, their update
    and creation frame set to ``stamp_frame`` (the caller picks one older than the active window, so that the
    next window pass archives them). Returns how many were added."""
    live = src.live_mask()
    if not bool(live.any()):
        return 0
    attrs = src.attrs[:, live].to(dst.device)
    m = int(attrs.shape[1])
    frames = torch.full((2, m), int(stamp_frame), dtype=torch.int64, device=dst.device)
    dst.append(attrs.contiguous(), frames)
    return m


def transform_trajectory(trajectory: list, T: np.ndarray) -> list:
    """(stamp, T @ pose) of every (stamp, pose)."""
    T = np.asarray(T, float)
    return [(s, T @ P) for s, P in trajectory]


def move_map(surfels: SurfelMap, reloc_db, keyframes, trajectory: list, T: np.ndarray) -> list:
    """Move one map's parts by the rigid transform ``T`` into another frame: its surfels, relocalization keyframes
    (``reloc_db``, may be None) and keyframes (a KeyframeSelector) in place; returns its trajectory moved."""
    transform_surfels(surfels, T)
    if reloc_db is not None:
        reloc_db.transform(T)
    keyframes.restore([dataclasses.replace(k, T_map_cam=T @ k.T_map_cam) for k in keyframes.keyframes])
    return transform_trajectory(trajectory, T)
