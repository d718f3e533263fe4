"""Fusion stage configuration (params/fusion.yaml, node ``fusion_node``).

Units: metres, radians, seconds; "frames" are counts of processed frames. The association thresholds of the
paper (gamma_depth = 0.05, gamma_theta = 0.5) are given explicit units here: ``gamma_depth`` is a RELATIVE depth
difference |z_model - z_new| / z_new along the pixel's ray, ``gamma_theta`` is the angle between normals in radians.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FusionConfig:
    device: str = "cpu"                  # torch device of all per-pixel work ("cpu", "cuda", "cuda:0")
    cpu_threads: int = 1                 # torch intra-op threads while fusing on CPU (0 = leave torch's setting;
                                         # 1 is fastest on a shared/busy CPU, restored after each frame)
    compiled: bool = True                # on CPU: model rendering, association/fusion and the odometry's normal
                                         # equations as compiled (numba) loops; false = the torch ops (the path
                                         # other devices use), ~2.5x slower on CPU, same results to float rounding
    min_depth: float = 0.01              # m: depths below are treated as invalid
    max_depth: float = 0.30              # m: depths above are treated as invalid
    # --- new surfels (paper Eqs. 10-12) ---
    confidence_sigma: float = 0.6        # sigma of the Gaussian of the normalised distance from the image centre
    max_depth_jump: float = 0.05         # relative depth step |dz|/z between neighbours above which no normal
    normal_radius: int = 2               # px: normals from central differences over +-this at full resolution
    normal_smoothing: int = 5            # px: ... of the depth box-smoothed over +-this (0 = raw depth)
    min_normal_z: float = 0.2            # |n_z| floor in r = D*sqrt(2)/(f*|n_z|) (grazing surfels get bounded radius)
    # --- odometry (paper Eqs. 12-14): frame-to-model ICP + photometric Gauss-Newton, coarse to fine ---
    w_photo: float = 1.0                 # weight of E_photo against E_geo (both whitened by robust scale), 0..10
    pyramid_levels: int = 3              # number of pyramid levels (level 0 = full resolution)
    iterations: tuple = (2, 3, 5)        # Gauss-Newton iterations per level (at most), finest first
    stop_translation: float = 1e-6       # m: a level stops when an update moves less than this ...
    stop_rotation: float = 1e-5          # rad: ... and rotates less than this
    strides: tuple = (4, 2, 1)           # px: pixel stride of the points used per level, finest first (1 = all);
    #   full resolution: every 4th row/column (was 2: ~14% more time per frame; same ATE on the 150-frame sims,
    #   recon RMSE equal on 4 motions, 0.34 vs 0.29 mm on zoom_in with stereo depth)
    icp_max_distance: float = 0.005      # m: projective correspondence rejected beyond this point distance
    icp_max_angle: float = 0.6           # rad: correspondence rejected beyond this normal angle
    huber_k: float = 1.345               # Huber threshold on whitened residuals
    constant_velocity: bool = True       # start Gauss-Newton from the last relative motion (else identity)
    # --- tracking failure detection ---
    min_valid_fraction: float = 0.05     # fraction of pixels with valid depth needed to process a frame
    min_inlier_fraction: float = 0.25    # lost if fewer of the valid pixels have geometric correspondences
    max_residual: float = 0.003          # m: lost if the robust std (1.4826 MAD) of the inliers' point-to-plane
                                         # residuals exceeds this
    max_translation: float = 0.02        # m: lost if one frame moves further than this (pose jump), whatever the
                                         # stamp gap ...
    max_rotation: float = 0.35           # rad: ... or rotates more than this
    max_speed: float = 0.3               # m/s: ... and, per stamp gap dt since the last tracked frame, lost beyond
                                         # max_speed * dt (0.3 m/s x 1/15 s = max_translation at 15 fps)
    max_angular_speed: float = 5.25      # rad/s: ... or beyond max_angular_speed * dt
    max_gap: float = 0.5                 # s: a stamp gap since the last tracked frame longer than this and than
                                         # gap_factor x the median gap of the last 10 tracked frames (or any lost /
                                         # depth-less frame in between) is a "gap": the motion prior is not
                                         # extrapolated beyond it and the pose after it is checked by relocalization
    gap_factor: float = 4.0              # ... (a slow stream, e.g. 1 frame/s, is not one gap after another)
    # --- consistency with the model (wrong convergence, not only divergence): the model rendered at the estimate ---
    check_stride: int = 4                # px: every this-th row/column of the frame is compared with the model
    min_model_overlap: float = 0.3       # lost if fewer of the frame's valid pixels see a model surfel
    check_depth_tolerance: float = 0.03  # relative depth difference |z_model - z|/z of a pixel agreeing with the model
    min_model_agreement: float = 0.5     # lost if fewer of the overlapping pixels agree in depth
    min_photo_ncc: float = 0.2           # lost if the normalised cross-correlation of the frame's high-passed
                                         # intensity with the model's (colour) over the agreeing pixels is lower (a
                                         # wrong alignment or a foreign scene decorrelates the texture; gain-invariant;
                                         # sim 320x256: 0.87 at the true pose, 0.25 at 0.5 mm or 1 deg off, ~0 foreign)
    photo_ncc_ratio: float = 0.5         # ... or lower than this times the median of the last 10 tracked frames' (the
                                         # level at the true pose depends on texture, resolution and noise)
    min_sharpness_ratio: float = 0.5     # lost ("image blurred") if the frame's high-passed contrast relative to the
                                         # model's (same pixels) is below this times its median over the last 10
                                         # tracked frames (sim: 0.64-0.70 sharp, 0.17 under a sigma-4 px blur): a blur
                                         # burst's depth and texture are not fused
    check_highpass: float = 0.008        # sigma of the Gaussian local mean removed before that correlation, as a
                                         # fraction of the image width (2.6 px at 320, 5.1 px at 640)
    min_condition: float = 1e-6          # lost if the odometry's 6x6 system (rotations scaled by the median depth)
                                         # has a smallest/largest eigenvalue ratio below this (a degenerate fit)
    restart_within: int = 5              # frames: while the map holds at most this many tracked frames, a frame that
                                         # cannot be tracked restarts the map on itself (reported "initialised: map
                                         # restarted") instead of relocalizing: so young a map has little to relocalize
                                         # against, and a live stream's first frames follow its longest pauses (0 = never)
    # --- relocalization (lapnav.fusion.relocalization) against the keyframes of the map built so far ---
    relocalize: bool = True              # relocalize while lost and check the first pose after a gap; false = a
                                         # lost tracker only resumes by odometry against the last good frame
    gap_requires_relocalization: bool = True  # after a gap, odometry is accepted only when relocalization confirms
                                         # it (false: accepted when it passes the checks above)
    reloc_keyframe_translation: float = 0.003  # m: a fused frame this far from every relocalization keyframe ...
    reloc_keyframe_rotation: float = 0.09      # rad: ... or turned this much (~5 deg) joins the database
    reloc_max_keyframes: int = 0         # keep at most this many relocalization keyframes (0 = unlimited)
    reloc_period: int = 1                # while lost, relocalize every this-many frames
    reloc_agree_translation: float = 0.002  # m: after a gap, odometry and relocalization agree within this ...
    reloc_agree_rotation: float = 0.035  # rad: ... and this (2 deg); otherwise the relocalized pose is verified
    reloc_max_correction: float = 0.003  # m: the ICP refinement of a relocalized pose may move it at most this far
    # --- association and fusion (paper Algorithm 1, Eqs. 15-19) ---
    gamma_depth: float = 0.05            # relative depth difference |dz|/z below which a model surfel may match
    gamma_theta: float = 0.5             # rad: normal angle below which a model surfel may match
    confidence_stable: float = 5.0       # surfels with confidence >= this are "stable" (exported, kept); was 2.0:
                                         # real-texture follow flight, map points > 2 mm off 1.04 % -> 0.38 %,
                                         # RMSE 0.54 -> 0.33 mm, ATE equal (README "Figures")
    unstable_window: int = 20            # frames: unstable surfels older than this (since creation) are removed
    free_space: bool = True              # a model surfel seen in front of the measured surface (farther than the
                                         # depth gate, the ray passed through it) loses the measurement's confidence;
                                         # with none left, or unstable and older than unstable_window, it is removed
    prune_period: int = 5                # frames between removals of unstable surfels (compaction costs O(N) of
                                         # the working set below)
    # --- active / inactive window (ElasticFusion): bounded per-frame cost over a whole procedure ---
    active_window: int = 200             # frames: only surfels updated within the last this-many fused frames are
                                         # ACTIVE (rendered for the prediction and the model checks, tracked against,
                                         # fused into, pruned); older ones are INACTIVE (kept: exported, in the saved
                                         # map, relocalization keyframes) and re-activated when the camera comes back
                                         # (loop-closure check below, or a relocalized pose); 0 = every surfel active
                                         # (the whole map rendered every frame: cost grows with the map)
    reactivate_agreement: float = 0.5    # a revisit: the inactive surfels rendered at the tracked pose where the
                                         # active model shows nothing are re-activated (the frame fuses into them,
                                         # no duplicate surface) when at least this share of them agree with the
                                         # frame (depth within gamma_depth, normal within gamma_theta); only the
                                         # agreeing ones are (a misaligned old surface stays inactive)
    # --- keyframes for localization ---
    keyframe_translation: float = 0.001  # m: a tracked frame this far from every keyframe is kept (a revisit adds none)
    keyframe_rotation: float = 0.0175    # rad (1 deg): ... or rotated this much
    max_keyframes: int = 0               # keep at most this many keyframes (0 = unlimited; the oldest go first)
    # --- working resolution (lapnav.working_resolution) ---
    working_width: int = 320             # px: frames >= 2x this wide are fused decimated by k = width // this
                                         # (640 -> 320, 1280 -> 320; 0 = never); poses and map stay metric, same frame.
                                         # 320 measured (bench_live, README): fusion ~4x cheaper, so the live graph
                                         # keeps the camera's rate on 2 cores; lock-step ATE 1.2-1.35x of fusing at
                                         # 640 (0.12-0.14 against 0.10 mm), reconstruction RMSE the same

    def __post_init__(self):
        if self.working_width < 0:
            raise ValueError(f"working_width must be >= 0 px (0 = never decimate), got {self.working_width}")
        self.iterations = tuple(int(i) for i in self.iterations)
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
        if self.restart_within < 0:
            raise ValueError(f"restart_within must be >= 0 frames, got {self.restart_within}")
        if self.active_window < 0 or not 0.0 <= self.reactivate_agreement <= 1.0:
            raise ValueError("active_window must be >= 0 frames and reactivate_agreement within [0, 1]")
        if self.check_stride < 1 or self.reloc_period < 1:
            raise ValueError("check_stride and reloc_period must be >= 1")
        if len(self.strides) < self.pyramid_levels or min(self.strides) < 1:
            raise ValueError("strides needs one stride >= 1 per pyramid level (finest first)")
