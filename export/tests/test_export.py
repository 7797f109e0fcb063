"""The exported files: names, shapes, hashes, parity with torch, sane untrained outputs."""
import json
import os

import numpy as np
import onnxruntime as ort
import pytest
import torch

from ppgeo_export import preprocess
from ppgeo_export.accuracy import BOUND
from ppgeo_export.checkpoints import sha256_file
from ppgeo_export.frames import synthetic_frames
from ppgeo_export.networks import build_networks
from ppgeo_export.parity import TOLERANCE, run_torch, scaled_difference

EXPECTED = {
    "encoder.onnx": ({"image": [1, 3, 160, 320]}, {"feature": [1, 512], "feature_map": [1, 512, 5, 10]}),
    "motion.onnx": ({"feature_map": [1, 512, 5, 10]}, {"axisangle": [1, 2, 3], "translation": [1, 2, 3]}),
    "cilrs.onnx": ({"feature": [1, 512], "speed": [1, 1], "command": [1, 4]},
                   {"control": [1, 3], "pred_speed": [1, 1]}),
    "planner.onnx": ({"feature": [1, 512]}, {"waypoints": [1, 6, 2]}),
    "depth.onnx": ({"image": [1, 3, 160, 320]}, {"disp": [1, 1, 160, 320], "depth": [1, 1, 160, 320]}),
    "pose.onnx": ({"image_pair": [1, 6, 160, 320]},
                  {"axisangle": [1, 2, 3], "translation": [1, 2, 3], "focal": [1, 2], "offset": [1, 2]}),
}


def session(path):
    return ort.InferenceSession(path, providers=["CPUExecutionProvider"])


def test_files_names_shapes_and_hashes(untrained_models):
    out, manifest = untrained_models
    on_disk = json.load(open(os.path.join(out, "manifest.json")))
    assert on_disk == json.loads(json.dumps(manifest))
    assert set(manifest["files"]) == set(EXPECTED)
    for f, (ins, outs) in EXPECTED.items():
        entry = manifest["files"][f]
        assert entry["sha256"] == sha256_file(os.path.join(out, f))
        assert {i["name"]: i["shape"] for i in entry["inputs"]} == ins
        assert {o["name"]: o["shape"] for o in entry["outputs"]} == outs
        s = session(os.path.join(out, f))
        assert {i.name: list(i.shape) for i in s.get_inputs()} == ins
        assert {o.name: list(o.shape) for o in s.get_outputs()} == outs
        assert entry["weights"]["trained"] is False and entry["weights"]["untrained_seed"] >= 7
    assert manifest["untrained"] is True
    assert manifest["files"]["encoder.onnx"]["feature_source"] == "untrained"


def test_manifest_holds_the_accuracy_bound_without_calibration(untrained_models):
    out, manifest = untrained_models
    on_disk = json.load(open(os.path.join(out, "manifest.json")))
    assert "int8" not in on_disk
    assert on_disk["accuracy_bound"] == {"control": 0.02, "waypoints_m": 0.1, "depth_median_rel": 0.02}
    assert on_disk["accuracy_bound"] == BOUND


def test_onnx_matches_torch_on_fresh_inputs(untrained_models):
    """Re-run every file in onnxruntime against torch on inputs the export never saw."""
    out, _ = untrained_models
    nets = build_networks([], 7, 160, 320, log=lambda m: None)  # same seed -> same weights
    rng = np.random.default_rng(123)
    for net in nets:
        ins = {}
        for name, shape in net.inputs.items():
            if name == "command":
                ins[name] = np.eye(4, dtype=np.float32)[[1]]
            elif name == "speed":
                ins[name] = np.array([[12.0]], np.float32)
            else:
                ins[name] = rng.random(shape, dtype=np.float32)
        ref = run_torch(net, ins)
        got = dict(zip(net.outputs, session(os.path.join(out, net.file)).run(net.outputs, ins)))
        for k in net.outputs:
            assert scaled_difference(ref[k], got[k]) <= TOLERANCE, (net.file, k)


def test_untrained_outputs_are_finite_and_not_saturated(untrained_models):
    out, _ = untrained_models
    x = preprocess.to_tensor(synthetic_frames()[0][1])
    feat = session(os.path.join(out, "encoder.onnx")).run(None, {"image": x})
    assert all(np.isfinite(a).all() for a in feat)
    assert 0.05 < feat[0].std() < 10
    ctrl, spd = session(os.path.join(out, "cilrs.onnx")).run(
        None, {"feature": feat[0], "speed": np.array([[5.0]], np.float32), "command": np.eye(4, dtype=np.float32)[[3]]})
    assert np.all((ctrl > 0.02) & (ctrl < 0.98)), ctrl
    disp, depth = session(os.path.join(out, "depth.onnx")).run(None, {"image": x})
    assert 0.02 < disp.mean() < 0.98 and disp.std() > 1e-4
    assert np.all((depth >= 0.1 - 1e-4) & (depth <= 100 + 1e-3))
    pair = np.concatenate([x, x], 1)
    aa, t, focal, offset = session(os.path.join(out, "pose.onnx")).run(None, {"image_pair": pair})
    assert np.all(focal > 0) and np.all((offset > 0.02) & (offset < 0.98))


def test_command_selects_the_branch(untrained_models):
    out, _ = untrained_models
    s = session(os.path.join(out, "cilrs.onnx"))
    feat = np.random.default_rng(0).random((1, 512), dtype=np.float32)
    sp = np.array([[3.0]], np.float32)
    outs = [s.run(["control"], {"feature": feat, "speed": sp, "command": np.eye(4, dtype=np.float32)[[c]]})[0]
            for c in range(4)]
    assert all(not np.allclose(outs[0], o) for o in outs[1:])


def test_golden_fixtures_are_consistent(untrained_models):
    out, manifest = untrained_models
    root = os.path.join(out, "golden")
    index = json.load(open(os.path.join(root, "index.json")))
    assert manifest["golden"]["sha256"] == sha256_file(os.path.join(root, "index.json"))
    assert len(index["fixtures"]) >= 4 and len(index["pairs"]) >= 2
    for fx in index["fixtures"]:
        fr = fx["frame"]
        rgb = np.fromfile(os.path.join(root, fr["file"]), np.uint8).reshape(fr["height"], fr["width"], 3)
        x = np.fromfile(os.path.join(root, fx["input"]["file"]), "<f4").reshape(fx["input"]["shape"])
        np.testing.assert_array_equal(preprocess.to_tensor(rgb), x)
        feat = np.fromfile(os.path.join(root, fx["outputs"]["encoder"]["feature"]["file"]), "<f4")
        got = session(os.path.join(out, "encoder.onnx")).run(["feature"], {"image": x})[0]
        np.testing.assert_array_equal(got.ravel(), feat)


def test_seeded_weights_are_reproducible():
    a = build_networks([], 3, 160, 320, log=lambda m: None)
    b = build_networks([], 3, 160, 320, log=lambda m: None)
    for na, nb in zip(a, b):
        for (ka, va), (kb, vb) in zip(na.graph.state_dict().items(), nb.graph.state_dict().items()):
            assert ka == kb and torch.equal(va, vb)


def test_export_with_checkpoints_records_provenance(tmp_path):
    import layouts
    from ppgeo_export.checkpoints import load_checkpoint
    from ppgeo_export.exporter import export_all
    p1 = tmp_path / "stage1.ckpt"
    torch.save(layouts.lightning_stage1(), p1)
    p2 = tmp_path / "cilrs.pth"
    torch.save(layouts.cilrs(), p2)
    m = export_all(str(tmp_path / "m"), [load_checkpoint(str(p1)), load_checkpoint(str(p2))],
                   log=lambda s: None)
    f = m["files"]
    assert f["depth.onnx"]["weights"]["checkpoint_sha256"] == sha256_file(str(p1))
    assert f["cilrs.onnx"]["weights"]["kind"] == "cilrs" and f["encoder.onnx"]["feature_source"] == "cilrs_backbone"
    assert sorted(m["untrained_files"]) == ["motion.onnx", "planner.onnx"]
