"""lapnav import-folder DIR -o OUT_BAG: an ex-vivo style stereo folder -> input bag (docs/interfaces.md, Input bags).

The folder layout and conventions (shown by --help) are lapnav/datasets/folder.py's docstring.
"""

from __future__ import annotations

import argparse
import sys

from lapnav.datasets import folder as _folder

__doc__ = __doc__.split("\n\n")[0] + "\n\n" + _folder.__doc__[_folder.__doc__.index("Layout of DIR") :]

COMMAND = "import-folder"
HELP = "left/ right/ image folders + calibration (+ poses, depth, cloud) -> input bag"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("folder", metavar="DIR", help="folder with left/, right/ and a calibration (see above)")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT_BAG",
        help="output bag directory (MCAP; an existing bag is replaced once the new one is complete)",
    )
    p.add_argument(
        "--calibration",
        nargs="+",
        metavar="FILE",
        default=None,
        help="calibration file(s): one SCARED-style YAML, or left.yaml right.yaml (default: found in DIR)",
    )
    p.add_argument("--pose-units", choices=("m", "mm"), default="m", help="unit of poses.txt translations (default m)")
    p.add_argument("--cloud-units", choices=("m", "mm"), default="m", help="unit of cloud.ply/cloud.xyz (default m)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate for stamps without timestamps.txt (default 30)")
    p.add_argument(
        "--max-dt",
        type=float,
        default=None,
        help="s; largest frame-to-pose stamp gap (default half the frame interval)",
    )
    p.add_argument("--alpha", type=float, default=0.0, help="cv2.stereoRectify alpha for a SCARED-style YAML (0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary lines (stderr)")


def run(args) -> int:
    from lapnav.datasets.folder import FolderConfig, open_folder
    from lapnav_ros.cli.import_scared import check_output
    from lapnav_ros.sequence import write_sequence_bag

    if not args.fps > 0:
        raise ValueError(f"--fps must be positive, got {args.fps}")
    cfg = FolderConfig(
        pose_units=args.pose_units, cloud_units=args.cloud_units, fps=args.fps, max_dt=args.max_dt, alpha=args.alpha
    )
    check_output(args.output)
    sf = open_folder(args.folder, cfg, args.calibration)
    cam = sf.camera
    n_pose = sum(p is not None for p in sf.poses)
    n_depth = sum(d is not None for d in sf.depth)
    if not args.quiet:
        print(
            f"import-folder: {sf.root}: {sf.num_frames} frame(s) {cam.width}x{cam.height}, fx {cam.fx:.1f} px, "
            f"baseline {cam.baseline * 1e3:.3f} mm, {n_pose} GT pose(s), {n_depth} GT depth image(s), "
            f"GT cloud {f'{len(sf.cloud)} points' if sf.cloud is not None else 'no'}",
            file=sys.stderr,
        )
    from lapnav_ros.progress import bar

    # written beside OUT_BAG and swapped in whole: a failure leaves an existing bag as it was
    with bar(sf.num_frames, "import-folder", quiet=args.quiet) as progress:
        n = write_sequence_bag(
            args.output, cam, sf.frames(), sf.cloud, progress=lambda i: progress.update(i - progress.n)
        )
    print(f"import-folder: wrote {n} frame(s) to {args.output}")
    return 0
