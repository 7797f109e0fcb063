"""A network traced to an ONNX file: opset 17, static batch 1, checked by the ONNX checker."""
from __future__ import annotations

import warnings

import onnx
import torch

from .networks import Network

OPSET = 17


def export_onnx(net: Network, path: str, example: dict[str, torch.Tensor]) -> None:
    net.graph.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net.graph, tuple(example.values()), path, input_names=list(net.inputs),
                          output_names=net.outputs, opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    # torch.onnx.export restores the wrapper's own train flag recursively, which would flip the
    # BatchNorms inside back to training mode.
    net.graph.eval()
    onnx.checker.check_model(onnx.load(path))
