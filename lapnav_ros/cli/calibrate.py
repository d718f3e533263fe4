"""lapnav calibrate DIR -o OUT_DIR [--board 9x6] [--square 0.025]: stereo calibration from chessboard pairs.

DIR holds left*.jpg/png and right*.jpg/png images of a chessboard, paired by the rest of the name
(left01.jpg + right01.jpg), or left/ and right/ sub-folders paired in sorted order.  --board is the number of
INNER corners per row x per column, --square the square size in metres.  Writes to OUT_DIR:
  left.yaml, right.yaml         ROS camera_info YAML (K, D, rectified R and P; right P[0,3] = -fx*B, metres)
  endoscope_calibration.yaml    SCARED-style OpenCV YAML (M1 D1 M2 D2 R T, T in mm), read by import-scared /
                                import-folder
  calibration.json              RMS reprojection errors (px), pairs used/rejected, baseline, rectified row error
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

COMMAND = "calibrate"
HELP = "stereo calibration from chessboard pairs -> left.yaml, right.yaml, endoscope_calibration.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("folder", metavar="DIR", help="folder of left*/right* chessboard images")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR", help="output folder (created)")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, default=0.025, help="square size in metres (default 0.025)")
    p.add_argument(
        "--alpha",
        type=float,
        default=0.0,
        help="cv2.stereoRectify alpha for the rectified R/P: 0 = only valid pixels (default)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    from pathlib import Path

    from lapnav.calibration import calibrate_folder, parse_board, row_errors
    from lapnav.datasets.calibration_io import write_camera_info_yaml, write_scared_calibration

    board = parse_board(args.board)
    if not args.square > 0:
        raise ValueError(f"--square must be positive (metres), got {args.square}")

    def progress(name, found):
        if not args.quiet:
            print(f"calibrate: {name}: {'board found' if found else 'board NOT found in both views'}", file=sys.stderr)

    res, cl, cr = calibrate_folder(args.folder, board, args.square, progress)
    cam = res.camera(args.alpha)
    dy = np.concatenate([row_errors(cam, a, b) for a, b in zip(cl, cr)])
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    write_camera_info_yaml(out / "left.yaml", cam.left, "left")
    write_camera_info_yaml(out / "right.yaml", cam.right, "right")
    write_scared_calibration(out / "endoscope_calibration.yaml", res.calibration)
    report = {
        "rms_px": res.rms_stereo_px,
        "rms_left_px": res.rms_left_px,
        "rms_right_px": res.rms_right_px,
        "pairs_used": res.pairs_used,
        "pairs_rejected": res.pairs_rejected,
        "board": list(board),
        "square_m": args.square,
        "image_size": list(res.calibration.image_size),
        "baseline_m": cam.baseline,
        "fx_rectified_px": cam.fx,
        "alpha": args.alpha,
        "rectified_row_error_px": {"mean_abs": float(np.mean(np.abs(dy))), "max_abs": float(np.max(np.abs(dy)))},
        "M1": res.calibration.M1.tolist(),
        "D1": res.calibration.D1.tolist(),
        "M2": res.calibration.M2.tolist(),
        "D2": res.calibration.D2.tolist(),
        "R": res.calibration.R.tolist(),
        "T_m": res.calibration.T.tolist(),
    }
    (out / "calibration.json").write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"calibrate: {len(res.pairs_used)} pair(s) used, {len(res.pairs_rejected)} rejected; RMS reprojection "
        f"{res.rms_stereo_px:.3f} px (left {res.rms_left_px:.3f}, right {res.rms_right_px:.3f}); baseline "
        f"{cam.baseline * 1e3:.2f} mm; rectified row error mean {np.mean(np.abs(dy)):.3f} px -> {out}"
    )
    return 0
