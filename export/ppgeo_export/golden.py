"""Golden fixtures (`golden/`): frames, their preprocessed inputs and every network's onnxruntime
outputs as raw little-endian tensors, indexed by `golden/index.json`.

Each output is checked against the torch float64 reference before it is written. The index's
`tolerance.outputs_vs_onnxruntime` is the bound the runtime's parity tests hold their own outputs
to against these files: max |got - want| / max(1, |want|) per element.
"""
from __future__ import annotations

import json
import os

import numpy as np

from . import preprocess
from .networks import Network
from .ort import run_ort
from .parity import verify
from .policy import COMMANDS

GOLDEN_SCHEMA = 1
RUNTIME_TOLERANCE = 1e-4


def write_tensor(root: str, rel: str, a: np.ndarray) -> dict:
    path = os.path.join(root, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    a = np.ascontiguousarray(a)
    a.astype(a.dtype.newbyteorder("<")).tofile(path)
    return {"file": rel, "shape": list(a.shape), "dtype": {"float32": "f32", "uint8": "u8"}[a.dtype.name]}


def write_golden(out_dir: str, nets: list[Network], sessions: dict, frames: list[tuple[str, np.ndarray]],
                 sequences: list[list[str]], log=print) -> dict:
    root = os.path.join(out_dir, "golden")
    by_file = {n.file: n for n in nets}
    fixtures, pairs, worst = [], [], 0.0
    inputs_by_name = {}
    for i, (name, rgb) in enumerate(frames):
        x = preprocess.to_tensor(rgb)
        inputs_by_name[name] = x
        entry = {"name": name,
                 "frame": {**write_tensor(root, f"{name}/frame.u8", rgb), "format": "RGB8",
                           "width": int(rgb.shape[1]), "height": int(rgb.shape[0])},
                 "input": write_tensor(root, f"{name}/input.f32", x)}
        enc = run_ort(sessions["encoder.onnx"], {"image": x})
        speed = np.array([[2.5 * i + 1.0]], np.float32)
        command = np.zeros((1, 4), np.float32)
        command[0, i % 4] = 1.0
        per_net = {
            "encoder.onnx": {"image": x},
            "motion.onnx": {"feature_map": enc["feature_map"]},
            "cilrs.onnx": {"feature": enc["feature"], "speed": speed, "command": command},
            "planner.onnx": {"feature": enc["feature"]},
            "depth.onnx": {"image": x},
        }
        entry["cilrs_inputs"] = {"speed": float(speed[0, 0]), "command": COMMANDS[i % 4]}
        entry["outputs"] = {}
        for file, ins in per_net.items():
            worst = max(worst, verify(by_file[file], sessions[file], ins))
            outs = run_ort(sessions[file], ins)
            stem = file[:-5]
            entry["outputs"][stem] = {k: write_tensor(root, f"{name}/{stem}.{k}.f32", v) for k, v in outs.items()}
        fixtures.append(entry)
    for seq in sequences:
        for prev, cur in zip(seq, seq[1:]):
            pair = np.concatenate([inputs_by_name[prev], inputs_by_name[cur]], axis=1)
            worst = max(worst, verify(by_file["pose.onnx"], sessions["pose.onnx"], {"image_pair": pair}))
            outs = run_ort(sessions["pose.onnx"], {"image_pair": pair})
            rel = f"pairs/{prev}__{cur}"
            pairs.append({"prev": prev, "cur": cur,
                          "outputs": {"pose": {k: write_tensor(root, f"{rel}/pose.{k}.f32", v)
                                               for k, v in outs.items()}}})
    index = {"schema": GOLDEN_SCHEMA, "tolerance": {"outputs_vs_onnxruntime": RUNTIME_TOLERANCE,
                                                    "preprocessing": 1.0 / 255.0},
             "fixtures": fixtures, "pairs": pairs, "worst_torch_vs_onnxruntime": worst}
    with open(os.path.join(root, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    log(f"golden: {len(fixtures)} frames, {len(pairs)} pairs, torch vs onnxruntime max diff {worst:.2e}")
    return index
