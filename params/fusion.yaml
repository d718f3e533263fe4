# Fusion stage (lapnav.fusion.FusionConfig): surfel fusion with ICP + photometric odometry (paper Sec. II-C).
# Units: metres, radians, frames (= processed frames). Defaults shown; every key is optional.
fusion_node:
  ros__parameters:
    device: "cpu"                # torch device of the per-pixel work: "cpu", "cuda", "cuda:0" (default "cpu")
    cpu_threads: 1               # torch intra-op threads while fusing on CPU, restored after each frame; 0 = leave torch's setting (default 1)
    compiled: true               # CPU only: rendering, association/fusion and odometry sums as compiled numba loops; false = torch ops as on a GPU (default true)
    min_depth: 0.01              # m: depths below are invalid (default 0.01)
    max_depth: 0.30              # m: depths above are invalid (default 0.30)
    # --- new surfels (paper Eqs. 10-12) ---
    confidence_sigma: 0.6        # sigma of the Gaussian of the pixel's normalised distance from the principal point (default 0.6)
    max_depth_jump: 0.05         # relative depth step |dz|/z between neighbours above which a pixel gets no normal (default 0.05)
    normal_radius: 2             # px: normals from central differences over +-this (default 2)
    normal_smoothing: 5          # px: normals from the depth box-smoothed over +-this; 0 = raw depth (default 5)
    min_normal_z: 0.2            # floor of |n_z| in the radius r = D*sqrt(2)/(f*|n_z|) (default 0.2)
    # --- odometry (paper Eqs. 12-14) ---
    w_photo: 1.0                 # weight of the photometric term against the geometric one, both whitened; range 0..10 (default 1.0)
    pyramid_levels: 3            # coarse-to-fine levels, level 0 = full resolution (default 3)
    iterations: [2, 3, 5]        # Gauss-Newton iterations (at most) per level, finest first (default [2, 3, 5])
    stop_translation: 1.0e-6     # m: a level stops when an update moves less than this ... (default 1e-6)
    stop_rotation: 1.0e-5        # rad: ... and rotates less than this (default 1e-5)
    strides: [4, 2, 1]           # px: pixel stride of the points used per level, finest first; 1 = all (default [4, 2, 1]; [2, 2, 1]: ~14% slower, same ATE)
    icp_max_distance: 0.005      # m: projective ICP pairs farther apart are rejected (default 0.005)
    icp_max_angle: 0.6           # rad: ICP pairs whose normals differ more are rejected (default 0.6)
    huber_k: 1.345               # Huber threshold on whitened residuals (default 1.345)
    constant_velocity: true      # start Gauss-Newton from the last relative motion, else identity (default true)
    # --- tracking failure detection ---
    min_valid_fraction: 0.05     # fraction of pixels with valid depth needed to process a frame, else "skipped" (default 0.05)
    min_inlier_fraction: 0.25    # "lost" when fewer valid pixels than this fraction have ICP correspondences (default 0.25)
    max_residual: 0.003          # m: "lost" when the robust std of the point-to-plane residuals exceeds this (default 0.003)
    max_translation: 0.02        # m: "lost" when one frame moves further (pose jump) (default 0.02)
    max_rotation: 0.35           # rad: "lost" when one frame rotates more (pose jump) (default 0.35)
    # --- association and fusion (paper Algorithm 1, Eqs. 15-19) ---
    gamma_depth: 0.05            # RELATIVE depth difference |z_model - z|/z below which a model surfel may match (paper 0.05)
    gamma_theta: 0.5             # rad: normal angle below which a model surfel may match (paper 0.5)
    confidence_stable: 5.0       # confidence from which a surfel is stable: exported, preferred in rendering; a new surfel starts at radial weight x depth confidence (<= 1) (default 5.0)
    unstable_window: 20          # frames: surfels still unstable this long after creation are removed (default 20)
    free_space: true             # a surfel seen in front of the measured surface (beyond the depth gate) loses the measurement's confidence; with none left, or unstable and old, it is removed (default true)
    prune_period: 5              # frames between removals of unstable surfels (default 5)
    # --- keyframes kept for localization ---
    keyframe_translation: 0.001  # m: a tracked frame this far from the last keyframe becomes a keyframe (default 0.001)
    keyframe_rotation: 0.0175    # rad: ... or rotated this much (1 deg) (default 0.0175)
    max_keyframes: 0             # keep at most this many keyframes, oldest dropped first; 0 = unlimited (default 0)
    # --- node (lapnav.node_params.FusionNodeConfig) ---
    map_dir: "map"                 # directory /lapnav/save_map and autosave write (atomically) (default "map")
    autosave_period: 30.0          # s between autosaves of a changed map, 0 = off (default 30.0)
    surfels_period: 2.0            # s between /lapnav/surfels clouds (only while subscribed), 0 = off (default 2.0)
    surfels_min_confidence: 0.0    # publish only surfels at least this confident, 0 = all (default 0.0)
    sync_slop: 0.0                 # s: max stamp difference between depth and image, 0 = equal (default 0.0)
