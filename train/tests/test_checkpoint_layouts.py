"""Training and deployment meet at the checkpoint format: what each stage writes loads through the
export's strict loaders (kind detected from the keys) into the networks the export traces."""
import torch

from ppgeo_export.checkpoints import load_checkpoint
from ppgeo_export.networks import build_networks
from ppgeo_train.bc import Policy, load_encoder, load_policy
from ppgeo_train.stage1 import Stage1, load_stage1
from ppgeo_train.stage2 import Stage2
from saving import save_checkpoints


def _perturbed(module):
    """Weights unlike any fresh initialisation, so a loader that fell back to one would show."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in module.state_dict().values():
            if p.dtype.is_floating_point:
                p.add_(torch.randn(p.shape, generator=g) * 0.01)
    return module


def _same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_stage1_and_stage2_checkpoints_are_the_lightning_layouts(tmp_path):
    stage1 = _perturbed(Stage1())
    p1 = save_checkpoints(stage1, tmp_path)["stage1.ckpt"]
    ck = load_checkpoint(p1)
    assert ck.kind == "lightning-stage1" and set(ck.parts) == {"depthnet", "posenet"}
    _same(load_stage1(p1).state_dict(), stage1.state_dict())

    stage2 = Stage2(stage1)
    _perturbed(stage2.motionnet)
    p2 = save_checkpoints(stage2, tmp_path)["stage2.ckpt"]
    ck2 = load_checkpoint(p2)
    assert ck2.kind == "lightning-stage2" and set(ck2.parts) == {"depthnet", "posenet", "motionnet"}
    _same(load_encoder(p2).state_dict(), stage2.motionnet.visual_encoder.state_dict())

    nets = {n.file: n for n in build_networks([ck2], seed=0, height=64, width=128, log=lambda s: None)}
    for f in ("encoder.onnx", "motion.onnx", "depth.onnx", "pose.onnx"):
        assert nets[f].weights["trained"], f
    _same(nets["encoder.onnx"].graph.encoder.state_dict(), stage2.motionnet.visual_encoder.state_dict())
    _same(nets["pose.onnx"].graph.fl.state_dict(), stage1.fl.state_dict())


def test_policy_checkpoints_are_di_drive_and_planner_layouts(tmp_path):
    policy = _perturbed(Policy())
    paths = save_checkpoints(policy, tmp_path)
    cks = [load_checkpoint(paths["cilrs.ckpt"]), load_checkpoint(paths["planner.ckpt"])]
    assert [c.kind for c in cks] == ["cilrs", "planner"]
    # Both heads bring the same encoder, which becomes encoder.onnx.
    nets = {n.file: n for n in build_networks(cks, seed=0, height=64, width=128, log=lambda s: None)}
    assert nets["encoder.onnx"].feature_source == "cilrs_backbone"
    _same(nets["encoder.onnx"].graph.encoder.state_dict(), policy.encoder.state_dict())
    _same(nets["cilrs.onnx"].graph.state_dict(), policy.cilrs.state_dict())
    _same(nets["planner.onnx"].graph.state_dict(), policy.planner.state_dict())


def test_a_trained_policy_reloads_whole_for_more_training(tmp_path):
    """`bc --from-policy DIR` continues what a bc run wrote: encoder, CILRS head and planner come
    back exactly, frozen where asked; without planner.ckpt the planner is a fresh one."""
    policy = _perturbed(Policy())
    paths = save_checkpoints(policy, tmp_path)
    again = load_policy(paths["cilrs.ckpt"], paths["planner.ckpt"])
    _same(again.state_dict(), policy.state_dict())
    frozen = load_policy(paths["cilrs.ckpt"], None, freeze_encoder=True)
    _same(frozen.cilrs.state_dict(), policy.cilrs.state_dict())
    assert not any(p.requires_grad for p in frozen.encoder.parameters())
    assert not torch.equal(frozen.planner.output.weight, policy.planner.output.weight)
