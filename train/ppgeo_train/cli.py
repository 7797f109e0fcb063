"""`python -m ppgeo_train`: PPGeo's two pre-training stages and policy fine-tuning.

Each stage writes its checkpoint in the official layout into --out, where
`python -m ppgeo_export -c ...` picks it up; run it under `torchrun --nproc_per_node N` to train
on N processes (gloo on CPU, nccl on GPU). Running a command again resumes it.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

EPILOG = """recipe (docs/training.md):
  python -m ppgeo_train stage1 --data data/metadrive --out runs/stage1
  python -m ppgeo_train stage2 --data data/metadrive --stage1 runs/stage1/stage1.ckpt --out runs/stage2
  python -m ppgeo_train bc --data data/metadrive --encoder runs/stage2/stage2.ckpt --out runs/bc
  python -m ppgeo_train eval-policy --data data/heldout --cilrs runs/bc/cilrs.ckpt --planner runs/bc/planner.ckpt
  python -m ppgeo_export -c runs/stage2/stage2.ckpt -c runs/bc/cilrs.ckpt -c runs/bc/planner.ckpt --out models

Exit status: 0 on success, 1 when training fails (bad data, a diverging loss), 2 on bad arguments.
"""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, not {text!r}") from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"{text}: must be positive and finite")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, not {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text}: must be positive")
    return value


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, e.g. 160x320, not {text!r}") from None
    if h % 32 or w % 32 or h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"{text}: height and width must be positive multiples of 32")
    return h, w


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY in pixels at 320x160, e.g. 192,186,161,78.5, "
                                         f"not {text!r}") from None
    if fx <= 0 or fy <= 0:
        raise argparse.ArgumentTypeError(f"{text}: focal lengths must be positive")
    return fx, fy, cx, cy


def _common(p: argparse.ArgumentParser, epochs: int, batch: int) -> None:
    p.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="a data folder: simulator episodes, camera frames or the synthetic sequence (repeatable)")
    p.add_argument("--out", required=True, metavar="DIR", help="the run's folder (resumed when it holds one)")
    p.add_argument("--size", type=_size, default=(160, 320), metavar="HxW",
                   help="training resolution (default 160x320, PPGeo's and the runtime's)")
    p.add_argument("--epochs", type=int, default=epochs, help=f"epochs (default {epochs})")
    p.add_argument("--max-steps", type=int, metavar="N", help="stop after N steps in all")
    p.add_argument("--batch-size", type=int, default=batch, help=f"global batch, split over the processes (default {batch})")
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate (default 1e-4)")
    p.add_argument("--lr-cycle-steps", type=int, default=2000, metavar="N",
                   help="steps of the cyclic schedule's rise from 1e-6 to --lr (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="initialisation, order and augmentation (default 0)")
    p.add_argument("--no-augment", action="store_true", help="no colour augmentation of the inputs")
    p.add_argument("--workers", type=int, default=0, help="data-loading processes per rank (default 0)")
    p.add_argument("--threads", type=int, help="torch threads per process (default: cores / processes)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: cuda where present")
    p.add_argument("--batchnorm-batches", type=int, default=50, metavar="N",
                   help="global batches of clean inputs the final BatchNorm statistics are recomputed on "
                        "(default 50; 0 keeps training's running averages)")
    p.add_argument("--save-every", type=int, default=100, metavar="N", help="write state.pt every N steps (default 100)")
    p.add_argument("--log-every", type=float, default=30.0, metavar="S", help="progress line every S seconds (default 30)")


def _blur(text: str) -> tuple[float, int]:
    try:
        start, steps = text.split(",")
        start, steps = float(start), int(steps)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SIGMA,STEPS (sigma as a fraction of the image width), "
                                         f"e.g. 0.03,400, not {text!r}") from None
    if not 0 < start < 0.5 or steps <= 0:
        raise argparse.ArgumentTypeError(f"{text}: sigma must be in (0, 0.5) of the width and steps positive")
    return start, steps


def _triplet_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--coarse-to-fine", type=_blur, metavar="SIGMA,STEPS",
                   help="blur the frames the photometric loss compares by a Gaussian of SIGMA x the image "
                        "width, fading linearly to none at step STEPS (default: none, PPGeo's loss): "
                        "lets PoseNet find rotations larger than the texture's detail")
    p.add_argument("--interval", type=int, default=1, metavar="D",
                   help="frames between the triplet's (t-D, t, t+D) (default 1)")
    p.add_argument("--min-speed", type=float, default=1.0, metavar="M/S",
                   help="leave out simulator frames slower than this (default 1.0; a standing car shows no motion)")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ppgeo_train", description=__doc__.splitlines()[0],
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    s1 = sub.add_parser("stage1", help="DepthNet + PoseNet (and intrinsics) from unlabeled video")
    _common(s1, epochs=10, batch=8)
    _triplet_args(s1)
    s1.add_argument("--intrinsics", type=_intrinsics, metavar="FX,FY,CX,CY",
                    help="a known camera's K in pixels at 320x160, used instead of learning it (the "
                         "intrinsics heads are then not trained: `ppgeo calib estimate` needs them)")
    s1.add_argument("--intrinsics-prior-steps", type=_positive_int, metavar="N",
                    help="with --intrinsics: hold K at them for the first N steps only, training the "
                         "heads towards them, then learn K (a nominal K refined by self-calibration; "
                         "the heads then give `ppgeo calib estimate` its K)")
    s2 = sub.add_parser("stage2", help="the visual encoder's ego-motion, through the frozen stage 1")
    _common(s2, epochs=10, batch=8)
    _triplet_args(s2)
    s2.add_argument("--stage1", required=True, metavar="CKPT", help="stage 1's checkpoint (stage1.ckpt)")
    bc = sub.add_parser("bc", help="CILRS and waypoint planner by behaviour cloning of the simulator's expert")
    _common(bc, epochs=10, batch=16)
    init = bc.add_mutually_exclusive_group(required=True)
    init.add_argument("--encoder", metavar="CKPT",
                      help="the pre-trained visual encoder: stage2.ckpt, or a released PPGeo encoder")
    init.add_argument("--random-encoder", action="store_true",
                      help="a randomly initialised encoder (the baseline pre-training is compared with)")
    init.add_argument("--from-policy", metavar="DIR",
                      help="continue a trained policy: a bc run's folder (cilrs.ckpt, and planner.ckpt where "
                           "it has one), e.g. on data that adds its own states (ppgeo_sim collect --driver)")
    bc.add_argument("--freeze-encoder", action="store_true", help="train the heads only")
    fr = sub.add_parser("frames", help="decode a video to 320x180 frames for stage 1 and 2")
    fr.add_argument("--video", required=True, help="an MP4 (anything OpenCV reads)")
    fr.add_argument("--out", required=True, metavar="DIR")
    fr.add_argument("--every", type=int, default=1, metavar="N", help="keep every N-th frame (default 1)")
    fr.add_argument("--limit", type=int, metavar="N", help="at most N frames")
    dr = sub.add_parser("drives", help="render synthetic drives with known K, poses and depth (stage 1's check)")
    dr.add_argument("--out", required=True, metavar="DIR")
    dr.add_argument("--sequences", type=int, default=32, metavar="N", help="drives (default 32)")
    dr.add_argument("--frames", type=int, default=24, metavar="N", help="frames per drive (default 24)")
    dr.add_argument("--seed", type=int, default=0, help="trajectories and textures (default 0)")
    dr.add_argument("--turn", type=_positive_float, default=1.0, metavar="SCALE",
                    help="scale of the heading's, pitch's and roll's rates (default 1: up to about 7 degrees "
                         "of heading a frame)")
    ev = sub.add_parser("eval-geometry", help="stage 1's intrinsics, depth and ego-motion against ground truth")
    ev.add_argument("--stage1", metavar="CKPT", help="stage 1's checkpoint (default: untrained networks)")
    ev.add_argument("--data", required=True, metavar="DIR",
                    help="the synthetic sequence, synthetic drives or simulator episodes (with camera.json)")
    ev.add_argument("--size", type=_size, default=(160, 320), metavar="HxW")
    ev.add_argument("--interval", type=int, default=1, metavar="D")
    ev.add_argument("--max-triplets", type=int, default=200, metavar="N", help="evenly spread (default 200)")
    ev.add_argument("--out", metavar="FILE", help="write the report as JSON")
    ep = sub.add_parser("eval-policy", help="a trained policy's control and waypoints against the expert's, "
                                            "open loop, beside the best constant")
    ep.add_argument("--cilrs", required=True, metavar="CKPT", help="behaviour cloning's cilrs.ckpt")
    ep.add_argument("--planner", metavar="CKPT", help="behaviour cloning's planner.ckpt (waypoints)")
    ep.add_argument("--data", action="append", required=True, metavar="DIR",
                    help="held-out simulator episodes (`python -m ppgeo_sim collect`; repeatable)")
    ep.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    ep.add_argument("--out", metavar="FILE", help="write the report as JSON")
    return p


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _meta(args, **extra) -> dict:
    return {"data": [os.path.abspath(d) for d in args.data], "size": list(args.size),
            "augment": not args.no_augment, **extra}


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if getattr(args, "intrinsics_prior_steps", None) is not None and args.intrinsics is None:
        p.error("--intrinsics-prior-steps needs --intrinsics (the K it holds at first)")
    import torch
    from ppgeo_export.checkpoints import CheckpointError

    from .data import DataError
    from .engine import TrainConfig, TrainError, init_world, train

    try:
        if args.command == "frames":
            from .data import frames_from_video
            frames_from_video(args.video, args.out, args.every, args.limit, log=_log)
            return 0
        if args.command == "drives":
            from .drives import write_drives
            write_drives(args.out, args.sequences, args.frames, args.seed, args.turn, log=_log)
            return 0
        if args.command == "eval-geometry":
            from .geometry import evaluate
            evaluate(args, log=_log)
            return 0
        if args.command == "eval-policy":
            from .policy_eval import evaluate as evaluate_policy
            evaluate_policy(args, log=_log)
            return 0
        world = init_world(args.device)
        torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) // world.size))
        cfg = TrainConfig(stage=args.command, epochs=args.epochs, max_steps=args.max_steps,
                          batch_size=args.batch_size, lr=args.lr, lr_cycle_steps=args.lr_cycle_steps,
                          seed=args.seed, workers=args.workers, save_every=args.save_every,
                          batchnorm_batches=args.batchnorm_batches,
                          log_every_s=args.log_every)
        torch.manual_seed(args.seed)
        job, dataset, meta = _job(args)
        if world.rank == 0:
            _log(f"{args.command}: {len(dataset)} samples, {world.size} process(es) on {world.device}, "
                 f"{torch.get_num_threads()} thread(s) each, global batch {args.batch_size}")
        train(job, dataset, cfg, args.out, world, meta, log=_log)
        if world.rank == 0:
            _log(f"{args.command}: done; checkpoints in {args.out}")
        return 0
    except (DataError, TrainError, CheckpointError) as e:
        _log(f"error: {e}")
        return 1


def _job(args):
    from .data import ExpertSteps, Triplets, load_all
    seqs = load_all(args.data)
    if args.command in ("stage1", "stage2"):
        dataset = Triplets(seqs, args.size, args.interval, not args.no_augment, args.seed, args.min_speed)
        meta = _meta(args, interval=args.interval, min_speed=args.min_speed)
        from .warp import Blur
        blur = Blur(*args.coarse_to_fine) if args.coarse_to_fine else None
        if blur:
            meta["coarse_to_fine"] = list(args.coarse_to_fine)
        if args.command == "stage1":
            from .stage1 import Stage1
            prior_steps = args.intrinsics_prior_steps
            # A K held only as a prior is not the result's: the heads' K is.
            held = args.intrinsics if prior_steps is None else None
            meta["intrinsics"] = list(held) if held else None
            if prior_steps is not None:
                meta["intrinsics_prior"], meta["intrinsics_prior_steps"] = list(args.intrinsics), prior_steps
            return Stage1(args.intrinsics, blur, prior_steps), dataset, meta
        from .stage1 import load_stage1
        from .stage2 import Stage2
        meta["stage1"] = os.path.abspath(args.stage1)
        return Stage2(load_stage1(args.stage1), blur), dataset, meta
    from .bc import Policy, load_encoder, load_policy
    dataset = ExpertSteps(seqs, args.size, not args.no_augment, args.seed)
    if args.from_policy:
        cilrs, planner = (os.path.join(args.from_policy, f) for f in ("cilrs.ckpt", "planner.ckpt"))
        policy = load_policy(cilrs, planner if os.path.isfile(planner) else None, args.freeze_encoder)
        return policy, dataset, _meta(args, encoder=os.path.abspath(cilrs), freeze_encoder=args.freeze_encoder)
    encoder = None if args.random_encoder else load_encoder(args.encoder)
    meta = _meta(args, encoder="random" if args.random_encoder else os.path.abspath(args.encoder),
                 freeze_encoder=args.freeze_encoder)
    return Policy(encoder, args.freeze_encoder), dataset, meta


if __name__ == "__main__":
    sys.exit(main())
