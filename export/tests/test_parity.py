"""The float64 parity check: large activations pass, wrong weights, channel order or normalisation fail.

The bound is max |onnxruntime - torch float64| <= TOLERANCE * max(1, max |ref|) per output tensor.
A checkpoint whose encoder feature map reaches ~1000 must export; the same export with one defect
in the file (or in the reference) must not.
"""
import copy
import os

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

import layouts
from ppgeo_export import preprocess
from ppgeo_export.checkpoints import load_checkpoint
from ppgeo_export.errors import ExportError
from ppgeo_export.exporter import export_all
from ppgeo_export.frames import synthetic_frames
from ppgeo_export.networks import build_networks
from ppgeo_export.ort import ort_session, run_ort
from ppgeo_export.parity import TOLERANCE, run_torch, scaled_difference, verify

# Scales the last residual branch of the visual encoder: its feature map then reaches ~1000 on the
# synthetic frames, where float32 rounding alone is ~1e-3 in absolute terms.
GAIN = 750.0


def large_activation_encoder() -> dict:
    obj = layouts.released_visual_encoder()
    sd = obj["state_dict"]
    for k in ("layer4.2.bn2.weight", "layer4.2.bn2.bias"):
        sd[k] = sd[k] * GAIN
    return obj


@pytest.fixture(scope="module")
def large_export(tmp_path_factory):
    d = tmp_path_factory.mktemp("large")
    path = str(d / "encoder.pth")
    torch.save(large_activation_encoder(), path)
    ck = load_checkpoint(path)
    out = str(d / "models")
    manifest = export_all(out, [ck], log=lambda m: None)
    encoder = next(n for n in build_networks([ck], 0, 160, 320, log=lambda m: None) if n.file == "encoder.onnx")
    image = preprocess.to_tensor(synthetic_frames()[0][1])
    return out, manifest, encoder, {"image": image}


def test_checkpoint_with_large_activations_exports(large_export):
    out, manifest, encoder, inputs = large_export
    assert manifest["files"]["encoder.onnx"]["weights"]["trained"] is True
    ref = run_torch(encoder, inputs)
    got = run_ort(ort_session(os.path.join(out, "encoder.onnx")), inputs)
    fmap_ref, fmap_got = ref["feature_map"], got["feature_map"].astype(np.float64)
    assert np.abs(fmap_ref).max() > 800
    # Far above 1e-4 in absolute terms and relative to the small elements...
    assert (np.abs(fmap_got - fmap_ref) / np.maximum(1.0, np.abs(fmap_ref))).max() > 1e-4
    # ...but float32 rounding at the tensor's scale, well inside the bound.
    assert scaled_difference(fmap_ref, fmap_got) < TOLERANCE / 4


def _corrupted_file(src: str, dst: str, edit) -> str:
    """A copy of `src` with `edit` applied to its first convolution's weights."""
    m = onnx.load(src)
    conv = next(n for n in m.graph.node if n.op_type == "Conv")
    t = next(t for t in m.graph.initializer if t.name == conv.input[1])
    t.CopyFrom(numpy_helper.from_array(edit(numpy_helper.to_array(t).copy()), t.name))
    onnx.save(m, dst)
    return dst


def _one_weight_off_by_one_percent(w):
    idx = np.unravel_index(np.abs(w).argmax(), w.shape)
    w[idx] *= 1.01
    return w


def _rgb_as_bgr(w):
    return np.ascontiguousarray(w[:, ::-1])


@pytest.mark.parametrize("edit", [_one_weight_off_by_one_percent, _rgb_as_bgr],
                         ids=["one_weight_off_by_1pct", "swapped_channel_order"])
def test_corrupted_file_fails_the_check(large_export, tmp_path, edit):
    out, _, encoder, inputs = large_export
    clean = verify(encoder, ort_session(os.path.join(out, "encoder.onnx")), inputs)
    assert clean < TOLERANCE / 4
    bad = ort_session(_corrupted_file(os.path.join(out, "encoder.onnx"), str(tmp_path / "bad.onnx"), edit))
    ref, got = run_torch(encoder, inputs), run_ort(bad, inputs)
    # One of the first convolution's 9408 weights off by 1% is already many times the bound.
    assert scaled_difference(ref["feature_map"], got["feature_map"]) > 10 * TOLERANCE
    with pytest.raises(ExportError, match="encoder.onnx: onnxruntime differs from the torch float64 reference"):
        verify(encoder, bad, inputs)


def test_reference_without_normalisation_fails_the_check(large_export):
    out, _, encoder, inputs = large_export
    wrong = copy.deepcopy(encoder)
    wrong.reference = copy.deepcopy(encoder.graph).double().eval()
    wrong.reference.encoder.mean.zero_()
    wrong.reference.encoder.std.fill_(1.0)
    with pytest.raises(ExportError, match="differs from the torch float64 reference"):
        verify(wrong, ort_session(os.path.join(out, "encoder.onnx")), inputs)
