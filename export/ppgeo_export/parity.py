"""An exported file against its torch module: onnxruntime (float32) vs torch in float64.

Float32 rounding error grows with the magnitude of the tensor it accumulates in, not with each
element's own value: a convolution output's error is of order eps32 times the size of the terms
summed, which the tensor's largest value measures. So each output tensor is bounded at its own
scale:

    max |got - ref| <= TOLERANCE * max(1, max |ref|)

absolute for unit-scale tensors, relative to the largest value above. Correct files measure
1e-7 to 4e-6 of that scale (ResNet-34 feature maps, DepthNet); a wrong weight, layer, channel
order or normalisation is off by far more than TOLERANCE.
"""
from __future__ import annotations

import copy

import numpy as np
import onnxruntime
import torch

from .errors import ExportError
from .networks import Network
from .ort import run_ort

TOLERANCE = 2e-5


def _flatten_outputs(out) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out]
    return list(out)


def run_torch(net: Network, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reference: the torch module evaluated in float64.

    Torch and onnxruntime accumulate a float32 ResNet-34 in different orders, so two correct
    float32 implementations differ by about the bound itself; float64 is exact to far below it and
    measures the ONNX file's own float32 error.
    """
    if net.reference is None:
        net.reference = copy.deepcopy(net.graph).double().eval()
    with torch.no_grad():
        out = net.reference(*[torch.from_numpy(inputs[n]).double() for n in net.inputs])
    return {name: o.numpy() for name, o in zip(net.outputs, _flatten_outputs(out))}


def scaled_difference(ref: np.ndarray, got: np.ndarray) -> float:
    """max |got - ref| / max(1, max |ref|) over one output tensor."""
    if ref.size == 0:
        return 0.0
    ref = ref.astype(np.float64)
    scale = max(1.0, float(np.abs(ref).max()))
    return float(np.abs(got.astype(np.float64) - ref).max()) / scale


def verify(net: Network, sess: onnxruntime.InferenceSession, inputs: dict[str, np.ndarray]) -> float:
    """Check every output of `sess` against the float64 reference on `inputs`; return the worst
    scaled difference, or raise ExportError above TOLERANCE."""
    ref = run_torch(net, inputs)
    got = run_ort(sess, inputs)
    worst = 0.0
    for name in net.outputs:
        if ref[name].shape != got[name].shape:
            raise ExportError(f"{net.file}: output {name} has shape {got[name].shape} in onnxruntime "
                              f"but {ref[name].shape} in torch")
        if not np.all(np.isfinite(got[name])):
            raise ExportError(f"{net.file}: output {name} is not finite in onnxruntime")
        diff = scaled_difference(ref[name], got[name])
        if diff > TOLERANCE:
            raise ExportError(f"{net.file}: onnxruntime differs from the torch float64 reference on "
                              f"{name} by {diff:.3g} of the tensor's scale max(1, max |ref|) = "
                              f"{max(1.0, float(np.abs(ref[name]).max())):.3g} (tolerance {TOLERANCE:g})")
        worst = max(worst, diff)
    return worst
