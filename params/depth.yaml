# depth_node: rectified pair -> disparity, depth (32FC1 m), confidence, points
# Generated from lapnav.stereo.config.DepthConfig and lapnav_ros.node_params.DepthNodeConfig
# by `python -m lapnav_ros.params_doc`: edit the fields there, not this file. The values are the defaults;
# a params file of your own (--params-file, run-bag --params DIR) may list only the keys it changes.
/**/depth_node:
  ros__parameters:
    backend: "sgbm"                 # disparity backend: sgbm (OpenCV, CPU) | dis (DIS optical flow checked against a half-size sgbm, lapnav.stereo.dis: less CPU) | temporal (the last frame's depth refined, checked against a half-size sgbm, a full sgbm search every temporal_refresh frames, lapnav.stereo.temporal: about half the CPU on a stream) | sgbm_refine (tuned sgbm + a small learned refinement, lapnav.stereo.refine) | hsm (learned network)
    device: "cpu"                   # torch device of learned backends: cpu, cuda, cuda:0
    min_depth: 0.02                 # m: nearest depth searched, sets the largest disparity f*B/min_depth
    max_depth: 0.2                  # m: farthest depth searched, sets the smallest disparity f*B/max_depth
    working_width: 640              # px: pairs >= 2x this wide are matched decimated by k = width // this (1280 -> 640), the result upsampled back (nearest), 0 = never
    # --- confidence of the depth (lapnav.stereo.confidence) ---
    min_confidence: 0.6             # depth and disparity are NaN where the published confidence (lapnav.stereo.confidence) is below this; 0 = keep every answer (what each level drops: docs/figures.md, bench_depth --flights)
    edge_jump: 2.0                  # px: neighbouring disparities differing by more than this mark a depth edge
    edge_band: 8.0                  # px: confidence scaled by min(1, distance to a depth edge / this), 0 = off
    dark_level: 8.0                 # grey levels: confidence 0 where the 7x7 mean grey is below this (unlit, black: the matcher answers there confidently and wrongly)
    bright_level: 250.0             # grey levels: confidence 0 where the 7x7 mean grey is above this (saturated, specular); dark_level 0 and bright_level 255 turn the check off
    min_zncc: 0.3                   # answers whose 5x5 ZNCC at half resolution (left window against the right window at the answered disparity) is below this get confidence 0; -1 = off (range -1.0..1.0)
    # --- tracked disparity search window ---
    search_track: true              # search each frame over the disparities the last frames saw (+ search_margin) instead of the whole [min_depth, max_depth] range; answers at a narrowed bound are left out (lapnav.stereo.search_window)
    search_margin: 8.0              # px: the window extends this far beyond the last frame's confident answers
    search_refresh: 30              # frames: every this-th frame searches the whole range; 0 = only when needed
    search_edge_share: 0.005        # share of the answers left out at a narrowed bound or by the photo-consistency check above which the frame is matched again over the whole range (range 0.0..1.0)
    # --- sgbm backend ---
    sgbm_block_size: 5              # px: odd matching block size
    sgbm_p1: 600                    # OpenCV P1, penalty of a 1 px disparity step; 8*channels*block^2
    sgbm_p2: 2400                   # OpenCV P2, penalty of larger steps; 32*channels*block^2
    sgbm_uniqueness: 5              # %: margin by which the best cost must beat the second best
    sgbm_speckle_window: 100        # px: connected blobs smaller than this are removed as speckles
    sgbm_speckle_range: 2           # px: disparity variation allowed inside one blob
    sgbm_lr_max_diff: 1             # px: left-right consistency tolerance, -1 disables the check
    sgbm_fill_holes: true           # fill holes edge-aware after the checks
    sgbm_mode: "3way"               # OpenCV SGBM mode: sgbm (5 paths, one pass) | 3way (fast, 8 directions) | hh (full two-pass, 8 paths, slow) | hh4 (full two-pass, 4 paths) (one of sgbm, 3way, hh, hh4)
    sgbm_color: true                # match on the three colour channels; false = on grey
    sgbm_pad_left: true             # pad left by the largest disparity so the left band of width d_max (which OpenCV leaves empty) gets matched
    sgbm_max_width: 0               # px: wider images are matched downscaled to this width and the disparity upsampled (0 = never)
    sgbm_smooth_range: 2.0          # px: range sigma of the edge-preserving (bilateral, 5x5) smoothing of the final disparity, which evens out SGBM's sub-pixel staircase, 0 = off
    sgbm_compiled: true             # answer checks, confidence and row fill as compiled (numba) loops; false = the NumPy/OpenCV reference, same results to float rounding
    sgbm_debias: true               # remove SGBM's sub-pixel "pixel locking" bias, calibrated per frame by a sampled Lucas-Kanade pass (lapnav.stereo.subpixel)
    debias_step: 5                  # px: Lucas-Kanade samples on every this-th row and column
    debias_window: 7                # px: odd side of their matching window
    debias_refresh: 1               # frames: calibrate the bias curve on every this-th frame of a stream and correct the frames in between with the last one (1 = every frame)
    debias_field: 1.0               # also subtract the error the Lucas-Kanade samples still see after the curve, smoothed over this many sample steps (lapnav.stereo.subpixel.residual_field: SGBM's low-frequency error on curved tissue, which fusion cannot average away); 0 = the curve only
    fill_max_jump: 1.0              # px: a hole between two sides that differ by more than this is a depth edge and takes the farther (smaller-disparity) side; otherwise it is interpolated
    fill_max_hole: 0                # px: pixels farther than this from an answer stay NaN, 0 = fill all
    fill_confidence: 0.5            # confidence of a filled pixel next to an answered one, in [0, 1] (decays with distance)
    fill_confidence_scale: 8.0      # px: distance over which a filled pixel's confidence falls by 1/e
    # --- sgbm_refine backend ---
    refine_weights: ""              # sgbm_refine weights; "" = the model shipped in lapnav/weights/ (trained on procedural scenes only; fine-tune on your own frames with lapnav train-depth --model sgbm_refine --mode unsupervised)
    # --- hsm backend ---
    hsm_weights: ""                 # checkpoint path; "" = the model shipped in lapnav/weights/
    hsm_width: 0.5                  # width multiplier of a network built without weights; a loaded checkpoint keeps its own architecture (shipped model: 0.5; full HSM = 1.0, GPU)
    hsm_max_disparity: 0            # px: largest disparity of the cost volume, 0 = from camera and min_depth
    hsm_input_scale: 1.0            # images resized by this before the network, disparity rescaled back
    # --- dis backend ---
    dis_prior: "sgbm"               # sgbm | none; sgbm: the flow is checked against (and falls back to) the sgbm matcher run on the pair downscaled by dis_prior_scale, whose holes and depth edges it keeps; none: the flow alone, with its own confidence (dis_max_vertical, dis_max_range; use search_track: false with it) (one of sgbm, none)
    dis_prior_scale: 2              # the prior is matched on the pair downscaled by this (range 1..8)
    dis_agree_tol: 1.0              # px: the flow's disparity is kept where it lies within this of the prior's, the prior's answer elsewhere; 0 = no flow (the prior alone, refined: coarse-to-fine SGBM) (range 0.0..64.0)
    dis_edge_band: 8.0              # px: confidence scaled by min(1, distance to a depth edge of the prior / this) (edge: neighbours differing by more than edge_jump), 0 = off (range 0.0..64.0)
    dis_preset: "fast"              # ultrafast | fast | medium: the OpenCV DIS preset the dis_* flow settings below override (one of ultrafast, fast, medium)
    dis_finest_scale: 1             # finest pyramid level of the flow (0 = full resolution, 1 = half, ...) (range 0..6)
    dis_patch_size: 8               # px: side of the flow's matching patches (range 4..64)
    dis_patch_stride: 4             # px: distance between neighbouring patches (range 1..64)
    dis_gd_iterations: 8            # gradient-descent iterations per patch and level (range 1..256)
    dis_vr_iterations: 0            # variational refinement iterations per level of the flow (0 = none) (range 0..100)
    dis_refine_iterations: 1        # dense 1-D Lucas-Kanade steps at full resolution after the flow (0 = none) (range 0..10)
    dis_refine_window: 7            # px: odd side of their box windows (range 3..63)
    dis_refine_sigma: 2.0           # px: Gaussian smoothing of their window sums, 0 = the boxes alone (range 0.0..20.0)
    dis_max_vertical: 0.5           # px: dis_prior none: confidence 0.6 at this vertical flow (a rectified pair has none), 0 = no such factor (range 0.0..16.0)
    dis_max_range: 3.0              # px: dis_prior none: confidence 0.6 at this disparity range over 7x7 px (a smoothed-over depth edge), 0 = no such factor (range 0.0..64.0)
    # --- temporal backend ---
    temporal_refresh: 10            # frames: every this-th frame of a stream is searched in full (the sgbm backend); 0 = only when needed (range 0..10000)
    temporal_iterations: 1          # Lucas-Kanade steps from the previous frame's disparity (each moves an answer at most 1 px) (range 1..10)
    temporal_window: 7              # px: odd side of their box windows (range 3..63)
    temporal_sigma: 2.0             # px: Gaussian smoothing of their window sums, 0 = the boxes alone (range 0.0..20.0)
    temporal_velocity: true         # extrapolate the prior by the change between the last two frames' disparities (averaged over 15 px, at most temporal_band); false = the last frame's disparity as it was
    temporal_check_scale: 2         # every frame is also matched by the sgbm matcher on the pair downscaled by this (a coarse full search: new surfaces, moved depth edges); where the prior differs from it by more than temporal_agree_tol the fit starts from the coarse answer; 0 or 1 = no coarse search (range 0..8)
    temporal_agree_tol: 0.75        # px: the prior is kept where it lies within this of the coarse search's answer (range 0.0..64.0)
    temporal_pick: true             # where prior and coarse answer disagree, start from the one whose 5x5 grey SAD is smaller (the coarse search fattens depth edges by its block at half size); false = always the coarse answer
    temporal_coarse_holes: false    # the coarse search's holes (its left-right, uniqueness and speckle checks failed there) are holes of the answer too, as the full search's are
    temporal_fail_coarse: false     # a failed answer takes the coarse search's answer where it has one (instead of a hole)
    temporal_huber: 1.0             # grey levels: the fit weighs a pixel whose residual is further than this from its window's mean by this / its distance (Huber: a specular highlight, seen at different places by the two views, pulls less); 0 = plain least squares (range 0.0..255.0)
    temporal_band: 2.0              # px: an answer that moved further than this from its prior failed (a hole) (range 0.0..64.0)
    temporal_occlusion_tol: 0.0     # px: an answer fails as occluded when its right-image column lies more than this beyond the match of a pixel to its right (range -64.0..64.0)
    temporal_min_texture: 0.25      # grey levels^2: an answer whose fitting window has a smaller mean squared horizontal gradient is a hole (textureless: the fit cannot move it, so it would carry the prior over unchecked) (range 0.0..1000.0)
    temporal_max_fail: 0.05         # a frame where a larger share of the answers failed is searched in full instead (range 0.0..1.0)
    # --- node (lapnav_ros.node_params.DepthNodeConfig) ---
    sync_slop: 0.0                  # s: max stamp difference of a left/right pair, 0 = equal stamps
    sync_window: 1.0                # s: a left (right) image waits this long (stamp time) for its partner
    diagnostics_period: 1.0         # s: between /diagnostics messages, 0 = off
    opencv_threads: 2               # OpenCV worker threads of this process, 0 = OpenCV's default (one per core); depth is the graph's slowest stage, so it gets the second core (figures: docs/figures.md)
    workers: 1                      # pairs matched at once, each worker on the newest pair when it is free (more cores, a GPU backend); on 2 cores 2 workers gave more depth maps but fewer poses/s and more latency than 2 OpenCV threads (range 1..16)
    # --- instruments (CONTRACT 5) ---
    instrument_mask_topic: ""       # instrument mask source (sensor_msgs/Image mono8, nonzero = instrument, aligned with the rectified left image at its size or an integer multiple, the images' stamps; relative to the node's namespace), e.g. /ground_truth/instrument_mask replayed from a bag or a segmentation node's; each pair waits up to 0.5 s (after its depth is computed) for the mask of its stamp: masked pixels get NaN depth and confidence 0, and stereo/instrument_mask (mono8 255, the depth's header and size, a larger mask binned: a pixel is masked when any of its block is) is published with every such depth; a pair whose mask does not come (or is malformed) is published unmasked with no stereo/instrument_mask, counted as no_mask (invalid) on /diagnostics; "" = no mask source, nothing masked or published
    compute_instrument_mask: false  # compute an instrument mask of every pair on the CPU (lapnav.instruments: colour, highlights, nearness, the picture's border; ~3-4 ms at 640x512), in union with instrument_mask_topic's and static_mask; the tissue beside an instrument that the right view sees only behind it then gets NaN depth, confidence 0 (lapnav.instruments.occlusion, ~6 ms more per depth map with the right image's mask)
    static_mask: ""                 # a fixed mask image file (nonzero = ignore, the camera's size: a console's overlays, the scope's border): like an instrument in every pair (NaN depth, confidence 0), in stereo/instrument_mask with the instrument mask; "" = none
    detect_overlays: false          # find a console's or recorder's on-screen overlays (text, boxes, bars drawn at the same pixels of both views: zero disparity, hard edges; lapnav.instruments.overlay, ~1-2 ms per 640x512 pair) in every pair and mask them like an instrument, in union with the other masks
    nan_on_instruments: true        # masked pixels (instrument_mask_topic, compute_instrument_mask, static_mask) get NaN depth and confidence 0; false = their depth and confidence are published as measured and only stereo/instrument_mask flags them (fusion_node applies that mask either way; other consumers of stereo/depth must apply it)
