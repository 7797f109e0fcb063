"""Edits of onnxruntime's QDQ copies, so that they quantise exactly where ppgeo-rt does.

ppgeo-rt quantises inside each int8 convolution: its input (with the calibrated scale) and its
weights; what else reads the same tensor (a residual Add, a max-pool) reads the float value.
onnxruntime's QDQ quantiser instead rounds the tensor once for all its readers (one
QuantizeLinear/DequantizeLinear pair). `conv_inputs_only` gives the other readers the float tensor
back; `with_float_convs` puts chosen convolutions back in float altogether.
"""
from __future__ import annotations

import onnx


def conv_inputs_only(m: onnx.ModelProto) -> None:
    """Make every reader of a quantised activation other than an int8 Conv (one with dequantised
    weights) read the float tensor: the residual Adds, the max-pool, and the convolutions
    onnxruntime was told to exclude but still feeds the rounded tensor where another one shares it."""
    producer = {o: n for n in m.graph.node for o in n.output}

    def float_source(t: str) -> str | None:
        dq = producer.get(t)
        if dq is None or dq.op_type != "DequantizeLinear":
            return None
        q = producer.get(dq.input[0])
        return q.input[0] if q is not None and q.op_type == "QuantizeLinear" else None

    def int8_conv(n) -> bool:
        w = producer.get(n.input[1]) if len(n.input) > 1 else None
        return n.op_type == "Conv" and w is not None and w.op_type == "DequantizeLinear"

    for n in m.graph.node:
        if int8_conv(n) or n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            continue
        for i, t in enumerate(n.input):
            src = float_source(t)
            if src is not None:
                n.input[i] = src
    for o in m.graph.output:
        if float_source(o.name) is not None:
            raise ValueError(f"graph output {o.name} is a dequantised tensor")
    prune(m)


def with_float_convs(qdq: onnx.ModelProto, fp32: onnx.ModelProto, names) -> bytes:
    """`qdq` (a QDQ copy of `fp32`) with the Conv nodes `names` computed in float again, serialised."""
    names = set(names)
    m = onnx.ModelProto()
    m.CopyFrom(qdq)
    fp32_convs = {n.name: n for n in fp32.graph.node if n.op_type == "Conv"}
    inits = {t.name: t for t in fp32.graph.initializer}
    missing = names - set(fp32_convs)
    if missing:
        raise ValueError(f"no such Conv in the fp32 model: {sorted(missing)}")
    for n in m.graph.node:
        if n.op_type != "Conv" or n.name not in names:
            continue
        src = fp32_convs[n.name]
        new_inputs = [src.input[0]]  # the float activation: the QDQ copy quantises it, it is still there
        for t in src.input[1:]:
            # Under a fresh name: the QDQ copy reuses some original names for its dequantised tensors.
            w = onnx.TensorProto()
            w.CopyFrom(inits[t])
            w.name = f"{n.name}/float/{t}"
            m.graph.initializer.append(w)
            new_inputs.append(w.name)
        del n.input[:]
        n.input.extend(new_inputs)
    prune(m)
    return m.SerializeToString()


def prune(m: onnx.ModelProto) -> None:
    """Drop the nodes and initializers nothing reads any more (orphaned Q/DQ pairs)."""
    outputs = {o.name for o in m.graph.output}
    while True:
        read = outputs | {i for n in m.graph.node for i in n.input}
        dead = [n for n in m.graph.node if not any(o in read for o in n.output)]
        if not dead:
            break
        for n in dead:
            m.graph.node.remove(n)
    read = {i for n in m.graph.node for i in n.input}
    for t in [t for t in m.graph.initializer if t.name not in read]:
        m.graph.initializer.remove(t)
