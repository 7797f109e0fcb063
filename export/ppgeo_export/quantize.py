"""Static int8 calibration of the exported networks on real camera frames.

For every fp32 file with convolutions, onnxruntime's static quantiser (MinMax over the calibration
frames) writes a QDQ copy, `<stem>.int8.onnx`: symmetric int8 activations per tensor, symmetric
int8 weights per output channel, only the convolutions quantised. That copy is the int8 reference
the reference of the runtime's own int8 arithmetic. The activation scale that copy uses at each
convolution's input is read back from it and recorded in the manifest, so that ppgeo-rt's own int8
path quantises exactly where and how onnxruntime does (weights are re-quantised per channel at
load, from the fp32 file, by the same symmetric rule).

A second QDQ copy, `<stem>.u8s8.onnx`, calibrated on the same frames, has asymmetric uint8
activations (s8 weights per channel as before): the layout onnxruntime's x86 kernels run fastest,
so it is the int8 peer a user of onnxruntime would pick, and the one `ppgeo-bench` times.
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np
import onnx
from onnx import numpy_helper

from . import preprocess
from .accuracy import BOUND, within_bound
from .checkpoints import sha256_file
from .ort import ort_session

SCHEME = ("onnxruntime quantize_static, QDQ, MinMax calibration; activations int8 symmetric per "
          "tensor, weights int8 symmetric per output channel; Conv only")
SCHEME_U8S8 = ("onnxruntime quantize_static, QDQ, MinMax calibration; activations uint8 asymmetric per "
               "tensor, weights int8 symmetric per output channel; Conv only")


def calibration_inputs(file: str, frames: list[tuple[str, np.ndarray]]) -> list[dict[str, np.ndarray]] | None:
    """The inputs each network sees on `frames` (consecutive pairs for PoseNet); None for the
    head networks, whose inputs are features rather than images."""
    xs = [preprocess.to_tensor(rgb) for _, rgb in frames]
    if file in ("encoder.onnx", "depth.onnx"):
        return [{"image": x} for x in xs]
    if file == "pose.onnx":
        return [{"image_pair": np.concatenate([a, b], axis=1)} for a, b in zip(xs, xs[1:])]
    return None


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over a list of input dicts."""

    def __init__(self, inputs: list[dict[str, np.ndarray]]):
        self._it = iter(inputs)

    def get_next(self):
        return next(self._it, None)


def quantize(fp32_path: str, int8_path: str, inputs: list[dict[str, np.ndarray]],
             u8_activations: bool = False) -> dict[str, float] | None:
    """Write the QDQ copy of `fp32_path` calibrated on `inputs`; return {conv node: input scale}
    for the symmetric scheme (None for u8 activations, whose zero points are not ours)."""
    import logging
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    # Its advice to pre-process (shape inference) concerns dynamic shapes; ours are static.
    logging.getLogger().setLevel(logging.ERROR)
    fp32_path, int8_path = os.path.abspath(fp32_path), os.path.abspath(int8_path)
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        # The calibrator writes an augmented model into the working directory: keep it out of the
        # models folder.
        os.chdir(tmp)
        try:
            quantize_static(fp32_path, int8_path, _Reader(inputs), quant_format=QuantFormat.QDQ,
                            op_types_to_quantize=["Conv"], per_channel=True,
                            activation_type=QuantType.QUInt8 if u8_activations else QuantType.QInt8,
                            weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"ActivationSymmetric": not u8_activations, "WeightSymmetric": True})
        finally:
            os.chdir(cwd)
    return None if u8_activations else conv_input_scales(int8_path)


def conv_input_scales(int8_path: str) -> dict[str, float]:
    """{Conv node name: scale of the DequantizeLinear feeding its input 0} in a QDQ model."""
    m = onnx.load(int8_path)
    inits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    producer = {o: n for n in m.graph.node for o in n.output}
    scales = {}
    for n in m.graph.node:
        if n.op_type != "Conv":
            continue
        dq = producer.get(n.input[0])
        if dq is None or dq.op_type != "DequantizeLinear":
            continue
        scale = inits[dq.input[1]]
        zero = inits[dq.input[2]] if len(dq.input) > 2 and dq.input[2] else np.zeros(1)
        if scale.size != 1 or np.any(zero != 0):
            raise ValueError(f"{int8_path}: {n.name} input is not per-tensor symmetric")
        scales[n.name] = float(scale.reshape(()))
    return scales


def calibrate_int8(out_dir: str, files: dict, frames: list[tuple[str, np.ndarray]], log=print) -> None:
    """Add each conv network's int8 calibration to its manifest entry, and its onnxruntime QDQ
    copies as file entries of their own (precision int8, and u8s8 for the bench's peer)."""
    for file in list(files):
        inputs = calibration_inputs(file, frames)
        if inputs is None:
            continue
        t = time.monotonic()
        ref = file[:-len(".onnx")] + ".int8.onnx"
        scales = quantize(os.path.join(out_dir, file), os.path.join(out_dir, ref), inputs)
        files[file]["int8"] = {"reference": ref, "scheme": SCHEME,
                               "calibration_frames": [n for n, _ in frames], "activation_scales": scales}
        u8s8 = file[:-len(".onnx")] + ".u8s8.onnx"
        quantize(os.path.join(out_dir, file), os.path.join(out_dir, u8s8), inputs, u8_activations=True)
        for copy, precision, scheme in ((ref, "int8", SCHEME), (u8s8, "u8s8", SCHEME_U8S8)):
            files[copy] = {**{k: files[file][k] for k in ("inputs", "outputs", "weights")},
                           "sha256": sha256_file(os.path.join(out_dir, copy)),
                           "bytes": os.path.getsize(os.path.join(out_dir, copy)),
                           "precision": precision, "scheme": scheme, "quantized_from": file}
        log(f"int8: {file} -> {ref} and {u8s8}, {len(scales)} convolutions calibrated on {len(frames)} frames "
            f"({time.monotonic() - t:.1f} s)")


def evaluate(out_dir: str, frames: list[tuple[str, np.ndarray]]) -> dict:
    """onnxruntime int8 copies against fp32 on `frames` (frames the calibration did not see):
    the policy's control and waypoints with the int8 encoder, DepthNet's median relative depth
    error, PoseNet's motion. The runtime's "auto" picks int8 only if this is within BOUND."""
    s = {f: ort_session(os.path.join(out_dir, f))
         for f in ("encoder.onnx", "encoder.int8.onnx", "cilrs.onnx", "planner.onnx",
                   "depth.onnx", "depth.int8.onnx", "pose.onnx", "pose.int8.onnx")}
    worst = {"control": 0.0, "waypoints_m": 0.0, "depth_median_rel": 0.0, "motion": 0.0}
    xs = [preprocess.to_tensor(rgb) for _, rgb in frames]
    for i, x in enumerate(xs):
        command = np.zeros((1, 4), np.float32)
        command[0, i % 4] = 1.0
        speed = np.array([[5.0]], np.float32)
        outs = []
        for enc in ("encoder.onnx", "encoder.int8.onnx"):
            feature, _ = s[enc].run(None, {"image": x})
            control = s["cilrs.onnx"].run(["control"], {"feature": feature, "speed": speed, "command": command})[0]
            waypoints = s["planner.onnx"].run(None, {"feature": feature})[0]
            outs.append((control, waypoints))
        worst["control"] = max(worst["control"], float(np.abs(outs[0][0] - outs[1][0]).max()))
        worst["waypoints_m"] = max(worst["waypoints_m"], float(np.abs(outs[0][1] - outs[1][1]).max()))
        d32 = s["depth.onnx"].run(["depth"], {"image": x})[0]
        d8 = s["depth.int8.onnx"].run(["depth"], {"image": x})[0]
        worst["depth_median_rel"] = max(worst["depth_median_rel"], float(np.median(np.abs(d8 - d32) / d32)))
        pair = {"image_pair": np.concatenate([xs[i - 1] if i else x, x], axis=1)}
        m32 = s["pose.onnx"].run(["axisangle", "translation"], pair)
        m8 = s["pose.int8.onnx"].run(["axisangle", "translation"], pair)
        worst["motion"] = max(worst["motion"], *(float(np.abs(a - b).max()) for a, b in zip(m32, m8)))
    within = within_bound(worst)
    return {"frames": [n for n, _ in frames], "reference": "onnxruntime int8 copies vs fp32",
            "bound": dict(BOUND), "worst": worst, "within_bound": within}
