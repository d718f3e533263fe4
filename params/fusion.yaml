# fusion_node: surfel fusion with ICP + photometric odometry (paper Sec. II-C).
# Units: metres, radians, frames (= processed frames).
# Generated from lapnav.fusion.config.FusionConfig and lapnav_ros.node_params.FusionNodeConfig
# by `python -m lapnav_ros.params_doc`: edit the fields there, not this file. The values are the defaults;
# a params file of your own (--params-file, run-bag --params DIR) may list only the keys it changes.
/**/fusion_node:
  ros__parameters:
    device: "cpu"                        # torch device of the per-pixel work: cpu, cuda, cuda:0
    cpu_threads: 1                       # torch intra-op threads while fusing on CPU, restored after each frame; 0 = leave torch's setting (1 is fastest on a shared/busy CPU)
    compiled: true                       # CPU only: rendering, association/fusion and odometry sums as compiled numba loops; false = torch ops as on a GPU (slower on a CPU, same results to float rounding)
    min_depth: 0.01                      # m: depths below are invalid
    max_depth: 0.3                       # m: depths above are invalid
    # --- new surfels (paper Eqs. 6-8) ---
    confidence_sigma: 0.6                # sigma of the Gaussian of the pixel's normalised distance from the principal point
    max_depth_jump: 0.05                 # relative depth step |dz|/z between neighbours above which a pixel gets no normal
    normal_radius: 2                     # px: normals from central differences over +-this
    normal_smoothing: 5                  # px: normals from the depth box-smoothed over +-this; 0 = raw depth
    min_normal_z: 0.2                    # floor of |n_z| in the radius r = D*sqrt(2)/(f*|n_z|)
    # --- odometry (paper Eqs. 9-11) ---
    w_photo: 1.0                         # weight of the photometric term against the geometric one, both whitened by their robust scale (range 0.0..10.0)
    pyramid_levels: 3                    # coarse-to-fine levels, level 0 = full resolution
    iterations: [2, 3, 5]                # Gauss-Newton iterations (at most) per level, finest first
    stop_translation: 1.0e-6             # m: a level stops when an update moves less than this ...
    stop_rotation: 1.0e-5                # rad: ... and rotates less than this
    strides: [4, 2, 1]                   # px: pixel stride of the points used per level, finest first; 1 = all
    icp_max_distance: 0.005              # m: projective ICP pairs farther apart are rejected
    icp_max_angle: 0.6                   # rad: ICP pairs whose normals differ more are rejected
    huber_k: 1.345                       # Huber threshold on whitened residuals
    constant_velocity: true              # start Gauss-Newton from the last relative motion, else identity
    # --- tracking failure detection ---
    min_valid_fraction: 0.05             # fraction of pixels with valid depth needed to process a frame, else "skipped" (range 0.0..1.0)
    min_inlier_fraction: 0.25            # "lost" when fewer valid pixels than this fraction have ICP correspondences (range 0.0..1.0)
    max_residual: 0.003                  # m: "lost" when the robust std (1.4826 MAD) of the inliers' point-to-plane residuals exceeds this
    max_translation: 0.02                # m: "lost" when one frame moves further (pose jump), whatever the stamp gap (range 0.0001..1.0)
    max_rotation: 0.35                   # rad: "lost" when one frame rotates more (pose jump) (range 0.001..3.1416)
    max_speed: 0.3                       # m/s: ... and "lost" beyond max_speed x the stamp gap since the last tracked frame (0.3 m/s x 1/15 s = max_translation at 15 fps)
    max_angular_speed: 5.25              # rad/s: ... or beyond max_angular_speed x the stamp gap
    max_gap: 0.5                         # s: a stamp gap longer than this and than gap_factor x the recent median gap, or any lost/depth-less frame, is a "gap": the motion prior is not extrapolated further and the pose after it must be confirmed by relocalization
    gap_factor: 4.0                      # ... times the median stamp gap of the last 10 tracked frames (a slow stream, e.g. 1 frame/s, is not one gap after another)
    # --- consistency with the model rendered at the estimate (wrong convergence, not only divergence) ---
    check_stride: 4                      # px: every this-th row/column is compared with the model
    min_model_overlap: 0.3               # "lost" when fewer of the frame's valid pixels see a model surfel (range 0.0..1.0)
    check_depth_tolerance: 0.03          # relative depth difference |z_model - z|/z of a pixel that agrees with the model
    min_model_agreement: 0.5             # "lost" when fewer of the overlapping pixels agree in depth (range 0.0..1.0)
    min_photo_ncc: 0.2                   # "lost" when the normalised cross-correlation of the frame's high-passed intensity with the model's (colour) over the agreeing pixels is lower (a wrong alignment or a foreign scene decorrelates the texture; gain-invariant) ... (range -1.0..1.0)
    photo_ncc_ratio: 0.5                 # ... or lower than this x its median over the last 10 tracked frames (the level at the true pose depends on texture, resolution and noise) (range 0.0..1.0)
    check_highlight_rise: 0.05           # a texture correlation below those limits is judged again without the frame's specular highlights (high-passed intensity this far above its local mean, 0..1 grey, and their 8 neighbours: the glitter of wet tissue, which moves with the viewpoint): it passes when it then reaches the limit and peaks at the pose (texture_peak); 0 = off (range 0.0..1.0)
    check_peak_margin: 0.02              # ... peaks: the model shifted by ~0.8 and ~1.6 high-pass sigmas around the pose correlates at least this much less (a pose 0.5 mm or more off peaks at a shift) (range 0.0..1.0)
    check_peak_reject: 0.05              # "lost" (texture peaks off the pose) when, without highlights, the model shifted by ~1.6 high-pass sigmas correlates this much more than at the pose, whatever the correlation's level: a pose ~1 sigma or more off (with instruments over smooth tissue a pose 1 mm or 0.5 deg off kept ~0.8 of the right pose's correlation); 0 = off (needs check_highlight_rise > 0) (range 0.0..1.0)
    min_sharpness_ratio: 0.5             # "lost" (image blurred) when the frame's high-passed contrast relative to the model's (same pixels) is below this x its median over the last 10 tracked frames: a blur burst's depth and texture are not fused
    min_detail_ratio: 0.7                # "lost" (image degraded: blur, defocus, smoke) when the frame's fine detail (finest Laplacian-pyramid band over the next, lapnav.fusion.image_quality; the frame alone, gain- and nearly scale-invariant) is below this x its median over the last 10 tracked frames; judged before tracking, so a degraded frame is neither tracked nor fused; 0 = off (range 0.0..1.0)
    detail_rebase_after: 30              # frames: after this many degraded frames in a row the change is taken as lasting, not a burst: the reference is dropped and the next frame is judged by the other checks (after that gap relocalization confirms it)
    check_highpass: 0.008                # sigma of the Gaussian local mean removed before that correlation, fraction of the image width (2.6 px at 320, 5.1 px at 640)
    min_condition: 1.0e-6                # "lost" when the odometry system's smallest/largest eigenvalue ratio (rotations scaled by the median depth) is lower (a degenerate fit)
    restart_within: 5                    # frames: while the map holds at most this many tracked frames, a frame that cannot be tracked after a gap (or before a frame rate is known) restarts the map on itself ("initialised: map restarted") unless relocalization against the map's first keyframes finds and verifies its pose: a live stream's first frames follow its longest pauses; a frame of a steady stream that does not fit is lost as always; 0 = never
    young_confirm_motion: 0.06           # a frame of such a young map tracked without a velocity (a map's second frame) that moved more than this from the last one (translation over the scene's median depth plus rotation in rad, ~ the image shift over the focal length) takes the pose relocalization finds and verifies there instead of the odometry's: from a pose without velocity the odometry can settle in a wrong minimum beyond ~0.1 (docs/figures.md); 0 = never
    # --- relocalization against the keyframes of the map built so far ---
    relocalize: true                     # relocalize while lost and confirm the first pose after a gap; false = resume only by odometry against the last good frame
    gap_requires_relocalization: true    # after a gap accept odometry only when relocalization confirms it; false = when it passes the checks
    reloc_keyframe_translation: 0.003    # m: a fused frame this far from every relocalization keyframe joins the database
    reloc_keyframe_rotation: 0.09        # rad: ... or turned this much (~5 deg)
    reloc_keyframes_background: true     # extract a new relocalization keyframe's features on a background thread (the frame's pose is not held up; queries wait for it, so results are the same as inline)
    reloc_max_keyframes: 0               # at most this many relocalization keyframes, oldest dropped first; 0 = unlimited
    reloc_period: 1                      # while lost, relocalize every this-many frames
    reloc_agree_translation: 0.002       # m: after a gap odometry must agree with relocalization within this ...
    reloc_agree_rotation: 0.035          # rad: ... and this (2 deg); otherwise the relocalized pose is verified
    reloc_max_correction: 0.003          # m: ICP may move a relocalized pose at most this far while verifying it
    new_segment_after: 1.0               # s: map segments (lapnav.fusion.segments): once tracking has been lost this long (stamps, from the first frame relocalization failed on) with relocalization failing on every try (at least new_segment_frames of them), the map is kept as a segment and a new one (frame map_<k>) starts on the frame; a young map restarts instead (restart_within); needs relocalize; 0 = off (lost until relocalized; measured: bench/bench_segments.py) (range 0.0..3600.0)
    new_segment_frames: 5                # frames: ... and relocalization failed on at least this many frames (range 1..100000)
    segment_verify_frames: 3             # frames: a new segment's start is verified once this many frames after it were tracked by odometry in it (its poses count as tracked from then on) (range 1..1000)
    segment_reloc_period: 5              # frames: in a newer segment, relocalize every this-many tracked frames in the older segments (verified as relocalization is); a match merges the newer segment into the older one (range 1..100000)
    # --- association and fusion (paper Algorithm 1, Eqs. 12-19) ---
    gamma_depth: 0.05                    # RELATIVE depth difference |z_model - z|/z below which a model surfel may match (paper 0.05)
    gamma_theta: 0.5                     # rad: normal angle below which a model surfel may match (paper 0.5)
    confidence_stable: 5.0               # confidence from which a surfel is stable: exported, preferred in rendering; a new surfel starts at radial weight x depth confidence (<= 1)
    unstable_window: 20                  # frames: surfels still unstable this long after creation are removed
    free_space: true                     # a surfel seen in front of the measured surface (beyond the depth gate, the ray passed through it) loses the measurement's confidence; with none left, or unstable and older than unstable_window, it is removed
    prune_period: 5                      # frames between removals of unstable surfels (compaction costs O(N) of the working set below)
    # --- active / inactive window (ElasticFusion): bounded per-frame cost over a whole procedure ---
    active_window: 200                   # frames: only surfels updated within the last this-many fused frames are ACTIVE (rendered for the prediction and the model checks, tracked against, fused into, pruned); older ones are INACTIVE (kept: exported, in the saved map, relocalization keyframes) and re-activated when the camera comes back (revisit check below, or a relocalized pose); 0 = every surfel active (the whole map rendered every frame)
    reactivate_agreement: 0.5            # a revisit: the inactive surfels rendered at the tracked pose where the active model shows nothing are re-activated (the frame fuses into them, no duplicate surface) when at least this share of them agree with the frame (depth within gamma_depth, normal within gamma_theta); only the agreeing ones are (range 0.0..1.0)
    # --- image-only tracking (lapnav.fusion.image_tracking) ---
    image_max_age: 0.5                   # s: an image without depth (Fusion.track_image: the live graph's images between depth maps) is tracked photometrically against the last fused frame only while that frame is at most this old (stamp time); older: no pose until depth comes
    image_band: 0.05                     # images are aligned minus their local mean over this fraction of the width (shading, light fall-off and vignetting change with the camera's motion, texture does not); each level is divided by its contrast (std: exposure and gain changes); 0 = minus the mean only
    image_coarse_band: 0.5               # ... at the coarsest level, over this fraction of its width (wider: its coarse structure gives the basin of convergence; minus the light's fall-off over the view, which moves with the camera); 0 = minus the mean only (figures: docs/figures.md, bench/bench_image_basin.py)
    image_iterations: [3, 5, 8]          # Gauss-Newton iterations (at most) per level, finest first
    image_min_overlap: 0.5               # not tracked when fewer of the last fused frame's model points land in the image (range 0.0..1.0)
    image_max_motion: 0.1                # not tracked when the image is predicted (or fitted) further from the last fused frame than this: its translation over the scene's median depth plus its rotation (rad), ~ the image shift over the focal length; the fit's basin of convergence (figures: docs/figures.md, bench/bench_image_basin.py)
    image_max_correction: 0.005          # m: not tracked when the fit moves the pose further than this from its prediction (the depth odometry's velocity from the last fused frame; an accelerating camera is 2-3 mm off it after 0.3 s): a refinement, not a search
    image_min_ncc: 0.7                   # not tracked when the high-passed intensities of image and last fused frame correlate less at the estimate (NCC) ... (range -1.0..1.0)
    image_ncc_ratio: 0.85                # ... or less than this x its median over the last 10 image-tracked frames (range 0.0..1.0)
    # --- keyframes kept for localization ---
    keyframe_translation: 0.001          # m: a tracked frame this far from every keyframe becomes a keyframe (a revisit adds none)
    keyframe_rotation: 0.0175            # rad: ... or rotated this much (1 deg)
    keyframe_revisit_after: 10.0         # s: keyframes older than this (stamp time) are near a frame within keyframe_revisit_scale x the spacing above: a camera that comes back over mapped tissue with its pose a few mm off (drift, relocalization) adds no second set of keyframes beside the first; 0 = the fine spacing for every keyframe
    keyframe_revisit_scale: 3.0          # the spacing factor for old keyframes (and for a merged segment's) (range 1.0..100.0)
    max_keyframes: 0                     # keep at most this many keyframes, oldest dropped first; 0 = unlimited
    keyframe_width: 320                  # px: keyframe images (the map's, for localization) are the frames as fusion receives them, decimated by k = width // this when >= 2x this wide (0 = never), independent of working_width
    # --- a still camera reports a still pose (lapnav.fusion.stillness) ---
    hold_window: 1.0                     # s: the reported pose is held still (at the poses' mean) once every tracked pose of this long lies within hold_radius and hold_angle of their mean; an estimate beyond them drags the held pose along, and the hold is released when the estimates move more than twice them within this long: a still camera reports no motion from noise or breathing; 0 = every estimate reported as it is (range 0.0..60.0)
    hold_radius: 0.00025                 # m: ... within this distance (also the most a reported pose is ever moved from the estimate; cameras faster than 2 x this / hold_window are never held) (range 0.0..0.01)
    hold_angle: 0.15                     # deg: ... and this angle (range 0.0..5.0)
    # --- deforming tissue: embedded deformation graph (lapnav.fusion.deformation) ---
    deform: false                        # estimate a non-rigid deformation of the map with the camera pose every frame: the pose is the camera relative to the map's rest shape, the map is kept in its rest shape (localization), surfel_arrays and /lapnav/surfels give the current surface; false = rigid
    deform_node_spacing: 0.006           # m: spacing of the graph's nodes over the map
    deform_max_nodes: 600                # at most this many nodes (none is added beyond: tissue seen later moves with its nearest nodes)
    deform_neighbours: 4                 # nodes that move a point (Gaussian weights of sigma = the spacing)
    deform_smoothness: 0.03              # weight of the as-rigid-as-possible term (neighbouring nodes move alike) against the data
    deform_temporal: 0.01                # weight of the temporal term (a node's displacement against its last)
    deform_direction: "mean_normal"      # the nodes move along the map's mean normal (one direction, as the tissue's bulk motion: the tangential part of a displacement is then not free) or along their own smoothed normals (one of mean_normal, normal)
    deform_stride: 4                     # px: pixel stride of the frame points that estimate the deformation
    deform_max_residual: 0.006           # m: points farther from the model along its normal are ignored
    deform_refine_pose: true             # after the deformation, run the odometry again against it
    # --- working resolution (lapnav.working_resolution) ---
    working_width: 320                   # px: frames >= 2x this wide are fused decimated by k = width // this (640 -> 320, 1280 -> 320), 0 = never; poses and map stay metric in the input camera's frame (speed and accuracy against 640: docs/figures.md, bench_live)
    # --- node (lapnav_ros.node_params.FusionNodeConfig) ---
    map_dir: "map"                       # directory /lapnav/save_map and autosave write (atomically)
    autosave_period: 30.0                # s: between autosaves of a changed map, 0 = off
    autosave_nice: 19                    # niceness added to the autosave writer's thread (Linux, per thread): it builds the localization database (~0.2-0.3 s of CPU per new keyframe), so where the CPU is short the tracking threads get it first and an autosave takes longer (a /lapnav/save_map or the final save that comes meanwhile waits for it); the thread that builds the /lapnav/surfels clouds gets it too; 0 = the node's priority (range 0..19)
    pose_timeout: 1.0                    # s: /diagnostics: WARN when images arrive but no pose came for this long, ERROR after twice this, with the reason (no depth for N s, the tracker's reason); 0 = off
    time_jump_reset: 1.0                 # s: a depth frame stamped this much before the last one (a replay started again, a restarted clock) resets the time-dependent state as tf2 does: the map is kept, the tracker relocalizes in it, poses start again from the new stamps; 0 = never (such frames are dropped as stale)
    continue_map: true                   # a map already in map_dir (a restarted node) is continued: loaded, the camera relocalized in it, fused into; false, or a map of another camera: a new map, the old one copied to map_dir-previous-<time> before the first save. A save never replaces a larger map without keeping it (see map_shrink_kept)
    map_shrink_kept: 0.02                # a save of this node's own map (continued or written by it, not reset since) smaller than the map on disk by more than this fraction keeps the one on disk first (map_dir-previous-<time>); a smaller shrink (the pruning of outliers between autosaves) replaces it. A map this node did not write, or wrote before a /lapnav/reset, is always kept (range 0.0..1.0)
    surfels_period: 2.0                  # s: between /lapnav/surfels clouds (only while subscribed), 0 = off
    surfels_min_confidence: 0.0          # publish only surfels at least this confident, 0 = all
    sync_slop: 0.0                       # s: max stamp difference between depth and image, 0 = equal
    sync_window: 2.0                     # s: an image waits this long (stamp time) for its depth, however late
    track_images: true                   # pose every rectified image at once from the image alone (photometric alignment against the last fused frame, checked: lapnav.fusion.image_tracking) instead of waiting for its depth; its depth, when it comes, is fused (the path gets that pose); /lapnav/pose carries each stamp once, in stamp order; false = a pose only for frames with depth (run-bag --live lock-step: every frame gets depth)
    use_confidence: true                 # fuse each depth with its stereo/confidence (32FC1 [0, 1], same stamp) when a confidence publisher exists (depth_node); a depth source without one is fused on its own
    path_period: 0.5                     # s: /lapnav/path (the whole trajectory) is published at most this often
    path_max_poses: 2000                 # /lapnav/path keeps at most this many poses: beyond it every second one of the older half is dropped (the whole trajectory, ever coarser in its past), so memory and message size stay bounded over an operation; 0 = every pose
    diagnostics_period: 1.0              # s: between /diagnostics messages, 0 = off
    opencv_threads: 1                    # OpenCV worker threads of this process, 0 = OpenCV's default (one per core); its calls here are small (320x256 pyramids, filters): with a second thread the node took more CPU in every run measured, at the same latency within the noise (docs/figures.md, Live graph)
    # --- TF (REP 105; frames of the rectified pair) ---
    publish_tf: true                     # /tf map_frame -> camera_frame per pose (its stamp); /tf_static camera_frame -> right_camera_frame and world_frame -> map_frame
    map_frame: "map"                     # frame of the map, poses, path and surfels
    camera_frame: "left_camera_optical_frame" # left rectified optical frame, child of map_frame
    right_camera_frame: "right_camera_optical_frame" # right rectified optical frame: camera_frame + baseline along x
    world_frame: "world"                 # parent frame of world_to_map
    world_to_map: ""                     # pose of map_frame in world_frame, "x y z qx qy qz qw" (m); "" = unknown: not sent
    camera_change_messages: 5            # a changed left camera_info is used (and a new map started, the previous one saved under its own name) only after this many consecutive identical messages; malformed ones are dropped
    save_database: true                  # build the localization database (params/localization.yaml) into every saved map, so loading never writes
    # --- instruments (CONTRACT 5) ---
    instrument_mask_topic: ""            # the instrument masks fused frames and image-only poses ignore (mono8, nonzero = instrument, the frame's stamp, its size or an integer multiple): "" = stereo/instrument_mask (depth_node's), a topic = that one instead (relative to the namespace; e.g. a segmentation node's, or /ground_truth/instrument_mask replayed). Rule: until a mask stream is seen (a mask message arrived or the topic has a publisher) frames are used without a mask; from then on every depth frame and image needs the well-formed mask of its stamp, waited for up to 0.5 s: without one (none came, wrong size or encoding: the mask is dropped as invalid) the depth frame is dropped as no_mask and the image is not posed (image_untracked), since an instrument fused as tissue is worse than a missing frame
