"""Train the HSM depth network (paper Section II-B): supervised multi-scale smooth-L1 on labelled pairs, or
unsupervised fine-tuning (photometric + distillation to the frozen --init model + gradient matching).
--model sgbm_refine trains the refinement of tuned SGBM instead (lapnav.stereo.refine; same two modes; steps =
--max-steps, or --epochs passes over the pairs; band rows = the crop's height at full width; --init shipped =
lapnav/weights/sgbm_refine.pt, --init identity = a new refinement that is exactly tuned sgbm): e.g. fine-tune it
on your own unlabeled frames with
  lapnav train-depth --model sgbm_refine --mode unsupervised --init shipped --data BAG --out runs/ft --lr 1e-4

Data (--data, repeatable):
  procedural:N[:SEED]    N procedural tissue-like scenes with exact disparity (no files needed)
  sim:SEEDS[:FRAMES]     lapnav.sim sequences, e.g. sim:0-11:8 (seeds 0..11, 8 frames each)
  calib:DIR[:9x6]        raw left*/right* chessboard pairs: calibrated from the board, rectified, unlabeled
  DIR                    SCARED keyframes / Middlebury / KITTI / left.png+right.png folders (searched recursively)
  BAG                    an input bag (its gt_depth, if any, gives disparity)
Unsupervised mode ignores labels. Writes OUT/checkpoint.pt (resume with --resume OUT/checkpoint.pt) and
OUT/log.jsonl (one JSON line of losses per --log-every steps).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMAND = "train-depth"
HELP = "train / fine-tune the HSM stereo network or the sgbm_refine refinement (supervised or unsupervised)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from lapnav.stereo.training.config import StereoTrainConfig

    d = StereoTrainConfig()
    p.add_argument("--data", action="append", required=True, help="data source (repeatable), see above")
    p.add_argument("--model", choices=["hsm", "sgbm_refine"], default="hsm", help="network trained (default hsm)")
    p.add_argument("--out", required=True, help="output folder (checkpoint.pt, log.jsonl)")
    p.add_argument("--mode", choices=["supervised", "unsupervised"], default=d.mode)
    p.add_argument(
        "--init",
        default="",
        help="start from this checkpoint's weights (unsupervised: also the "
        "frozen supervised model); 'shipped' = lapnav/weights model; sgbm_refine: 'identity' = a new refinement "
        "whose output is exactly tuned sgbm's (answers and confidence)",
    )
    p.add_argument("--resume", default="", help="continue a run from its checkpoint.pt (step, epoch, optimiser)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help=f"learning rate (default {d.lr:g} for hsm; sgbm_refine: 1e-3 supervised, 1e-4 unsupervised)",
    )
    p.add_argument("--lr-milestones", type=int, nargs="*", default=list(d.lr_milestones))
    p.add_argument("--lr-gamma", type=float, default=d.lr_gamma)
    p.add_argument("--beta1", type=float, default=d.betas[0])
    p.add_argument("--beta2", type=float, default=d.betas[1])
    p.add_argument("--scale-weights", type=float, nargs="+", default=list(d.scale_weights))
    p.add_argument("--alpha1", type=float, default=d.alpha1)
    p.add_argument("--alpha2", type=float, default=d.alpha2)
    p.add_argument("--alpha3", type=float, default=d.alpha3)
    p.add_argument("--crop", type=int, nargs=2, default=list(d.crop), metavar=("W", "H"))
    p.add_argument("--max-disp", type=int, default=d.max_disp)
    p.add_argument("--width", type=float, default=d.width, help="channel multiplier of a new network")
    p.add_argument("--finest-stride", type=int, default=d.finest_stride)
    p.add_argument("--no-refine", action="store_true", help="new network without the full-res refinement")
    p.add_argument("--device", default=d.device)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--time-limit", type=float, default=d.time_limit_s, help="seconds (0 = none)")
    p.add_argument(
        "--search",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="sgbm_refine: disparity search range (px) of SGBM on the pairs (default: 0 to the pair's largest "
        "true disparity + 8, rounded up to 16; unlabeled pairs 0-128)",
    )
    p.add_argument(
        "--fb",
        type=float,
        default=0.0,
        help="fx*baseline (px*m) of DIR sources labelled by "
        "rectified depth maps (left_depth_map.tiff) instead of disparity",
    )


def _seeds(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def load_sources(specs: list[str], labels: bool, fb: float | None = None):
    """--data specs -> list of pair sequences."""
    from lapnav.errors import InputError
    from lapnav.stereo.training import datasets as ds

    sources = []
    for spec in specs:
        if spec.startswith("procedural:"):
            parts = spec.split(":")
            n = int(parts[1])
            seed = int(parts[2]) if len(parts) > 2 else 0
            src = ds.ProceduralStereo(n, seed)
            if not labels:
                src = _Unlabeled(src)
            sources.append(src)
        elif spec.startswith("sim:"):
            parts = spec.split(":")
            frames = int(parts[2]) if len(parts) > 2 else 8
            sources.append(ds.SimStereo(_seeds(parts[1]), frames=frames, labels=labels))
        elif spec.startswith("calib:"):
            parts = spec.split(":")
            board = tuple(int(v) for v in parts[2].lower().split("x")) if len(parts) > 2 else (9, 6)
            sources.append(ds.calibrated_pairs(parts[1], board))
        else:
            path = Path(spec)
            if not path.exists():
                raise InputError(f"{spec}: no such data folder or bag")
            if _is_bag(path):
                from lapnav_ros.sequence import read_sequence, sequence_info

                info = sequence_info(path)
                if info.camera is None or info.camera.right is None:
                    raise InputError(f"{spec}: bag has no stereo camera_info")
                sources.append(ds.pairs_from_frames(read_sequence(path, with_gt=labels), info.camera, labels))
            else:
                sources.append(ds.FolderStereo(path, labels=labels, fb=fb or None))
    return sources


def _is_bag(path: Path) -> bool:
    return path.suffix == ".mcap" or (path.is_dir() and (path / "metadata.yaml").is_file())


class _Unlabeled:
    def __init__(self, src):
        self.src = src

    def __len__(self):
        return len(self.src)

    def __getitem__(self, i):
        from lapnav.stereo.training.datasets import StereoPair

        p = self.src[i]
        return StereoPair(p.left, p.right, None, p.name)


def run_refine(args) -> int:
    """--model sgbm_refine: RefineTrainer on the --data pairs (run through tuned SGBM first)."""
    from lapnav.errors import InputError
    from lapnav.stereo.training.datasets import ConcatPairs
    from lapnav.stereo.training.refine_train import RefineTrainConfig, RefineTrainer, prepare
    from lapnav_ros.progress import echo

    supervised = args.mode == "supervised"
    if args.resume:
        raise InputError("--resume is for hsm; for sgbm_refine start from the checkpoint with --init")
    if not supervised and not args.init:
        raise InputError("unsupervised fine-tuning needs --init (the supervised model to distil from)")
    model = None
    if args.init:
        from lapnav.stereo.refine import load_refine

        if args.init == "identity":
            from lapnav.stereo.refine import RefineNet
            from lapnav.torch_device import torch_device

            model = RefineNet().to(torch_device(args.device))
        else:
            model = load_refine("" if args.init == "shipped" else args.init, args.device)
    pairs = ConcatPairs(load_sources(args.data, labels=supervised, fb=args.fb))
    if not len(pairs):
        raise InputError("no training pairs")
    steps = args.max_steps or args.epochs * max(1, len(pairs) // args.batch_size)
    lr = args.lr if args.lr is not None else (1e-3 if supervised else 1e-4)
    cfg = RefineTrainConfig(
        mode=args.mode,
        steps=steps,
        batch_size=args.batch_size,
        band=args.crop[1],
        lr=lr,
        lr_final=lr / 20 if supervised else lr / 10,
        alpha1=args.alpha1,
        alpha2=args.alpha2,
        alpha3=args.alpha3,
        threads=args.threads,
        device=args.device,
        seed=args.seed,
        log_every=args.log_every,
        checkpoint_every=args.checkpoint_every,
        time_limit_s=args.time_limit,
    )
    print(
        f"train-depth: {len(pairs)} pairs, sgbm_refine, mode {args.mode}, {steps} steps, out {args.out}",
        file=sys.stderr,
    )
    samples = prepare(
        [pairs[i] for i in range(len(pairs))],
        search=tuple(args.search) if args.search else None,
        labels=supervised,
        field=model.arch.sgbm_field if model is not None else None,
    )
    trainer = RefineTrainer(cfg, samples, args.out, model=model, progress=lambda s: echo(s, sys.stderr))
    path = trainer.run()
    print(f"train-depth: wrote {path} (step {trainer.step})", file=sys.stderr)
    return 0


def run(args) -> int:
    from lapnav.errors import InputError

    if args.model == "sgbm_refine":
        return run_refine(args)
    from lapnav.stereo.training.config import StereoTrainConfig
    from lapnav.stereo.training.datasets import ConcatPairs
    from lapnav.stereo.training.train import Trainer, load_checkpoint, model_from_checkpoint

    cfg = StereoTrainConfig(
        mode=args.mode,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr if args.lr is not None else StereoTrainConfig.lr,
        lr_milestones=tuple(args.lr_milestones),
        lr_gamma=args.lr_gamma,
        betas=(args.beta1, args.beta2),
        scale_weights=tuple(args.scale_weights),
        alpha1=args.alpha1,
        alpha2=args.alpha2,
        alpha3=args.alpha3,
        crop=tuple(args.crop),
        max_disp=args.max_disp,
        width=args.width,
        finest_stride=args.finest_stride,
        refine=not args.no_refine,
        device=args.device,
        threads=args.threads,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        max_steps=args.max_steps,
        time_limit_s=args.time_limit,
    )
    if args.mode == "unsupervised" and not (args.init or args.resume):
        raise InputError("unsupervised fine-tuning needs --init (the supervised model to distil from)")
    model = teacher = None
    if args.init:
        init = args.init
        if init == "shipped":
            from lapnav.stereo.hsm.backend import shipped_weights

            init = str(shipped_weights())
        state = load_checkpoint(init, args.device)
        model = model_from_checkpoint(state, args.device)
        teacher = model_from_checkpoint(state, args.device) if args.mode == "unsupervised" else None
    if args.resume and args.mode == "unsupervised" and teacher is None:
        raise InputError("resuming an unsupervised run needs --init too (the frozen supervised model)")
    pairs = ConcatPairs(load_sources(args.data, labels=args.mode == "supervised", fb=args.fb))
    print(f"train-depth: {len(pairs)} pairs, mode {args.mode}, out {args.out}", file=sys.stderr)
    from lapnav.stereo.training.train import steps_per_epoch
    from lapnav_ros.progress import bar, echo

    total = cfg.epochs * steps_per_epoch(len(pairs), cfg.batch_size)
    if cfg.max_steps:
        total = min(total, cfg.max_steps)
    progress = bar(total, "train-depth", unit="step")

    def on_log(line: str) -> None:
        """The trainer's log record ("step=N epoch=E lr=... loss=..."; also in OUT/log.jsonl): the bar
        moves to step N and the line is printed above it."""
        fields = dict(f.split("=", 1) for f in line.split() if "=" in f)
        if fields.get("step", "").isdigit():
            progress.update(int(fields["step"]) - progress.n)
            progress.set_postfix_str(f"loss={fields.get('loss', '?')}", refresh=False)
        echo(line, sys.stderr)

    trainer = Trainer(cfg, pairs, args.out, model=model, teacher=teacher, resume=args.resume or None, progress=on_log)
    progress.update(trainer.step - progress.n)  # resumed: from the checkpoint's step
    try:
        path = trainer.run()
    finally:
        progress.close()
    print(f"train-depth: wrote {path} (step {trainer.step}, epoch {trainer.epoch})", file=sys.stderr)
    return 0
