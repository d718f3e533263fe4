"""Fusion stage configuration (params/fusion.yaml, node ``fusion_node``).

Units: metres, radians, seconds; "frames" are counts of processed frames. The association thresholds of the
paper (gamma_depth = 0.05, gamma_theta = 0.5) are given explicit units here: ``gamma_depth`` is a RELATIVE depth
difference |z_model - z_new| / z_new along the pixel's ray, ``gamma_theta`` is the angle between normals in radians.
Each field is declared once with its default, unit and documentation (lapnav.params.param); params/fusion.yaml is
generated from it (``python -m lapnav_ros.params_doc``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..params import group, grouped, param, validate


@dataclass
class SurfelConfig:
    """New surfels (paper Eqs. 6-8)."""

    confidence_sigma: float = param(
        0.6,
        "sigma of the Gaussian of the pixel's normalised distance from the principal point",
    )
    max_depth_jump: float = param(
        0.05, "relative depth step |dz|/z between neighbours above which a pixel gets no normal"
    )
    normal_radius: int = param(2, "normals from central differences over +-this", unit="px")
    normal_smoothing: int = param(5, "normals from the depth box-smoothed over +-this; 0 = raw depth", unit="px")
    min_normal_z: float = param(0.2, "floor of |n_z| in the radius r = D*sqrt(2)/(f*|n_z|)")

    def __post_init__(self):
        validate(self)


@dataclass
class OdometryConfig:
    """Odometry (paper Eqs. 9-11)."""

    w_photo: float = param(
        1.0,
        "weight of the photometric term against the geometric one, both whitened by their robust scale",
        range=(0.0, 10.0),
    )
    pyramid_levels: int = param(3, "coarse-to-fine levels, level 0 = full resolution")
    iterations: tuple = param((2, 3, 5), "Gauss-Newton iterations (at most) per level, finest first")
    stop_translation: float = param(1e-6, "a level stops when an update moves less than this ...", unit="m")
    stop_rotation: float = param(1e-5, "... and rotates less than this", unit="rad")
    strides: tuple = param((4, 2, 1), "pixel stride of the points used per level, finest first; 1 = all", unit="px")
    icp_max_distance: float = param(0.005, "projective ICP pairs farther apart are rejected", unit="m")
    icp_max_angle: float = param(0.6, "ICP pairs whose normals differ more are rejected", unit="rad")
    huber_k: float = param(1.345, "Huber threshold on whitened residuals")
    constant_velocity: bool = param(True, "start Gauss-Newton from the last relative motion, else identity")

    def __post_init__(self):
        validate(self)


@dataclass
class CheckConfig:
    """Tracking failure detection."""

    min_valid_fraction: float = param(
        0.05,
        'fraction of pixels with valid depth needed to process a frame, else "skipped"',
        range=(0.0, 1.0),
        live=True,
    )
    min_inlier_fraction: float = param(
        0.25,
        '"lost" when fewer valid pixels than this fraction have ICP correspondences',
        range=(0.0, 1.0),
        live=True,
    )
    max_residual: float = param(
        0.003,
        '"lost" when the robust std (1.4826 MAD) of the inliers\' point-to-plane residuals exceeds this',
        unit="m",
        live=True,
    )
    max_translation: float = param(
        0.02,
        '"lost" when one frame moves further (pose jump), whatever the stamp gap',
        unit="m",
        range=(1e-4, 1.0),
        live=True,
    )
    max_rotation: float = param(
        0.35, '"lost" when one frame rotates more (pose jump)', unit="rad", range=(1e-3, 3.1416), live=True
    )
    max_speed: float = param(
        0.3,
        '... and "lost" beyond max_speed x the stamp gap since the last tracked frame '
        "(0.3 m/s x 1/15 s = max_translation at 15 fps)",
        unit="m/s",
    )
    max_angular_speed: float = param(5.25, "... or beyond max_angular_speed x the stamp gap", unit="rad/s")
    max_gap: float = param(
        0.5,
        "a stamp gap longer than this and than gap_factor x the recent median gap, or any "
        'lost/depth-less frame, is a "gap": the motion prior is not extrapolated further and the '
        "pose after it must be confirmed by relocalization",
        unit="s",
    )
    gap_factor: float = param(
        4.0,
        "... times the median stamp gap of the last 10 tracked frames (a slow stream, "
        "e.g. 1 frame/s, is not one gap after another)",
    )
    check_stride: int = param(
        4,
        "every this-th row/column is compared with the model",
        unit="px",
        section="consistency with the model rendered at the estimate (wrong convergence, not only divergence)",
    )
    min_model_overlap: float = param(
        0.3, '"lost" when fewer of the frame\'s valid pixels see a model surfel', range=(0.0, 1.0)
    )
    check_depth_tolerance: float = param(
        0.03, "relative depth difference |z_model - z|/z of a pixel that agrees with the model"
    )
    min_model_agreement: float = param(
        0.5, '"lost" when fewer of the overlapping pixels agree in depth', range=(0.0, 1.0)
    )
    min_photo_ncc: float = param(
        0.2,
        '"lost" when the normalised cross-correlation of the frame\'s high-passed '
        "intensity with the model's (colour) over the agreeing pixels is lower (a wrong "
        "alignment or a foreign scene decorrelates the texture; gain-invariant) ...",
        range=(-1.0, 1.0),
    )
    photo_ncc_ratio: float = param(
        0.5,
        "... or lower than this x its median over the last 10 tracked frames (the "
        "level at the true pose depends on texture, resolution and noise)",
        range=(0.0, 1.0),
    )
    check_highlight_rise: float = param(
        0.05,
        "a texture correlation below those limits is judged again without the frame's specular highlights "
        "(high-passed intensity this far above its local mean, 0..1 grey, and their 8 neighbours: the glitter of "
        "wet tissue, which moves with the viewpoint): it passes when it then reaches the limit and peaks at the "
        "pose (texture_peak); 0 = off",
        range=(0.0, 1.0),
    )
    check_peak_margin: float = param(
        0.02,
        "... peaks: the model shifted by ~0.8 and ~1.6 high-pass sigmas around the pose correlates at least this "
        "much less (a pose 0.5 mm or more off peaks at a shift)",
        range=(0.0, 1.0),
    )
    check_peak_reject: float = param(
        0.05,
        '"lost" (texture peaks off the pose) when, without highlights, the model shifted by ~1.6 high-pass sigmas '
        "correlates this much more than at the pose, whatever the correlation's level: a pose ~1 sigma or more "
        "off (with instruments over smooth tissue a pose 1 mm or 0.5 deg off kept ~0.8 of the right pose's "
        "correlation); 0 = off (needs check_highlight_rise > 0)",
        range=(0.0, 1.0),
    )
    min_sharpness_ratio: float = param(
        0.5,
        '"lost" (image blurred) when the frame\'s high-passed contrast '
        "relative to the model's (same pixels) is below this x its median over the "
        "last 10 tracked frames: a blur burst's depth and texture are not fused",
    )
    min_detail_ratio: float = param(
        0.7,
        '"lost" (image degraded: blur, defocus, smoke) when the frame\'s fine detail (finest Laplacian-pyramid '
        "band over the next, lapnav.fusion.image_quality; the frame alone, gain- and nearly scale-invariant) is "
        "below this x its median over the last 10 tracked frames; judged before tracking, so a degraded frame is "
        "neither tracked nor fused; 0 = off",
        range=(0.0, 1.0),
    )
    detail_rebase_after: int = param(
        30,
        "after this many degraded frames in a row the change is taken as lasting, not a burst: the reference is "
        "dropped and the next frame is judged by the other checks (after that gap relocalization confirms it)",
        unit="frames",
    )
    check_highpass: float = param(
        0.008,
        "sigma of the Gaussian local mean removed before that correlation, "
        "fraction of the image width (2.6 px at 320, 5.1 px at 640)",
    )
    min_condition: float = param(
        1e-6,
        '"lost" when the odometry system\'s smallest/largest eigenvalue ratio '
        "(rotations scaled by the median depth) is lower (a degenerate fit)",
    )
    restart_within: int = param(
        5,
        "while the map holds at most this many tracked frames, a frame that cannot be tracked after a gap (or before "
        'a frame rate is known) restarts the map on itself ("initialised: map restarted") unless relocalization '
        "against the map's first keyframes finds and verifies its pose: a live stream's first frames follow its "
        "longest pauses; a frame of a steady stream that does not fit is lost as always; 0 = never",
        unit="frames",
    )
    young_confirm_motion: float = param(
        0.06,
        "a frame of such a young map tracked without a velocity (a map's second frame) that moved more than this "
        "from the last one (translation over the scene's median depth plus rotation in rad, ~ the image shift "
        "over the focal length) takes the pose relocalization finds and verifies there instead of the "
        "odometry's: from a pose without velocity the odometry can settle in a wrong minimum beyond ~0.1 "
        "(docs/figures.md); 0 = never",
    )

    def __post_init__(self):
        validate(self)


@dataclass
class RelocalizationConfig:
    """Relocalization against the keyframes of the map built so far."""

    relocalize: bool = param(
        True,
        "relocalize while lost and confirm the first pose after a gap; false = resume "
        "only by odometry against the last good frame",
    )
    gap_requires_relocalization: bool = param(
        True, "after a gap accept odometry only when relocalization confirms it; false = when it passes the checks"
    )
    reloc_keyframe_translation: float = param(
        0.003, "a fused frame this far from every relocalization keyframe joins the database", unit="m"
    )
    reloc_keyframe_rotation: float = param(0.09, "... or turned this much (~5 deg)", unit="rad")
    reloc_keyframes_background: bool = param(
        True,
        "extract a new relocalization keyframe's features on a background thread (the frame's pose is not held up; "
        "queries wait for it, so results are the same as inline)",
    )
    reloc_max_keyframes: int = param(
        0, "at most this many relocalization keyframes, oldest dropped first; 0 = unlimited"
    )
    reloc_period: int = param(1, "while lost, relocalize every this-many frames")
    reloc_agree_translation: float = param(
        0.002, "after a gap odometry must agree with relocalization within this ...", unit="m"
    )
    reloc_agree_rotation: float = param(
        0.035, "... and this (2 deg); otherwise the relocalized pose is verified", unit="rad"
    )
    reloc_max_correction: float = param(
        0.003, "ICP may move a relocalized pose at most this far while verifying it", unit="m"
    )
    new_segment_after: float = param(
        1.0,
        "map segments (lapnav.fusion.segments): once tracking has been lost this long (stamps, from the first frame "
        "relocalization failed on) with relocalization failing on every try (at least new_segment_frames of them), "
        "the map is kept as a segment and a new one (frame map_<k>) starts on the frame; a young map restarts "
        "instead (restart_within); needs relocalize; 0 = off (lost until relocalized; measured: "
        "bench/bench_segments.py)",
        unit="s",
        range=(0.0, 3600.0),
    )
    new_segment_frames: int = param(
        5, "... and relocalization failed on at least this many frames", unit="frames", range=(1, 100000)
    )
    segment_verify_frames: int = param(
        3,
        "a new segment's start is verified once this many frames after it were tracked by odometry in it (its "
        "poses count as tracked from then on)",
        unit="frames",
        range=(1, 1000),
    )
    segment_reloc_period: int = param(
        5,
        "in a newer segment, relocalize every this-many tracked frames in the older segments (verified as "
        "relocalization is); a match merges the newer segment into the older one",
        unit="frames",
        range=(1, 100000),
    )

    def __post_init__(self):
        validate(self)


@dataclass
class AssociationConfig:
    """Association and fusion (paper Algorithm 1, Eqs. 12-19)."""

    gamma_depth: float = param(
        0.05,
        "RELATIVE depth difference |z_model - z|/z below which a model surfel may match (paper 0.05)",
    )
    gamma_theta: float = param(0.5, "normal angle below which a model surfel may match (paper 0.5)", unit="rad")
    confidence_stable: float = param(
        5.0,
        "confidence from which a surfel is stable: exported, preferred in "
        "rendering; a new surfel starts at radial weight x depth confidence (<= 1)",
    )
    unstable_window: int = param(20, "surfels still unstable this long after creation are removed", unit="frames")
    free_space: bool = param(
        True,
        "a surfel seen in front of the measured surface (beyond the depth gate, the ray "
        "passed through it) loses the measurement's confidence; with none left, or unstable "
        "and older than unstable_window, it is removed",
    )
    prune_period: int = param(
        5, "frames between removals of unstable surfels (compaction costs O(N) of the working set below)"
    )

    def __post_init__(self):
        validate(self)


@dataclass
class WindowConfig:
    """Active / inactive window (ElasticFusion): bounded per-frame cost over a whole procedure."""

    active_window: int = param(
        200,
        "only surfels updated within the last this-many fused frames are ACTIVE (rendered for the prediction and "
        "the model checks, tracked against, fused into, pruned); older ones are INACTIVE (kept: exported, in the "
        "saved map, relocalization keyframes) and re-activated when the camera comes back (revisit check below, "
        "or a relocalized pose); 0 = every surfel active (the whole map rendered every frame)",
        unit="frames",
    )
    reactivate_agreement: float = param(
        0.5,
        "a revisit: the inactive surfels rendered at the tracked pose where the active model shows nothing are "
        "re-activated (the frame fuses into them, no duplicate surface) when at least this share of them agree "
        "with the frame (depth within gamma_depth, normal within gamma_theta); only the agreeing ones are",
        range=(0.0, 1.0),
    )

    def __post_init__(self):
        validate(self)


@dataclass
class ImageTrackingConfig:
    """Image-only tracking (lapnav.fusion.image_tracking)."""

    image_max_age: float = param(
        0.5,
        "an image without depth (Fusion.track_image: the live graph's images between depth maps) is tracked "
        "photometrically against the last fused frame only while that frame is at most this old (stamp time); "
        "older: no pose until depth comes",
        unit="s",
    )
    image_band: float = param(
        0.05,
        "images are aligned minus their local mean over this fraction of the width (shading, light fall-off and "
        "vignetting change with the camera's motion, texture does not); each level is divided by its contrast "
        "(std: exposure and gain changes); 0 = minus the mean only",
    )
    image_coarse_band: float = param(
        0.5,
        "... at the coarsest level, over this fraction of its width (wider: its coarse structure gives the basin "
        "of convergence; minus the light's fall-off over the view, which moves with the camera); 0 = minus the "
        "mean only (figures: docs/figures.md, bench/bench_image_basin.py)",
    )
    image_iterations: tuple = param((3, 5, 8), "Gauss-Newton iterations (at most) per level, finest first")
    image_min_overlap: float = param(
        0.5, "not tracked when fewer of the last fused frame's model points land in the image", range=(0.0, 1.0)
    )
    image_max_motion: float = param(
        0.10,
        "not tracked when the image is predicted (or fitted) further from the last fused frame than this: its "
        "translation over the scene's median depth plus its rotation (rad), ~ the image shift over the focal "
        "length; the fit's basin of convergence (figures: docs/figures.md, bench/bench_image_basin.py)",
    )
    image_max_correction: float = param(
        0.005,
        "not tracked when the fit moves the pose further than this from its prediction (the depth odometry's "
        "velocity from the last fused frame; an accelerating camera is 2-3 mm off it after 0.3 s): a refinement, "
        "not a search",
        unit="m",
    )
    image_min_ncc: float = param(
        0.7,
        "not tracked when the high-passed intensities of image and last fused frame correlate less at the "
        "estimate (NCC) ...",
        range=(-1.0, 1.0),
    )
    image_ncc_ratio: float = param(
        0.85, "... or less than this x its median over the last 10 image-tracked frames", range=(0.0, 1.0)
    )

    def __post_init__(self):
        validate(self)


@dataclass
class KeyframeConfig:
    """Keyframes kept for localization."""

    keyframe_translation: float = param(
        0.001,
        "a tracked frame this far from every keyframe becomes a keyframe (a revisit adds none)",
        unit="m",
    )
    keyframe_rotation: float = param(0.0175, "... or rotated this much (1 deg)", unit="rad")
    keyframe_revisit_after: float = param(
        10.0,
        "keyframes older than this (stamp time) are near a frame within keyframe_revisit_scale x the spacing above: "
        "a camera that comes back over mapped tissue with its pose a few mm off (drift, relocalization) adds no "
        "second set of keyframes beside the first; 0 = the fine spacing for every keyframe",
        unit="s",
    )
    keyframe_revisit_scale: float = param(
        3.0, "the spacing factor for old keyframes (and for a merged segment's)", range=(1.0, 100.0)
    )
    max_keyframes: int = param(0, "keep at most this many keyframes, oldest dropped first; 0 = unlimited")
    keyframe_width: int = param(
        320,
        "keyframe images (the map's, for localization) are the frames as fusion receives them, decimated by "
        "k = width // this when >= 2x this wide (0 = never), independent of working_width",
        unit="px",
    )

    def __post_init__(self):
        validate(self)


@dataclass
class StillnessConfig:
    """A still camera reports a still pose (lapnav.fusion.stillness)."""

    hold_window: float = param(
        1.0,
        "the reported pose is held still (at the poses' mean) once every tracked pose of this long lies within "
        "hold_radius and hold_angle of their mean; an estimate beyond them drags the held pose along, and the hold "
        "is released when the estimates move more than twice them within this long: a still camera reports no "
        "motion from noise or breathing; 0 = every estimate reported as it is",
        unit="s",
        live=True,
        range=(0.0, 60.0),
    )
    hold_radius: float = param(
        0.00025,
        "... within this distance (also the most a reported pose is ever moved from the estimate; cameras faster "
        "than 2 x this / hold_window are never held)",
        unit="m",
        live=True,
        range=(0.0, 0.01),
    )
    hold_angle: float = param(0.15, "... and this angle", unit="deg", live=True, range=(0.0, 5.0))

    def __post_init__(self):
        validate(self)


@dataclass
class DeformationConfig:
    """Deforming tissue (breathing, heartbeat, pushes): an embedded deformation graph (lapnav.fusion.deformation)."""

    deform: bool = param(
        False,
        "estimate a non-rigid deformation of the map with the camera pose every frame: the pose is the camera "
        "relative to the map's rest shape, the map is kept in its rest shape (localization), surfel_arrays and "
        "/lapnav/surfels give the current surface; false = rigid",
    )
    deform_node_spacing: float = param(0.006, "spacing of the graph's nodes over the map", unit="m")
    deform_max_nodes: int = param(
        600, "at most this many nodes (none is added beyond: tissue seen later moves with its nearest nodes)"
    )
    deform_neighbours: int = param(4, "nodes that move a point (Gaussian weights of sigma = the spacing)")
    deform_smoothness: float = param(
        0.03, "weight of the as-rigid-as-possible term (neighbouring nodes move alike) against the data"
    )
    deform_temporal: float = param(0.01, "weight of the temporal term (a node's displacement against its last)")
    deform_direction: Literal["mean_normal", "normal"] = param(
        "mean_normal",
        "the nodes move along the map's mean normal (one direction, as the tissue's bulk motion: the tangential "
        "part of a displacement is then not free) or along their own smoothed normals",
    )
    deform_stride: int = param(4, "pixel stride of the frame points that estimate the deformation", unit="px")
    deform_max_residual: float = param(0.006, "points farther from the model along its normal are ignored", unit="m")
    deform_refine_pose: bool = param(True, "after the deformation, run the odometry again against it")

    def __post_init__(self):
        validate(self)


@grouped
@dataclass
class FusionConfig:
    device: str = param("cpu", "torch device of the per-pixel work: cpu, cuda, cuda:0")
    cpu_threads: int = param(
        1,
        "torch intra-op threads while fusing on CPU, restored after each frame; 0 = leave "
        "torch's setting (1 is fastest on a shared/busy CPU)",
    )
    compiled: bool = param(
        True,
        "CPU only: rendering, association/fusion and odometry sums as compiled numba "
        "loops; false = torch ops as on a GPU (slower on a CPU, same results to float rounding)",
    )
    min_depth: float = param(0.01, "depths below are invalid", unit="m", live=True)
    max_depth: float = param(0.30, "depths above are invalid", unit="m", live=True)
    surfels: SurfelConfig = group(SurfelConfig, "new surfels (paper Eqs. 6-8)")
    odometry: OdometryConfig = group(OdometryConfig, "odometry (paper Eqs. 9-11)")
    checks: CheckConfig = group(CheckConfig, "tracking failure detection")
    relocalization: RelocalizationConfig = group(
        RelocalizationConfig, "relocalization against the keyframes of the map built so far"
    )
    association: AssociationConfig = group(AssociationConfig, "association and fusion (paper Algorithm 1, Eqs. 12-19)")
    window: WindowConfig = group(
        WindowConfig, "active / inactive window (ElasticFusion): bounded per-frame cost over a whole procedure"
    )
    image_tracking: ImageTrackingConfig = group(
        ImageTrackingConfig, "image-only tracking (lapnav.fusion.image_tracking)"
    )
    keyframes: KeyframeConfig = group(KeyframeConfig, "keyframes kept for localization")
    stillness: StillnessConfig = group(StillnessConfig, "a still camera reports a still pose (lapnav.fusion.stillness)")
    deformation: DeformationConfig = group(
        DeformationConfig, "deforming tissue: embedded deformation graph (lapnav.fusion.deformation)"
    )
    working_width: int = param(
        320,
        "frames >= 2x this wide are fused decimated by k = width // this (640 -> 320, 1280 -> 320), 0 = never; "
        "poses and map stay metric in the input camera's frame (speed and accuracy against 640: docs/figures.md, "
        "bench_live)",
        unit="px",
        section="working resolution (lapnav.working_resolution)",
    )

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)
        if self.working_width < 0:
            raise ValueError(f"working_width must be >= 0 px (0 = never decimate), got {self.working_width}")
        if self.keyframe_width < 0:
            raise ValueError(f"keyframe_width must be >= 0 px (0 = never decimate), got {self.keyframe_width}")
        self.iterations = tuple(int(i) for i in self.iterations)
        self.image_iterations = tuple(int(i) for i in self.image_iterations)
        if len(self.image_iterations) < self.pyramid_levels:
            raise ValueError("image_iterations needs one count per pyramid level (finest first)")
        if self.pyramid_levels < 1 or len(self.iterations) < self.pyramid_levels:
            raise ValueError("iterations needs one count per pyramid level (finest first)")
        if not 0.0 <= self.w_photo <= 10.0:
            raise ValueError(f"w_photo must lie in [0, 10], got {self.w_photo}")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("need 0 < min_depth < max_depth")
        if self.gamma_depth <= 0 or self.gamma_theta <= 0:
            raise ValueError("gamma_depth and gamma_theta must be positive")
        self.strides = tuple(int(i) for i in self.strides)
        if self.max_speed <= 0 or self.max_angular_speed <= 0 or self.max_gap <= 0:
            raise ValueError("max_speed, max_angular_speed and max_gap must be positive")
        if self.active_window < 0 or not 0.0 <= self.reactivate_agreement <= 1.0:
            raise ValueError("active_window must be >= 0 frames and reactivate_agreement within [0, 1]")
        if self.restart_within < 0:
            raise ValueError(f"restart_within must be >= 0 frames, got {self.restart_within}")
        if not 0.0 <= self.min_detail_ratio <= 1.0 or self.detail_rebase_after < 0:
            raise ValueError("min_detail_ratio must lie in [0, 1] and detail_rebase_after be >= 0 frames")
        if self.check_stride < 1 or self.reloc_period < 1:
            raise ValueError("check_stride and reloc_period must be >= 1")
        if len(self.strides) < self.pyramid_levels or min(self.strides) < 1:
            raise ValueError("strides needs one stride >= 1 per pyramid level (finest first)")
