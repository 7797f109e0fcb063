"""Every official checkpoint layout loads strictly; broken ones fail naming the keys."""
import numpy as np
import pytest
import torch

from ppgeo_export.checkpoints import CheckpointError, load_checkpoint
from ppgeo_export.networks import build_networks

import layouts


def save(tmp_path, name, obj):
    p = tmp_path / name
    torch.save(obj, p)
    return str(p)


@pytest.mark.parametrize("maker,kind,parts", [
    (layouts.lightning_stage1, "lightning-stage1", {"depthnet", "posenet"}),
    (layouts.lightning_stage2, "lightning-stage2", {"motionnet"}),
    (layouts.released_visual_encoder, "visual-encoder", {"visual_encoder"}),
    (layouts.cilrs, "cilrs", {"cilrs", "cilrs_backbone"}),
    (layouts.planner, "planner", {"planner", "planner_backbone"}),
    (layouts.released_depthnet, "depthnet", {"depthnet"}),
])
def test_official_layouts_are_detected_and_load_strictly(tmp_path, maker, kind, parts):
    obj = maker()
    ck = load_checkpoint(save(tmp_path, "ck.pth", obj))
    assert ck.kind == kind
    assert set(ck.parts) == parts
    nets = {n.file: n for n in build_networks([ck], 0, 160, 320, log=lambda m: None)}
    trained = {f for f, n in nets.items() if n.weights["trained"]}
    assert trained, "no network took the checkpoint's weights"
    # The loaded weights are the checkpoint's, not the seeded ones.
    if kind == "lightning-stage1":
        got = nets["depth.onnx"].graph.depth_encoder.encoder.layer1[0].conv1.weight
        want = obj["state_dict"]["model.depth_encoder.encoder.layer1.0.conv1.weight"]
        assert torch.equal(got, want)
        got = nets["pose.onnx"].graph.fl[2].bias
        assert torch.equal(got, obj["state_dict"]["model.fl.2.bias"])
    if kind == "cilrs":
        assert nets["encoder.onnx"].feature_source == "cilrs_backbone"
        got = nets["encoder.onnx"].graph.encoder.encoder.layer4[2].bn2.running_var
        assert torch.equal(got, obj["model"]["_backbone.layer4.2.bn2.running_var"])
        assert torch.equal(nets["cilrs.onnx"].graph._branches[3][4].weight,
                           obj["model"]["_branches.3.4.weight"])


def test_explicit_kind_prefix(tmp_path):
    p = save(tmp_path, "enc.pth", layouts.released_visual_encoder())
    assert load_checkpoint(f"visual-encoder:{p}").kind == "visual-encoder"


def test_renamed_key_is_named_in_the_error(tmp_path):
    obj = layouts.lightning_stage1()
    sd = obj["state_dict"]
    sd["model.depth_decoder.decoder.3.conv.conv.wieght"] = sd.pop("model.depth_decoder.decoder.3.conv.conv.weight")
    ck = load_checkpoint(save(tmp_path, "bad.pth", obj))
    with pytest.raises(CheckpointError) as e:
        build_networks([ck], 0, 160, 320, log=lambda m: None)
    msg = str(e.value)
    assert "depth_decoder.decoder.3.conv.conv.weight" in msg and "missing" in msg
    assert "depth_decoder.decoder.3.conv.conv.wieght" in msg and "unexpected" in msg


def test_missing_key_is_named_with_count(tmp_path):
    obj = layouts.cilrs()
    for k in [k for k in obj["model"] if k.startswith("_branches.2.")]:
        del obj["model"][k]
    ck = load_checkpoint(save(tmp_path, "bad.pth", obj))
    with pytest.raises(CheckpointError, match=r"6 missing key\(s\): _branches\.2\.0\.bias"):
        build_networks([ck], 0, 160, 320, log=lambda m: None)


def test_foreign_prefix_is_unexpected(tmp_path):
    obj = layouts.planner()
    obj["state_dict"]["target_encoder.weight"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match="unexpected key.*target_encoder.weight"):
        load_checkpoint(save(tmp_path, "bad.pth", obj))


def test_shape_mismatch_is_reported(tmp_path):
    obj = layouts.lightning_stage2()
    obj["state_dict"]["motionnet.motion_decoder.net.3.weight"] = torch.zeros(6, 256, 1, 1)
    ck = load_checkpoint(save(tmp_path, "bad.pth", obj))
    with pytest.raises(CheckpointError, match=r"shape mismatch.*net\.3\.weight \(6, 256, 1, 1\)"):
        build_networks([ck], 0, 160, 320, log=lambda m: None)


def test_unknown_layout_and_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="cannot tell what kind"):
        load_checkpoint(save(tmp_path, "x.pth", {"weights": {"a": torch.zeros(1)}}))
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(str(tmp_path / "nope.pth"))
    with pytest.raises(CheckpointError, match="unknown checkpoint kind"):
        load_checkpoint("stage9:" + str(tmp_path / "nope.pth"))


class Hparams:  # an arbitrary object, as Lightning pickles hyper-parameter containers
    lr = 1e-4


def test_non_weights_only_checkpoint_needs_trust(tmp_path):
    obj = layouts.released_visual_encoder()
    obj["hyper_parameters"] = Hparams()
    p = save(tmp_path, "pickled.pth", obj)
    with pytest.raises(CheckpointError, match="--trust-checkpoints"):
        load_checkpoint(p)
    assert load_checkpoint(p, trust=True).kind == "visual-encoder"


def test_different_policy_backbones_are_refused(tmp_path):
    a = load_checkpoint(save(tmp_path, "c.pth", layouts.cilrs(seed=1)))
    b = load_checkpoint(save(tmp_path, "p.pth", layouts.planner(seed=2)))
    with pytest.raises(CheckpointError, match="different backbones"):
        build_networks([a, b], 0, 160, 320, log=lambda m: None)


def test_torchvision_resnet_and_ours_compute_the_same(tmp_path):
    """Our ResNet trunk is torchvision's: same keys, same forward on the same weights."""
    from torchvision import models
    from ppgeo_export.encoders import ResNet
    torch.manual_seed(0)
    tv = models.resnet34(weights=None).eval()
    ours = ResNet(34).eval()
    ours.load_state_dict({k: v for k, v in tv.state_dict().items() if not k.startswith("fc.")})
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        t = x
        for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
            t = getattr(tv, name)(t)
        o = x
        for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
            o = getattr(ours, name)(o)
    np.testing.assert_array_equal(t.numpy(), o.numpy())
