"""Dataset importers, as arrays (no ROS): SCARED keyframe folders, ex-vivo style image folders, and the
calibration files they carry (OpenCV FileStorage stereo YAML, ROS camera_info YAML).

The bag writing lives in ``lapnav_ros.cli.import_scared`` / ``import_folder``; everything here yields
``lapnav.frames.StereoFrame`` lazily so long videos are streamed, never held in memory.
"""
