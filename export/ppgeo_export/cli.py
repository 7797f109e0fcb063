"""`python -m ppgeo_export`: the export step's command line."""
from __future__ import annotations

import argparse
import sys

EPILOG = """checkpoint kinds (KIND:PATH, or PATH to detect the kind from the keys):
  lightning-stage1  PPGeo stage-1 Lightning checkpoint (DepthNet + PoseNet, 'model.' prefix)
  lightning-stage2  PPGeo stage-2 Lightning checkpoint (MotionNet, 'motionnet.' prefix)
  visual-encoder    released PPGeo visual encoder (torchvision resnet34 under 'state_dict')
  depthnet          released DepthNet ({'encoder': ..., 'decoder': ...})
  posenet           released PoseNet ({'encoder': ..., 'fl': ..., 'offset': ..., 'decoder'?})
  cilrs             DI-drive CILRS ({'model': {'_backbone.*', '_branches.*', ...}})
  planner           PPGeo waypoint planner ('perception.', 'join.', 'decoder.', 'output.')

Networks no checkpoint covers are built from seeded random weights and marked UNTRAINED in the
manifest. Exit status: 0 on success, 1 on an export/verification failure, 2 on bad arguments.
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m ppgeo_export",
        description="Export PPGeo networks to ONNX with a manifest and golden fixtures for ppgeo-rt.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="models", help="output folder (default: models)")
    p.add_argument("--checkpoint", "-c", action="append", default=[], metavar="[KIND:]PATH",
                   help="a PPGeo checkpoint to load (repeatable)")
    p.add_argument("--untrained", action="store_true",
                   help="export seeded random weights for every network (no checkpoints)")
    p.add_argument("--seed", type=int, default=0, help="seed for untrained weights (default 0)")
    p.add_argument("--frames", metavar="DIR", help="real camera frames (jpg/png) to add to the golden fixtures")
    p.add_argument("--calibration-frames", metavar="DIR",
                   help="real camera frames (jpg/png) to calibrate int8 on: writes <net>.int8.onnx "
                        "(onnxruntime QDQ) and the activation scales into the manifest")
    p.add_argument("--calibration-count", type=int, default=8, metavar="N",
                   help="calibrate on N frames spread over DIR, and check int8 on N others (default 8)")
    p.add_argument("--check-frames", metavar="DIR",
                   help="check int8 against fp32 on up to 2N frames spread over DIR instead (another "
                        "recording than the calibration's: a fairer test of frames int8 has not seen)")
    p.add_argument("--trust-checkpoints", action="store_true",
                   help="allow full unpickling of checkpoints that are not weights-only")
    p.add_argument("--quiet", "-q", action="store_true", help="only print errors")
    args = p.parse_args(argv)

    if args.untrained and args.checkpoint:
        p.error("--untrained and --checkpoint exclude each other")
    if args.check_frames and not args.calibration_frames:
        p.error("--check-frames needs --calibration-frames")
    if not args.untrained and not args.checkpoint:
        p.error("give --checkpoint [KIND:]PATH (repeatable), or --untrained for seeded random weights")

    def log(msg: str) -> None:
        if not args.quiet or msg.startswith("error"):
            print(msg, file=sys.stderr, flush=True)

    # Imported here so that --help and argument errors answer at once, without loading torch.
    from .checkpoints import CheckpointError, load_checkpoint
    from .exporter import ExportError, export_all

    try:
        cks = [load_checkpoint(spec, trust=args.trust_checkpoints) for spec in args.checkpoint]
        for ck in cks:
            log(f"checkpoint {ck.path}: {ck.kind} -> {', '.join(sorted(ck.parts))}")
        export_all(args.out, cks, seed=args.seed, frames_dir=args.frames,
                   calibration_dir=args.calibration_frames, calibration_count=args.calibration_count,
                   check_dir=args.check_frames, log=log)
    except (CheckpointError, ExportError) as e:
        log(f"error: {e}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
