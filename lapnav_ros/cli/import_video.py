"""lapnav import-video VIDEO [RIGHT_VIDEO] -o OUT_BAG: stereo video as recorders write it -> input bag (raw
images + the calibration's camera_info, as import-folder; lapnav/datasets/video.py).

Layouts: side-by-side (one file, left | right: da Vinci recorders, SurgT), top-bottom (one file, left over right:
SCARED's rgb.mp4), two-files (VIDEO is the left view, RIGHT_VIDEO the right). Calibration: a SCARED-style or OpenCV
YAML with M1 D1 M2 D2 R T (T in mm), or left.yaml right.yaml camera_info files (`lapnav calibrate` writes these);
default: one found beside the video (endoscope_calibration.yaml, calibration.yaml, left.yaml + right.yaml).
Stamps: the container's presentation times, from --start to --end seconds, every --step-th frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMAND = "import-video"
HELP = "stereo video (side-by-side, top-bottom or two files) + calibration -> input bag"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from lapnav.datasets.video import LAYOUTS

    p.add_argument("video", metavar="VIDEO", help="the stereo video (the left view's with --layout two-files)")
    p.add_argument("right_video", metavar="RIGHT_VIDEO", nargs="?", help="the right view's video (two-files)")
    p.add_argument("-o", "--output", required=True, metavar="OUT_BAG", help="output bag directory (MCAP)")
    p.add_argument(
        "--layout", choices=LAYOUTS, default=None, help="default: two-files with RIGHT_VIDEO, else side-by-side"
    )
    p.add_argument(
        "--calibration", nargs="+", metavar="FILE", default=None, help="one stereo YAML, or left.yaml right.yaml"
    )
    p.add_argument("--start", type=float, default=0.0, help="s: first frame (container time, default 0)")
    p.add_argument("--end", type=float, default=None, help="s: stop before this time (default: the end)")
    p.add_argument("--step", type=int, default=1, help="every K-th frame (default 1)")
    p.add_argument("--alpha", type=float, default=0.0, help="cv2.stereoRectify alpha for a stereo YAML (0)")
    p.add_argument("--compress", action="store_true", help="zstd MCAP chunks")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary lines (stderr)")


def run(args) -> int:
    from lapnav.datasets.calibration_io import find_calibration, load_stereo_camera
    from lapnav.datasets.video import StereoVideo, VideoConfig, row_error
    from lapnav.errors import InputError
    from lapnav_ros.cli.import_scared import check_output
    from lapnav_ros.progress import bar
    from lapnav_ros.sequence import write_sequence_bag

    layout = args.layout or ("two-files" if args.right_video else "side-by-side")
    if args.right_video and layout != "two-files":
        raise InputError(f"{args.right_video}: a second video needs --layout two-files")
    cfg = VideoConfig(layout=layout, start=args.start, end=args.end, step=args.step)
    check_output(args.output)
    paths = [args.video] + ([args.right_video] if args.right_video else [])
    video = StereoVideo(paths, cfg)
    calib = [Path(c) for c in args.calibration] if args.calibration else find_calibration(Path(args.video).parent)
    if not calib:
        raise InputError(f"{args.video}: no calibration given (--calibration) or found beside the video")
    for c in calib:
        if not c.is_file():
            raise InputError(f"{c}: no such calibration file")
    cam = load_stereo_camera(calib, video.view_size, args.alpha)
    n_est = video.expected_frames()
    if not args.quiet:
        print(
            f"import-video: {args.video}: {layout}, views {video.view_size[0]}x{video.view_size[1]}, "
            f"{video.fps:g} fps, ~{n_est} frame(s) selected; fx {cam.fx:.1f} px, baseline {cam.baseline * 1e3:.3f} mm",
            file=sys.stderr,
        )
    first = {}

    def frames():
        for fr in video.frames():
            if not first:
                first["pair"] = (fr.left, fr.right)
            yield fr

    with bar(n_est or None, "import-video", quiet=args.quiet) as progress:
        n = write_sequence_bag(
            args.output, cam, frames(), None, progress=lambda i: progress.update(i - progress.n), compress=args.compress
        )
    dy, m = row_error(cam, *first["pair"])
    print(
        f"import-video: wrote {n} frame(s) to {args.output}; rectified rows agree to {dy:.2f} px "
        f"(median of {m} SIFT matches, first frame)"
    )
    return 0
