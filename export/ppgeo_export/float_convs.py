"""Which convolutions an int8 network keeps in float, so that it stays within the accuracy bound.

Trained weights can put int8 outside the bound where random ones do not: a few convolutions (the
ones whose activations have long tails, or whose errors the heads amplify) carry most of the error.
The export finds them per release, on the calibration frames:

1. quantise every convolution; if the copy uses at most `SELECTION_MARGIN` of the bound, keep it;
2. else measure each convolution's own error: the copy with only that one in int8;
3. put the worst in float one at a time, most harmful first, until the copy uses at most
   `SELECTION_MARGIN` of the bound.

The margin is there because the frames the calibration measured cannot show clipping: the held-out
check, on other frames, is what decides whether the runtime's "auto" takes int8. The candidates are
built from one QDQ copy by putting the chosen convolutions back to their fp32 inputs, weights and
bias (`qdq.with_float_convs`), which is what onnxruntime's quantiser writes when told to exclude
them: the scales of the others do not depend on which are excluded (MinMax over the fp32
activations).
"""
from __future__ import annotations

import time

import numpy as np
import onnx
from onnx import shape_inference

from .judge import Judge, share_of_bound
from .qdq import with_float_convs

#: The share of the bound the chosen copy may use on the calibration frames.
SELECTION_MARGIN = 0.5


def conv_macs(fp32: onnx.ModelProto) -> dict[str, int]:
    """{Conv node: multiply-adds per run}, from the fp32 model's inferred shapes."""
    inferred = shape_inference.infer_shapes(fp32)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(inferred.graph.value_info) + list(inferred.graph.output)}
    inits = {t.name: list(t.dims) for t in fp32.graph.initializer}
    macs = {}
    for n in fp32.graph.node:
        if n.op_type == "Conv":
            out, w = shapes[n.output[0]], inits[n.input[1]]
            macs[n.name] = int(np.prod(out)) * int(np.prod(w[1:]))
    return macs


def choose(qdq_path: str, fp32_path: str, judge: Judge, log=print) -> dict:
    """The convolutions to keep in float, most harmful first, and what the choice measured."""
    t = time.monotonic()
    qdq, fp32 = onnx.load(qdq_path), onnx.load(fp32_path)
    macs = conv_macs(fp32)
    convs = [n.name for n in fp32.graph.node if n.op_type == "Conv"]
    every = judge.worst(qdq.SerializeToString())
    result = {"margin": SELECTION_MARGIN, "frames": len(judge.inputs), "every_conv_int8": every,
              "float_convolutions": [], "float_macs_share": 0.0, "chosen": every}
    if not judge.bounded() or share_of_bound(every) <= SELECTION_MARGIN:
        return result
    log(f"int8: {judge.file}: every convolution in int8 uses {share_of_bound(every):.0%} of the bound on "
        f"{len(judge.inputs)} calibration frames; measuring each of {len(convs)} alone")
    alone = {}
    for k, c in enumerate(convs, 1):
        alone[c] = share_of_bound(judge.worst(with_float_convs(qdq, fp32, set(convs) - {c})))
        if k % 12 == 0 or k == len(convs):
            log(f"int8: {judge.file}: {k}/{len(convs)} measured ({time.monotonic() - t:.0f} s)")
    # Most harmful first; the name breaks ties, so the order is the same on every run.
    order = sorted(convs, key=lambda c: (-alone[c], c))
    chosen, worst = [], every
    for c in order:
        chosen.append(c)
        worst = judge.worst(with_float_convs(qdq, fp32, chosen))
        if share_of_bound(worst) <= SELECTION_MARGIN:
            break
    share = sum(macs[c] for c in chosen) / sum(macs.values())
    log(f"int8: {judge.file}: {len(chosen)} of {len(convs)} convolutions kept in float ({share:.0%} of the "
        f"multiply-adds), now {share_of_bound(worst):.0%} of the bound ({time.monotonic() - t:.0f} s)")
    result.update(float_convolutions=chosen, float_macs_share=round(share, 4), chosen=worst,
                  alone={c: round(alone[c], 4) for c in order})
    return result
