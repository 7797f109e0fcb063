"""`manifest.json`: what the export wrote and how the runtime must use it.

Every file with its hash, I/O and weights' provenance; the input and preprocessing; the golden
fixtures; the accuracy bound reduced-precision paths are held to; the int8 check, when the export
calibrated; the tool versions.
"""
from __future__ import annotations

import json
import os
import platform

import numpy as np
import onnx
import onnxruntime
import torch

from . import preprocess
from .accuracy import BOUND
from .checkpoints import sha256_file
from .networks import Network
from .ort import io_spec
from .policy import COMMANDS
from .tracing import OPSET

MANIFEST_SCHEMA = 1


def file_entry(out_dir: str, net: Network, sess: onnxruntime.InferenceSession) -> dict:
    """The manifest entry of an fp32 file just exported and verified."""
    path = os.path.join(out_dir, net.file)
    entry = {
        "sha256": sha256_file(path),
        "bytes": os.path.getsize(path),
        "inputs": io_spec(sess.get_inputs()),
        "outputs": io_spec(sess.get_outputs()),
        "precision": "fp32",
        "weights": net.weights,
    }
    if net.feature_source is not None:
        entry["feature_source"] = net.feature_source
    return entry


def untrained_files(files: dict) -> list[str]:
    return [f for f, e in files.items() if not e["weights"]["trained"]]


def write_manifest(out_dir: str, files: dict, height: int, width: int, int8: dict | None) -> dict:
    """Write `out_dir/manifest.json` for `files` (the golden index must already be written)."""
    untrained = untrained_files(files)
    manifest = {
        "schema": MANIFEST_SCHEMA,
        "producer": "ppgeo_export",
        "untrained": bool(untrained),
        "untrained_files": untrained,
        "input": {"height": height, "width": width, "channels": 3, "range": [0.0, 1.0]},
        "preprocessing": preprocess.describe(),
        "opset": OPSET,
        "files": files,
        "golden": {"index": "golden/index.json",
                   "sha256": sha256_file(os.path.join(out_dir, "golden", "index.json"))},
        "commands": list(COMMANDS),
        "accuracy_bound": dict(BOUND),
        **({"int8": int8} if int8 else {}),
        "tools": tool_versions(),
    }
    with open(os.path.join(out_dir, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
        f.write("\n")
    return manifest


def tool_versions() -> dict:
    from importlib.metadata import version
    return {"python": platform.python_version(), "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
            "ppgeo_export": version("ppgeo-export") if _installed("ppgeo-export") else "source"}


def _installed(dist: str) -> bool:
    from importlib.metadata import PackageNotFoundError, version
    try:
        version(dist)
        return True
    except PackageNotFoundError:
        return False
