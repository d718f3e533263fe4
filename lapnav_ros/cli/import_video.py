"""lapnav import-video VIDEO [RIGHT_VIDEO] -o OUT_BAG: stereo video as recorders write it -> input bag (raw
images + the calibration's camera_info, as import-folder; lapnav/datasets/video.py).

Layouts: side-by-side (one file, left | right: da Vinci recorders, SurgT), top-bottom (one file, left over right:
SCARED's rgb.mp4), two-files (VIDEO is the left view, RIGHT_VIDEO the right). Calibration: a SCARED-style or OpenCV
YAML with M1 D1 M2 D2 R T (T in mm), or left.yaml right.yaml camera_info files (`lapnav calibrate` writes these);
default: one found beside the video (endoscope_calibration.yaml, calibration.yaml, left.yaml + right.yaml).
Stamps: the container's presentation times, from --start to --end seconds, every --step-th frame.

``--overlay-mask PNG``: a fixed mask of the recording's on-screen overlays (nonzero = overlay; one view's size,
as in the video: a console's status bar, a date stamp). It is rectified with the left view (a pixel is masked
when any raw pixel it samples is) and written into the bag as ``overlay_mask.png``, which run-bag then ignores
like ``--static-mask`` in every frame (an explicit ``--static-mask`` wins). Overlays that come and go are found by
``detect_overlays`` instead (lapnav.instruments.overlay).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMAND = "import-video"
OVERLAY_MASK = "overlay_mask.png"  # in a bag directory: its overlays, rectified (run-bag's default static mask)


def read_overlay_mask(path, view_size):
    """The --overlay-mask image as bool at one view's size (w, h); InputError (exit 2) naming the file."""
    from lapnav.errors import InputError
    from lapnav.fusion.frame import read_mask

    m = read_mask(path)
    if (m.shape[1], m.shape[0]) != tuple(view_size):
        raise InputError(
            f"{path}: overlay mask is {m.shape[1]}x{m.shape[0]}, the video's views are {view_size[0]}x{view_size[1]}"
        )
    return m


def write_overlay_mask(path: Path, mask, cam) -> None:
    """``mask`` (raw left view) rectified as the left image is, a pixel masked when any raw pixel it samples is;
    written atomically as mono8 (255 = overlay)."""
    import cv2
    import numpy as np

    from lapnav import durable
    from lapnav.stereo.rectify import Rectifier

    raw = np.repeat(np.where(mask, 255, 0).astype(np.uint8)[..., None], 3, 2)
    rect = Rectifier().rectify(raw, raw, cam)[0]
    out = np.where(rect.max(axis=2) > 0, 255, 0).astype(np.uint8)
    ok, png = cv2.imencode(".png", out)
    if not ok:
        raise OSError(f"could not encode {path}")
    durable.write_bytes(path, png.tobytes())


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
    p.add_argument(
        "--overlay-mask",
        metavar="PNG",
        default=None,
        help="a fixed mask of the video's overlays (nonzero = overlay, one view's size): stored rectified in the "
        "bag (overlay_mask.png), ignored by run-bag like --static-mask",
    )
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
    overlay = read_overlay_mask(args.overlay_mask, video.view_size) if args.overlay_mask else None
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
    if overlay is not None:
        write_overlay_mask(Path(args.output) / OVERLAY_MASK, overlay, cam)
    dy, m = row_error(cam, *first["pair"])
    print(
        f"import-video: wrote {n} frame(s) to {args.output}; rectified rows agree to {dy:.2f} px "
        f"(median of {m} SIFT matches, first frame)"
    )
    return 0
