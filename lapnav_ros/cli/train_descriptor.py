"""Train the global descriptor student by distillation from a VLAD teacher (paper Section II-D / Implementation).

Training images come from input bags (left images), image files/folders (real images) and, with --sim-seeds,
the simulator (seeds other than the tests'). Writes the student checkpoint (default: ./descriptor_student.pt;
the shipped lapnav/weights/descriptor_student.pt only with --replace-shipped) and the teacher beside it
(descriptor_teacher.pt). Use a trained checkpoint with the localization parameter descriptor_weights.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import cv2
import numpy as np

from lapnav.errors import InputError

COMMAND = "train-descriptor"
HELP = "distil the global descriptor network (student) from a VLAD teacher"
IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def add_arguments(p):
    from lapnav.localization.descriptor import DEFAULT_WEIGHTS

    p.add_argument("--bags", nargs="*", default=[], help="input bags whose left images are used")
    p.add_argument("--images", nargs="*", default=[], help="image files or folders (searched recursively)")
    p.add_argument("--sim-seeds", default="", help="simulator seeds, e.g. 100-119 (needs lapnav.sim)")
    p.add_argument("--sim-frames", type=int, default=12, help="frames per simulated motion")
    p.add_argument(
        "--crop-images",
        nargs="*",
        default=[],
        help="image files/folders used whole and as --crops random crops (for the few real images)",
    )
    p.add_argument("--crops", type=int, default=20, help="random crops (scale 0.4-0.9) per --crop-images file")
    p.add_argument("--every", type=int, default=1, help="use every k-th frame of a bag")
    p.add_argument("--max-side", type=int, default=640, help="images are shrunk to at most this width")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument(
        "-o",
        "--output",
        default="descriptor_student.pt",
        help="student checkpoint to write (default ./descriptor_student.pt; use it with the localization "
        "parameter descriptor_weights)",
    )
    p.add_argument(
        "--replace-shipped",
        action="store_true",
        help=f"allow writing over the shipped weights ({DEFAULT_WEIGHTS}); refused without it",
    )


def _shrink(img: np.ndarray, max_side: int) -> np.ndarray:
    if img.shape[1] <= max_side:
        return img
    s = max_side / img.shape[1]
    return cv2.resize(img, (max_side, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)


def _parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in filter(None, text.split(",")):
        a, _, b = part.partition("-")
        try:
            seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
        except ValueError:
            raise InputError(f"--sim-seeds: cannot parse {part!r} (use e.g. 100-119,130)") from None
    return seeds


def _crops(img: np.ndarray, n: int, rng) -> list[np.ndarray]:
    h, w = img.shape[:2]
    out = []
    for _ in range(n):
        s = rng.uniform(0.4, 0.9)
        cw, ch = int(w * s), int(h * s)
        x, y = rng.integers(0, w - cw + 1), rng.integers(0, h - ch + 1)
        out.append(cv2.resize(img[y : y + ch, x : x + cw], (w, h), interpolation=cv2.INTER_AREA))
    return out


def collect_images(args) -> list[np.ndarray]:
    rng = np.random.default_rng(args.seed)
    images = []
    for b in args.bags:
        from lapnav_ros.sequence import read_sequence

        if not Path(b).exists():
            raise InputError(f"{b}: no such bag")
        for i, fr in enumerate(read_sequence(b, with_gt=False)):
            if i % max(args.every, 1) == 0:
                images.append(_shrink(fr.left, args.max_side))
    for spec in list(args.images) + list(args.crop_images):
        ncrops = args.crops if spec in args.crop_images else 0
        p = Path(spec)
        files = sorted(f for f in p.rglob("*") if f.suffix.lower() in IMAGE_EXT) if p.is_dir() else [p]
        if not files or not files[0].exists():
            raise InputError(f"{spec}: no images found")
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise InputError(f"{f}: unreadable image")
            img = _shrink(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), args.max_side)
            images.append(img)
            images += _crops(img, ncrops, rng)
    seeds = _parse_seeds(args.sim_seeds)
    if seeds:
        try:
            from lapnav.sim import SimConfig, simulate
        except ImportError:
            raise InputError("--sim-seeds needs the simulator (lapnav.sim), which is not installed") from None
        for s in seeds:
            for motion in ("zoom_in", "zoom_out", "follow", "random"):
                seq = simulate(SimConfig(width=320, height=256, frames=args.sim_frames, motion=motion, seed=s))
                images += [fr.left for fr in seq.frames]
            print(f"simulated seed {s}: {len(images)} images", file=sys.stderr, flush=True)
    return images


def run(args) -> int:
    from lapnav.localization.descriptor import DEFAULT_WEIGHTS
    from lapnav.localization.training import DescriptorTrainConfig, distill

    shipped = Path(DEFAULT_WEIGHTS).resolve()
    if not args.replace_shipped and {
        Path(args.output).resolve(),
        Path(args.output).resolve().with_name("descriptor_teacher.pt"),
    } & {shipped, shipped.with_name("descriptor_teacher.pt")}:
        raise InputError(f"{args.output} is the shipped weights: choose another -o or pass --replace-shipped")
    images = collect_images(args)
    if len(images) < 32:
        raise InputError(f"only {len(images)} training images (need >= 32; give --bags, --images or --sim-seeds)")
    cfg = DescriptorTrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed, device=args.device
    )
    print(f"train-descriptor: {len(images)} images", file=sys.stderr, flush=True)
    from lapnav_ros.progress import bar, echo

    progress = bar(cfg.epochs, "train-descriptor", unit="epoch")

    def on_log(line: str) -> None:
        """distill's lines: "epoch E/N: ..." moves the bar to E; every line is printed above it."""
        m = re.match(r"epoch (\d+)/\d+", line)
        if m:
            progress.update(int(m.group(1)) - progress.n)
        echo(line, sys.stderr)

    try:
        student, teacher, info = distill(images, cfg, log=on_log)
    finally:
        progress.close()
    out = Path(args.output)
    info["sources"] = {
        "bags": [Path(b).name for b in args.bags],
        "images": [Path(i).name for i in args.images],
        "sim_seeds": args.sim_seeds,
    }
    student.save(out, info)
    teacher.save(out.with_name("descriptor_teacher.pt"))
    print(f"wrote {out} and {out.with_name('descriptor_teacher.pt')}")
    return 0
