"""Render a synthetic stereo laparoscope sequence (textured tissue height field, SCARED-like rectified rig, the
paper's motions) with exact ground truth (poses, depth, surface cloud) into an input bag (docs/interfaces.md).

The scene depends only on --seed; sequences of one seed with different --motion share the world frame, so a
map of one can be queried with another. ``--scene-from KEYFRAME_DIR`` flies the same motions over the real
texture and ground-truth surface of a stereo keyframe (lapnav.sim.keyframe); views beyond what the keyframe
saw are black and carry no ground-truth depth. Photometric options (--gain-range, --gamma-range, --blur-max) make
localization queries under changed illumination. ``--instruments N`` puts N laparoscopic instruments in the view
(lapnav.sim.instruments): the bag then carries /ground_truth/instrument_mask (mono8, 255 = instrument, the
images' stamps) and /ground_truth/depth is what the camera sees (instrument depth in front of the tissue);
/ground_truth/points stays the tissue. ``--breathing-amplitude MM`` (with ``--breathing-hz``, ``--breathing-spatial``),
``--heartbeat MM`` and ``--pushes N`` deform the tissue over time (lapnav.sim.deformation: a smooth non-rigid
field, its mean translation removed, so /ground_truth/pose stays the camera-to-anatomy pose): the bag then
carries, after the rest-shape cloud, one /ground_truth/points per frame with the frame's stamp (the same points,
in the same order, where the tissue is at that stamp) and /ground_truth/depth is the deformed surface's."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from lapnav.errors import InputError
from lapnav.sim import MOTIONS, SimConfig
from lapnav.sim.sequence import iter_frames, prepare

COMMAND = "sim"
HELP = "synthetic stereo laparoscope sequence with full ground truth -> input bag"


def add_arguments(p) -> None:
    d = SimConfig()
    p.add_argument("-o", "--output", required=True, metavar="OUT_BAG", help="bag directory to write")
    p.add_argument("--motion", default=d.motion, choices=MOTIONS, help=f"camera motion (default {d.motion})")
    p.add_argument("--frames", type=int, default=d.frames, help=f"number of frames (default {d.frames})")
    p.add_argument("--seed", type=int, default=d.seed, help="scene seed (default 0)")
    p.add_argument("--width", type=int, default=d.width, help=f"image width px (default {d.width})")
    p.add_argument("--height", type=int, default=d.height, help=f"image height px (default {d.height})")
    p.add_argument("--fps", type=float, default=d.fps, help=f"frame rate Hz (default {d.fps})")
    p.add_argument("--baseline", type=float, default=d.baseline, help=f"stereo baseline m (default {d.baseline})")
    p.add_argument(
        "--gain-range",
        type=float,
        nargs=2,
        default=d.gain_range,
        metavar=("A", "B"),
        help="image gain drawn in [A, B] (default 1 1; queries: 0.7 1.3)",
    )
    p.add_argument(
        "--gamma-range",
        type=float,
        nargs=2,
        default=d.gamma_range,
        metavar=("A", "B"),
        help="gamma drawn in [A, B] (default 1 1; queries: 0.8 1.2)",
    )
    p.add_argument(
        "--blur-max",
        type=float,
        default=d.blur_sigma_max,
        metavar="SIGMA",
        help="Gaussian blur sigma px drawn in [0, SIGMA] (default 0)",
    )
    p.add_argument(
        "--photometric",
        default=d.photometric,
        choices=("per_frame", "fixed"),
        help="draw gain/gamma/blur per frame or once for the sequence (default per_frame)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=d.noise_sigma,
        metavar="SIGMA",
        help=f"sensor noise std in grey levels (default {d.noise_sigma})",
    )
    p.add_argument("--specular", type=float, default=d.specular, help="specular strength (0 = matte, default 1)")
    p.add_argument(
        "--glitch",
        action="append",
        default=[],
        metavar="KIND:START:LENGTH[:VALUE]",
        help="perturb frames START..START+LENGTH-1 (repeatable): blackout (black, no depth), "
        "blur[:SIGMA px, default 4], reinsert[:MM, default 9] (blackout, then the path shifted "
        "sideways), foreign (another scene); e.g. --glitch blackout:60:8",
    )
    p.add_argument(
        "--scene-from",
        default="",
        metavar="KEYFRAME_DIR",
        help="fly over the real texture and surface of a rectified stereo keyframe with ground-truth "
        "disparity (a pair folder: left.png, right.png, disparity.tiff, or Middlebury im0/im1/"
        "disp0GT.pfm) instead of the procedural tissue; views beyond its coverage are black and "
        "have no ground truth",
    )
    p.add_argument(
        "--scene-scale",
        type=float,
        default=d.scene_scale,
        help=f"keyframe scenes: the keyframe's disparity is read with baseline x this (default {d.scene_scale})",
    )
    p.add_argument(
        "--instruments",
        type=int,
        default=d.instruments,
        choices=range(4),
        metavar="N",
        help="laparoscopic instruments in the view, 0-3 (default 0); the bag gains /ground_truth/instrument_mask",
    )
    p.add_argument(
        "--instrument-coverage",
        type=float,
        default=d.instrument_coverage,
        metavar="SHARE",
        help="share of the view the instruments aim to cover together, 0.02-0.45 (default 0.05 + 0.025 N: "
        "N=2 covers ~10 %%; 0.3 brings them near the lens and covers 20-25 %%, about the most they can "
        "without colliding)",
    )
    p.add_argument(
        "--instrument-nearest",
        type=float,
        default=d.instrument_nearest,
        metavar="SHARE",
        help="least depth of an instrument tip as a share of the camera's distance to the tissue, 0.1-0.6 (default "
        "%(default)s); 0.2 with --instrument-coverage 0.3 covers ~30 %%",
    )
    p.add_argument(
        "--instrument-seed",
        type=int,
        default=d.instrument_seed,
        help="instruments' ports, sizes and motion (default 0)",
    )
    p.add_argument(
        "--breathing-amplitude",
        type=float,
        default=d.breathing_amplitude * 1e3,
        metavar="MM",
        help="breathing: largest non-rigid displacement of the seen tissue, mm (the field spans +-MM between "
        "regions of the view, its mean translation removed; default 0 = rigid)",
    )
    p.add_argument(
        "--breathing-hz", type=float, default=d.breathing_hz, metavar="HZ", help="breathing rate (default 0.25)"
    )
    p.add_argument(
        "--breathing-spatial",
        type=float,
        default=d.breathing_spatial * 1e3,
        metavar="MM",
        help=f"spatial scale of the breathing field's variation, mm (default {d.breathing_spatial * 1e3:g})",
    )
    p.add_argument(
        "--heartbeat",
        type=float,
        default=d.heartbeat * 1e3,
        metavar="MM",
        help="heartbeat: largest displacement of a 15 mm-sigma region of the view, mm (default 0)",
    )
    p.add_argument("--heartbeat-hz", type=float, default=d.heartbeat_hz, metavar="HZ", help="heart rate (default 1.2)")
    p.add_argument(
        "--pushes",
        type=int,
        default=d.pushes,
        metavar="N",
        help="N instrument pushes over the flight: local indentations of 2-10 mm over 10-20 mm (default 0)",
    )
    p.add_argument(
        "--deformation-seed", type=int, default=d.deformation_seed, help="the deformation's pattern (default 0)"
    )
    p.add_argument(
        "--compress",
        action="store_true",
        help="zstd-compress the MCAP chunks (smaller bag, still ros2 bag / rosbags readable)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace OUT_BAG if it is an existing bag")
    p.add_argument("--quiet", action="store_true", help="no progress bar (tqdm, on stderr)")


def config_from_args(args) -> SimConfig:
    return SimConfig(
        width=args.width,
        height=args.height,
        frames=args.frames,
        motion=args.motion,
        seed=args.seed,
        fps=args.fps,
        baseline=args.baseline,
        noise_sigma=args.noise,
        gain_range=tuple(args.gain_range),
        gamma_range=tuple(args.gamma_range),
        blur_sigma_max=args.blur_max,
        photometric=args.photometric,
        specular=args.specular,
        glitches=tuple(args.glitch),
        scene_from=args.scene_from,
        scene_scale=args.scene_scale,
        instruments=args.instruments,
        instrument_coverage=args.instrument_coverage,
        instrument_nearest=args.instrument_nearest,
        instrument_seed=args.instrument_seed,
        breathing_amplitude=args.breathing_amplitude * 1e-3,
        breathing_hz=args.breathing_hz,
        breathing_spatial=args.breathing_spatial * 1e-3,
        heartbeat=args.heartbeat * 1e-3,
        heartbeat_hz=args.heartbeat_hz,
        pushes=args.pushes,
        deformation_seed=args.deformation_seed,
    )


def _check_output(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    is_bag = (
        path.is_dir()
        and (path / "metadata.yaml").is_file()
        and all(p.name == "metadata.yaml" or p.suffix in (".mcap", ".db3", ".zstd") for p in path.iterdir())
    )
    if not is_bag:
        raise InputError(f"{path}: exists and is not a bag directory (refusing to replace it)")
    if not overwrite:
        raise InputError(f"{path}: bag exists (use --overwrite to replace it)")


def run(args) -> int:
    out = Path(args.output)
    cfg = config_from_args(args)
    _check_output(out, args.overwrite)  # an existing bag is replaced only once the new one is whole
    scene, camera, poses, gt = prepare(cfg)  # a bad --scene-from fails here, before OUT_BAG is touched
    out.parent.mkdir(parents=True, exist_ok=True)
    from lapnav_ros.progress import bar
    from lapnav_ros.sequence import write_sequence_bag

    progress = bar(cfg.frames, "lapnav sim", quiet=getattr(args, "quiet", False))

    tmpdir = (
        Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-{time.time_ns()}-", dir=out.parent))
        if args.compress
        else None
    )
    target = tmpdir / "bag" if tmpdir else out
    shares = []

    def frames():
        for fr in iter_frames(cfg, scene, camera, poses, gt_points=gt):
            if fr.gt_instrument_mask is not None:
                shares.append(float(fr.gt_instrument_mask.mean()))
            yield fr

    try:
        n = write_sequence_bag(target, camera, frames(), gt, progress=lambda i: progress.update(i - progress.n))
        progress.close()
        if tmpdir:
            recompress(target, out)
    finally:
        progress.close()
        if tmpdir:
            shutil.rmtree(tmpdir, ignore_errors=True)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    what = f"scene from {cfg.scene_from}" if cfg.scene_from else f"seed {cfg.seed}"
    print(
        f"lapnav sim: wrote {out} ({n} frames {cfg.width}x{cfg.height}, motion {cfg.motion}, {what}, "
        f"{len(gt)} ground-truth points, {size / 1e6:.1f} MB"
        f"{', glitches ' + ' '.join(map(str, cfg.glitches)) if cfg.glitches else ''}"
        f"{_instruments_line(cfg, shares)}{_deformation_line(cfg)})"
    )
    return 0


def _instruments_line(cfg: SimConfig, shares: list[float]) -> str:
    if not cfg.instruments or not shares:
        return ""
    a = np.asarray(shares) * 100
    return f", {cfg.instruments} instruments covering {a.mean():.1f} % of the view ({a.min():.1f}-{a.max():.1f} %)"


def _deformation_line(cfg: SimConfig) -> str:
    parts = []
    if cfg.breathing_amplitude > 0:
        parts.append(f"breathing +-{cfg.breathing_amplitude * 1e3:g} mm at {cfg.breathing_hz:g} Hz")
    if cfg.heartbeat > 0:
        parts.append(f"heartbeat {cfg.heartbeat * 1e3:g} mm at {cfg.heartbeat_hz:g} Hz")
    if cfg.pushes:
        parts.append(f"{cfg.pushes} pushes")
    return (", " + ", ".join(parts) + ", per-frame /ground_truth/points") if parts else ""


def recompress(src: Path, dst: Path) -> None:
    """Copy a bag message by message (bytes unchanged) into a bag with zstd-compressed MCAP chunks."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    from lapnav import durable
    from lapnav_ros import bags

    with durable.replacing_dir(dst, create=False) as stage:
        w = Writer(stage, version=9, storage_plugin=StoragePlugin.MCAP)
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        w.open()
        try:
            conns = {}
            for topic, t_ns, (msgtype, data) in bags.read_messages(src, raw=True):
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=bags.typestore())
                w.write(conns[topic], t_ns, data)
        finally:
            w.close()
        for f in stage.glob("*.mcap"):
            bags.add_chunk_crcs(f)
