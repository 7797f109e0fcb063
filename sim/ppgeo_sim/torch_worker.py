"""The torch reference driver's worker: runs in the export's Python environment (torch and
ppgeo_export), not the simulator's. It rebuilds the encoder and CILRS head exactly as the export
did (from the same checkpoints, or from the same seed for untrained weights), checks that against
the manifest, and answers one control per frame over stdin/stdout:

  in:  a JSON line {"width", "height", "speed_mps", "command"}, then width*height*3 BGR bytes
  out: a JSON line {"steer", "throttle", "brake", "pred_speed"}
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

COMMANDS = ["LEFT", "RIGHT", "STRAIGHT", "LANE_FOLLOW"]


def build(models: str, checkpoints: list):
    from ppgeo_export.checkpoints import load_checkpoint
    from ppgeo_export.networks import build_networks
    manifest = json.load(open(os.path.join(models, "manifest.json")))
    files = manifest["files"]
    cks = [load_checkpoint(spec) for spec in checkpoints]
    seed = files["encoder.onnx"]["weights"].get("untrained_seed", 0)
    nets = {n.file: n for n in build_networks(cks, seed, 160, 320, log=lambda m: print(m, file=sys.stderr))}
    for name in ("encoder.onnx", "cilrs.onnx"):
        want, got = files[name]["weights"], nets[name].weights
        same = (want.get("checkpoint_sha256") == got.get("checkpoint_sha256")
                and want.get("untrained_seed") == got.get("untrained_seed"))
        if not same:
            raise SystemExit(f"torch_worker: {name} in {models} was exported from {want}, "
                             f"these weights are {got}: give the same --checkpoint files as the export")
    return nets["encoder.onnx"].graph.eval(), nets["cilrs.onnx"].graph.eval()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", required=True)
    p.add_argument("--checkpoint", action="append", default=[])
    a = p.parse_args()
    torch.set_num_threads(1)
    encoder, cilrs = build(a.models, a.checkpoint)
    from ppgeo_export.preprocess import to_tensor
    out = sys.stdout.buffer
    out.write(b'{"ready": true}\n')
    out.flush()
    inp = sys.stdin.buffer
    with torch.no_grad():
        while True:
            line = inp.readline()
            if not line:
                return
            req = json.loads(line)
            n = req["width"] * req["height"] * 3
            bgr = np.frombuffer(inp.read(n), np.uint8).reshape(req["height"], req["width"], 3)
            x = torch.from_numpy(to_tensor(np.ascontiguousarray(bgr[..., ::-1])))
            feature, _ = encoder(x)
            onehot = torch.zeros(1, 4)
            onehot[0, COMMANDS.index(req["command"])] = 1.0
            control, pred = cilrs(feature, torch.tensor([[req["speed_mps"]]], dtype=torch.float32), onehot)
            c = control[0].tolist()
            out.write((json.dumps({"steer": 2.0 * c[0] - 1.0, "throttle": c[1], "brake": c[2],
                                   "pred_speed": float(pred[0, 0])}) + "\n").encode())
            out.flush()


if __name__ == "__main__":
    main()
