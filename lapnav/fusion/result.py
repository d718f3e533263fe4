"""What the tracker says about one frame: ``TrackResult`` = a ``Status``, one reason, the tracker's ``State`` after
the frame and the figures of its checks (``TrackMetrics``).

Callers branch on the enums, never on text; ``TrackResult.message`` is the one-line text of a frame for logs,
/diagnostics and reports ("ok", "lost: <why>", "initialised: map restarted (<why>)", ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Status(StrEnum):
    """What happened to a frame."""

    OK = "ok"  # tracked and fused
    INITIALISED = "initialised"  # the map's first frame (origin), fused
    RESTARTED = "restarted"  # a young map lost the camera and started again on this frame (its origin), fused
    NEW_SEGMENT = "new segment"  # lost for longer than new_segment_after: a new map segment starts here, fused
    RELOCALIZED = "relocalized"  # posed by relocalization in the map, verified by odometry; tracked, not fused
    LOST = "lost"  # no trustworthy pose: nothing fused (reason says why)
    SKIPPED = "skipped"  # unusable input; nothing changes (reason says why)
    IMAGE_TRACKED = "tracked"  # track_image: posed from the image alone (nothing fused)
    NOT_TRACKED = "not tracked"  # track_image: no pose from the image alone (reason says why)

    @property
    def tracked(self) -> bool:
        """The frame has a pose to report."""
        return self in _TRACKED

    @property
    def fused(self) -> bool:
        """The frame was fused into the map."""
        return self in _FUSED


_FUSED = frozenset({Status.OK, Status.INITIALISED, Status.RESTARTED, Status.NEW_SEGMENT})
_TRACKED = _FUSED | {Status.RELOCALIZED, Status.IMAGE_TRACKED}


class Check(StrEnum):
    """The check a lost / skipped / not tracked frame failed (``TrackResult.check``; the reason has the figures)."""

    INPUT = "input"  # wrong size, type or confidence map
    STAMP = "stamp"  # not finite, or not after the previous frame's
    DEPTH = "depth"  # too little valid depth (the view is blocked)
    IMAGE_QUALITY = "image quality"  # a degraded image (blur, defocus, smoke): fine detail far below the recent
    ODOMETRY = "odometry"  # diverged, too few inliers, too large a residual, too fast, ill-conditioned
    MODEL = "model"  # inconsistent with the model at the estimate (overlap, depth agreement, texture)
    GAP = "gap"  # after a gap, relocalization did not confirm the odometry
    RELOCALIZATION = "relocalization"  # the camera is not (yet) found in the map
    IMAGE_ALIGNMENT = "image alignment"  # track_image: no reference, or the image-only pose failed a check


class State(StrEnum):
    """The tracker's state after a frame."""

    INITIALISING = "initialising"  # no map yet
    TRACKING = "tracking"
    RELOCALIZED = "relocalized"  # this frame was relocalized (tracking goes on from it)
    LOST = "lost"


@dataclass
class TrackMetrics:
    """The figures of a frame's checks (nan / 0 where a check did not run)."""

    inlier_fraction: float = 0.0  # geometric correspondences / valid pixels (1.0 on initialisation)
    residual: float = float("nan")  # m: robust std of the inliers' point-to-plane residuals (0 on initialisation)
    ms: float = 0.0  # wall time of process() / track_image()
    gap: float = 0.0  # s: stamp gap since the last tracked frame (0 on initialisation)
    model_overlap: float = float("nan")  # share of the frame's valid pixels that see a model surfel at the estimate
    model_agreement: float = float("nan")  # share of those whose depth agrees with the model
    photo_ncc: float = float("nan")  # normalised cross-correlation of intensity with the model's colour there
    texture_peak: float = float("nan")  # photo_ncc was below its limit and the frame passed by the peak test
    # (lapnav.fusion.model_check.texture_peak): its NCC without specular highlights; nan when not needed
    condition: float = float("nan")  # smallest / largest eigenvalue of the odometry's (depth-scaled) system
    sharpness: float = float("nan")  # high-passed contrast of the frame / of the model there (blur: << 1)
    detail: float = float("nan")  # fine image detail / its median over the recent tracked frames (blur: << 1)
    reloc_ms: float = 0.0  # ms of relocalization (query) on this frame
    keyframe_ms: float = 0.0  # ms this frame spent adding a relocalization keyframe (0: none; ~0.5: queued)
    check_ms: float = 0.0  # ms of the model-consistency check(s) on this frame (its render is reused to fuse)
    deform_ms: float = 0.0  # ms of the deformation graph's solve and the odometry against it (deform; 0: off)


@dataclass
class TrackResult:
    stamp: float
    T_map_cam: np.ndarray  # 4x4: the estimate (for a lost/skipped frame: the last tracked pose)
    status: Status
    state: State  # the tracker's state after the frame
    reason: str = ""  # why lost / skipped / not tracked / restarted, how relocalized; "" for ok / initialised
    check: Check | None = None  # the check that failed (lost, skipped, not tracked, restarted), else None
    num_surfels: int = 0  # live surfels, active and inactive
    active_surfels: int = 0  # surfels in the active window (rendered / fused into)
    reactivated: int = 0  # inactive surfels re-activated on this frame (a revisit; fused into, not duplicated)
    relocalization: str = ""  # what relocalization said on this frame ("" when it did not run)
    source: str = "depth"  # what the pose was measured from: "depth" (odometry + model checks) or "image"
    metrics: TrackMetrics = field(default_factory=TrackMetrics)
    segment: int = 0  # the map segment T_map_cam is in (lapnav.fusion.segments; 0 = the first map, frame ``map``)
    segment_verified: bool = True  # the segment's start was verified (segment 0 always; a new one after
    # segment_verify_frames tracked frames): only then does a pose count as tracked in a report
    merged: int | None = None  # this frame merged segment ``merged`` into ``segment`` (the pose is in the merged map)
    held: bool = False  # T_map_cam is the held pose of a still camera (lapnav.fusion.stillness), not the estimate
    hold_offset: float = 0.0  # m: how far T_map_cam is from the tracker's estimate (<= hold_radius; 0 unless held)

    @property
    def frame_id(self) -> str:
        """The frame of ``T_map_cam``: ``map`` for segment 0, ``map_<k>`` for segment k (lapnav.tf_frames)."""
        from ..tf_frames import segment_frame

        return segment_frame(self.segment)

    @property
    def verified(self) -> bool:
        """The frame has a pose in a segment whose start was verified (what a report's tracked share counts)."""
        return self.tracked and self.segment_verified

    @property
    def tracked(self) -> bool:
        """The frame has a pose to report (ok, initialised, restarted, relocalized, image-tracked)."""
        return self.status.tracked

    @property
    def fused(self) -> bool:
        """The frame was fused into the map (ok, initialised, restarted)."""
        return self.status.fused

    @property
    def message(self) -> str:
        """One line for logs, /diagnostics and reports: the status, then the reason."""
        if self.status is Status.RESTARTED:
            return f"initialised: map restarted ({self.reason})"
        if self.status is Status.IMAGE_TRACKED:
            return "tracked: image only"
        if self.status is Status.NEW_SEGMENT:
            return f"new segment {self.segment} ({self.reason})"
        return f"{self.status}: {self.reason}" if self.reason else str(self.status)
