# rectify_node: raw stereo pair -> rectified pair (lapnav.stereo.rectify.RectifyConfig)
/**/rectify_node:
  ros__parameters:
    interpolation: linear   # remap interpolation: nearest | linear | cubic (default linear)
    cache_size: 4           # number of calibrations whose remap tables are kept in memory (default 4)
    # --- node (lapnav.node_params.StereoNodeConfig) ---
    sync_slop: 0.0          # s: max stamp difference of a left/right pair, 0 = equal stamps (default 0.0)
    sync_window: 1.0        # s (stamp time): a left (right) image waits this long for its partner (default 1.0)
    diagnostics_period: 1.0 # s between /diagnostics messages, 0 = off (default 1.0)
    opencv_threads: 1       # OpenCV worker threads of this process, 0 = OpenCV's default (one per core) (default 1)
