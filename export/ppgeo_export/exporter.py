"""The whole export step, `export_all`: build (or load) the six networks, trace each to ONNX, check
every file in onnxruntime against torch in float64 on the same inputs, write the golden fixtures,
optionally calibrate int8, then write `manifest.json`.

Each step is its own module: networks (building and loading), tracing (ONNX files), ort
(onnxruntime sessions), parity (the float64 check), frames, golden, quantize (int8), manifest.
"""
from __future__ import annotations

import os
import time

import torch

from . import INPUT_HEIGHT, INPUT_WIDTH, quantize
from .checkpoints import Checkpoint
from .errors import ExportError
from .frames import load_calibration_frames, load_frames, odd_size_frame, synthetic_frames
from .golden import write_golden
from .manifest import file_entry, untrained_files, write_manifest
from .networks import build_networks, example_inputs
from .ort import ort_session
from .parity import verify
from .tracing import export_onnx

__all__ = ["ExportError", "export_all"]


def export_all(out_dir: str, checkpoints: list[Checkpoint], seed: int = 0,
               frames_dir: str | None = None, height: int = INPUT_HEIGHT, width: int = INPUT_WIDTH,
               calibration_dir: str | None = None, calibration_count: int = 8, check_dir: str | None = None,
               log=print) -> dict:
    if (height, width) != (INPUT_HEIGHT, INPUT_WIDTH):
        raise ExportError(f"input {width}x{height} is not supported: PPGeo networks take "
                          f"{INPUT_WIDTH}x{INPUT_HEIGHT} (the preprocessing crop is fixed)")
    if check_dir and (not calibration_dir or os.path.realpath(check_dir) == os.path.realpath(calibration_dir)):
        raise ExportError(f"--check-frames {check_dir}: give it with --calibration-frames, and another "
                          "recording than the calibration's")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.monotonic()
    nets = build_networks(checkpoints, seed, height, width, log=log)
    g = torch.Generator().manual_seed(seed + 100)
    sessions, files = {}, {}
    for k, net in enumerate(nets, 1):
        t = time.monotonic()
        path = os.path.join(out_dir, net.file)
        example = example_inputs(net, g)
        export_onnx(net, path, example)
        sess = ort_session(path)
        diff = verify(net, sess, {n: v.numpy() for n, v in example.items()})
        sessions[net.file] = sess
        files[net.file] = file_entry(out_dir, net, sess)
        log(f"[{k}/{len(nets)}] {net.file}: ok, onnxruntime vs torch (f64) max diff {diff:.2e} "
            f"of the tensor's scale ({time.monotonic() - t:.1f} s)")
    frames = synthetic_frames() + [odd_size_frame()]
    sequences = [[n for n, _ in frames if n.startswith("synthetic_")]]
    if frames_dir:
        real = load_frames(frames_dir)
        frames += real
        sequences.append([n for n, _ in real])
    write_golden(out_dir, nets, sessions, frames, sequences, log=log)
    int8 = None
    if calibration_dir:
        calibration, held_out = load_calibration_frames(calibration_dir, calibration_count)
        if check_dir:
            held_out = load_frames(check_dir, limit=2 * calibration_count, spread=True)
        quantize.calibrate_int8(out_dir, files, calibration, log=log)
        int8 = quantize.evaluate(out_dir, held_out)
        w = int8["worst"]
        log(f"int8 vs fp32 (onnxruntime) on {len(held_out)} held-out frames: control {w['control']:.2e}, "
            f"waypoints {w['waypoints_m']:.2e} m, depth median rel {w['depth_median_rel']:.2e}: "
            + ("within" if int8["within_bound"] else "OUTSIDE") + " the bound")
    manifest = write_manifest(out_dir, files, height, width, int8)
    untrained = untrained_files(files)
    log(f"wrote {out_dir}/manifest.json ({len(files)} networks, {time.monotonic() - t0:.1f} s)"
        + (f"; UNTRAINED: {', '.join(untrained)}" if untrained else ""))
    return manifest
