"""Static int8 calibration of the exported networks on real camera frames.

For every fp32 file with convolutions, onnxruntime's static quantiser (MinMax over the calibration
frames) writes a QDQ copy, `<stem>.int8.onnx`: symmetric int8 activations per tensor, symmetric
int8 weights per output channel, only the convolutions' inputs quantised, as the runtime does
(qdq.py). That copy is the reference of the runtime's own int8 arithmetic. The activation scale it
uses at each convolution's input is read back from it and recorded in the manifest, so that
ppgeo-rt's own int8 path quantises exactly where and how onnxruntime does (weights are
re-quantised per channel at load, from the fp32 file, by the same symmetric rule).

Where every convolution in int8 would be too far from fp32, the export keeps the most harmful ones
in float (float_convs.py): both copies leave them out, they get no scale, and the runtime computes
them in float too.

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

from . import float_convs, preprocess, qdq
from .accuracy import BOUND, within_bound
from .checkpoints import sha256_file
from .judge import JUDGED, Judge, feature_maps

SCHEME = ("onnxruntime quantize_static, QDQ, MinMax calibration; activations int8 symmetric per "
          "tensor, weights int8 symmetric per output channel; Conv only")
SCHEME_U8S8 = ("onnxruntime quantize_static, QDQ, MinMax calibration; activations uint8 asymmetric per "
               "tensor, weights int8 symmetric per output channel; Conv only")


def calibration_inputs(file: str, frames: list[tuple[str, np.ndarray]],
                       out_dir: str | None = None) -> list[dict[str, np.ndarray]] | None:
    """The inputs each network with convolutions sees on `frames` (consecutive pairs for PoseNet;
    the fp32 encoder's feature maps, from `out_dir`, for the motion head); None for the CILRS and
    planner heads, which have none."""
    xs = [preprocess.to_tensor(rgb) for _, rgb in frames]
    if file in ("encoder.onnx", "depth.onnx"):
        return [{"image": x} for x in xs]
    if file == "pose.onnx":
        return [{"image_pair": np.concatenate([a, b], axis=1)} for a, b in zip(xs, xs[1:])]
    if file == "motion.onnx":
        if out_dir is None:
            raise ValueError("the motion head's calibration inputs need the exported encoder (out_dir)")
        return [{"feature_map": f} for f in feature_maps(out_dir, xs)]
    return None


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over a list of input dicts."""

    def __init__(self, inputs: list[dict[str, np.ndarray]]):
        self._it = iter(inputs)

    def get_next(self):
        return next(self._it, None)


def quantize(fp32_path: str, int8_path: str, inputs: list[dict[str, np.ndarray]],
             u8_activations: bool = False, exclude: list[str] = ()) -> dict[str, float] | None:
    """Write the QDQ copy of `fp32_path` calibrated on `inputs`, the Conv nodes `exclude` left in
    float; return {conv node: input scale} for the symmetric scheme (None for u8 activations, whose
    zero points are not ours).

    The symmetric copy is the reference of the runtime's arithmetic, so it quantises where the
    runtime does: each convolution's input and weights, not its output (the runtime dequantises the
    i32 sums to f32, adds the bias and applies the ReLU in float), and nothing but convolutions
    reads the quantised input (`qdq.conv_inputs_only`). The u8s8 copy keeps onnxruntime's default
    layout, the one its fastest kernels fuse."""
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
                            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=list(exclude),
                            extra_options={"ActivationSymmetric": not u8_activations, "WeightSymmetric": True,
                                           "OpTypesToExcludeOutputQuantization": [] if u8_activations else ["Conv"]})
        finally:
            os.chdir(cwd)
    if u8_activations:
        return None
    m = onnx.load(int8_path)
    qdq.conv_inputs_only(m)
    onnx.save(m, int8_path)
    return conv_input_scales(int8_path)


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
    copies as file entries of their own (precision int8, and u8s8 for the bench's peer). Where
    every convolution in int8 would be too far from fp32 on these frames, the ones to keep in float
    are chosen first (float_convs), and both copies leave them in float."""
    for file in list(files):
        inputs = calibration_inputs(file, frames, out_dir)
        if inputs is None:
            continue
        t = time.monotonic()
        fp32 = os.path.join(out_dir, file)
        ref = file[:-len(".onnx")] + ".int8.onnx"
        scales = quantize(fp32, os.path.join(out_dir, ref), inputs)
        choice = float_convs.choose(os.path.join(out_dir, ref), fp32, Judge(out_dir, file, frames), log=log)
        exclude = choice["float_convolutions"]
        if exclude:
            scales = quantize(fp32, os.path.join(out_dir, ref), inputs, exclude=exclude)
        files[file]["int8"] = {"reference": ref, "scheme": SCHEME,
                               "calibration_frames": [n for n, _ in frames], "activation_scales": scales,
                               "float_convolutions": exclude, "selection": choice}
        u8s8 = file[:-len(".onnx")] + ".u8s8.onnx"
        quantize(fp32, os.path.join(out_dir, u8s8), inputs, u8_activations=True, exclude=exclude)
        for copy, precision, scheme in ((ref, "int8", SCHEME), (u8s8, "u8s8", SCHEME_U8S8)):
            files[copy] = {**{k: files[file][k] for k in ("inputs", "outputs", "weights")},
                           "sha256": sha256_file(os.path.join(out_dir, copy)),
                           "bytes": os.path.getsize(os.path.join(out_dir, copy)),
                           "precision": precision, "scheme": scheme, "quantized_from": file}
        log(f"int8: {file} -> {ref} and {u8s8}, {len(scales)} convolutions calibrated on {len(frames)} frames"
            + (f", {len(exclude)} kept in float" if exclude else "") + f" ({time.monotonic() - t:.1f} s)")


def evaluate(out_dir: str, frames: list[tuple[str, np.ndarray]]) -> dict:
    """onnxruntime int8 copies against fp32 on `frames` (frames the calibration did not see):
    the policy's control and waypoints with the int8 encoder, DepthNet's median relative depth
    error, PoseNet's motion. The runtime's "auto" picks int8 only if this is within BOUND."""
    worst = {}
    for file in JUDGED:
        worst.update(Judge(out_dir, file, frames).worst(os.path.join(out_dir, file[:-len(".onnx")] + ".int8.onnx")))
    return {"frames": [n for n, _ in frames], "reference": "onnxruntime int8 copies vs fp32",
            "bound": dict(BOUND), "worst": worst, "within_bound": within_bound(worst)}
