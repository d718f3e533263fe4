# lapnav run-bag: how a bag is split and fed. Stage parameters are in rectify.yaml, depth.yaml,
# fusion.yaml and localization.yaml, the same files the nodes read.
# Generated from lapnav.pipeline.PipelineConfig
# by `python -m lapnav_ros.params_doc`: edit the fields there, not this file. The values are the defaults;
# a params file of your own (--params-file, run-bag --params DIR) may list only the keys it changes.
lapnav_pipeline:
  ros__parameters:
    map_fraction: 0.7         # fraction of frames that build the map; the rest (spread evenly) are localization queries
    depth_source: "stereo"    # "stereo" = the depth stage; "ground_truth" = the bag's /ground_truth/depth (one of stereo, ground_truth)
    instrument_mask: "none"   # pixels fusion, tracking and /localize ignore: "none"; "ground_truth" = the bag's /ground_truth/instrument_mask (the exact mask: the best a mask can do); "computed" = lapnav.instruments.InstrumentMasker on each rectified left image and its depth; the depth published there is NaN (one of none, ground_truth, computed)
    static_mask: ""           # a fixed mask image (nonzero = ignore, the camera's size: console overlays, the scope's border) ignored like an instrument in every frame, with instrument_mask; "" = none
    detect_overlays: false    # find a console's or recorder's on-screen overlays (text, boxes, bars drawn at the same pixels of both views: zero disparity, hard edges; lapnav.instruments.overlay) in every pair and ignore them like an instrument; --live passes it to depth_node
    max_frames: 0             # use only the first N frames (0 = all)
    rerun: true               # write run.rrd (rerun recording of images, depth, camera path, map)
    live_frame_timeout: 20.0  # s: --live waits this long for a frame's depth (pose) before re-sending / moving on
