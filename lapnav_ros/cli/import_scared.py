"""lapnav import-scared KEYFRAME_DIR -o OUT_BAG: a SCARED keyframe folder -> input bag (docs/interfaces.md, Input bags).

Reads endoscope_calibration.yaml (M1 D1 M2 D2 R T, T in mm), data/rgb.mp4 (left stacked over right),
data/frame_data.tar.gz ("camera-pose" per frame, mm) and left_depth_map.tiff (XYZ mm, raw left camera).
A folder with only Left_Image.png, Right_Image.png, the yaml (and the tiff) gives a one-frame bag.
Images are written raw; camera_info carries D and cv2.stereoRectify's R and P.  world = the raw left camera of
frame 0; /ground_truth/pose is the RECTIFIED left optical frame in world (metres); /ground_truth/depth (frame 0
only) is aligned with the rectified left image; /ground_truth/points holds the keyframe cloud in world.
See lapnav/datasets/scared.py for the conventions.
"""

from __future__ import annotations

import argparse
import sys

COMMAND = "import-scared"
HELP = "SCARED keyframe folder -> input bag (raw images, camera_info, GT pose/depth/points)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("keyframe_dir", metavar="KEYFRAME_DIR", help="SCARED keyframe folder (dataset_X/keyframe_Y)")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT_BAG",
        help="output bag directory (MCAP; an existing bag is replaced once the new one is complete)",
    )
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="write at most N frames")
    p.add_argument("--stride", type=int, default=1, metavar="K", help="keep every K-th video frame (default 1)")
    p.add_argument(
        "--alpha",
        type=float,
        default=0.0,
        help="cv2.stereoRectify alpha: 0 = only valid pixels (default), 1 = keep all source pixels",
    )
    p.add_argument("--fps", type=float, default=None, help="frame rate for stamps (default: the video's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary lines (stderr)")


def run(args) -> int:
    from lapnav.datasets.scared import open_keyframe
    from lapnav_ros.sequence import write_sequence_bag

    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    check_output(args.output)
    kf = open_keyframe(args.keyframe_dir, alpha=args.alpha, fps=args.fps)
    total = kf.num_frames if args.max_frames is None else min(args.max_frames, -(-kf.num_frames // args.stride))
    cam = kf.camera
    if not args.quiet:
        print(
            f"import-scared: {kf.root}: {kf.image_size[0]}x{kf.image_size[1]}, fx {cam.fx:.1f} px, baseline "
            f"{cam.baseline * 1e3:.3f} mm, {kf.num_frames} frame(s), {len(kf.poses_mm)} pose(s), GT depth "
            f"{'yes' if kf.xyz_m is not None else 'no'}",
            file=sys.stderr,
        )
    from lapnav_ros.progress import bar

    gt_points = kf.gt_points_world()
    # written beside OUT_BAG and swapped in whole: a failure leaves an existing bag as it was
    with bar(total or None, "import-scared", quiet=args.quiet) as progress:
        n = write_sequence_bag(
            args.output,
            cam,
            kf.frames(args.max_frames, args.stride),
            gt_points,
            progress=lambda i: progress.update(i - progress.n),
        )
    print(f"import-scared: wrote {n} frame(s) to {args.output}")
    return 0


def check_output(path) -> None:
    """Refuse to replace anything but a bag: the bag writer deletes an existing output path."""
    from pathlib import Path

    from lapnav.errors import InputError

    p = Path(path)
    if p.is_file() or p.is_symlink():
        raise InputError(f"{p}: exists and is not a bag directory; refusing to replace it")
    if p.is_dir() and any(p.iterdir()) and not (p / "metadata.yaml").is_file():
        raise InputError(f"{p}: exists, is not empty and is not a bag (no metadata.yaml); refusing to replace it")
