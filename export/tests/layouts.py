"""Checkpoint state dicts in the official PPGeo/DI-drive layouts, built independently of our modules.

ResNet trunks come from torchvision itself (the layout PPGeo's checkpoints were saved from);
decoder/head keys and shapes are written out from the layout description in DESIGN.md section 3,
not taken from our nn.Modules, so a naming mistake in our modules cannot hide here.
"""
import torch
from torchvision import models

DEC_CH = (16, 32, 64, 128, 256)
ENC_CH = (64, 64, 128, 256, 512)


def _rand(g, *shape):
    return torch.randn(*shape, generator=g) * 0.05


def torchvision_resnet(n: int, in_ch: int = 3, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    net = {18: models.resnet18, 34: models.resnet34}[n](weights=None)
    if in_ch != 3:
        net.conv1 = torch.nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False)
    # Give BatchNorm the kind of statistics a trained network has (data-derived running stats,
    # small residual gains); with the identity stats of a fresh init, activations explode and no
    # float32 parity bound can hold.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None
    net.train()
    with torch.no_grad():
        net(torch.rand(4, in_ch, 96, 192))
        for m in net.modules():
            if isinstance(m, models.resnet.BasicBlock):
                m.bn2.weight.mul_(0.5)
    return net.state_dict()  # includes fc.weight / fc.bias, as the real checkpoints do


def depth_decoder(g) -> dict:
    sd = {}
    k = 0
    for i in range(4, -1, -1):
        c_in = ENC_CH[4] if i == 4 else DEC_CH[i + 1]
        sd[f"decoder.{k}.conv.conv.weight"] = _rand(g, DEC_CH[i], c_in, 3, 3)
        sd[f"decoder.{k}.conv.conv.bias"] = _rand(g, DEC_CH[i])
        c_in = DEC_CH[i] + (ENC_CH[i - 1] if i > 0 else 0)
        sd[f"decoder.{k + 1}.conv.conv.weight"] = _rand(g, DEC_CH[i], c_in, 3, 3)
        sd[f"decoder.{k + 1}.conv.conv.bias"] = _rand(g, DEC_CH[i])
        k += 2
    for s in range(4):
        sd[f"decoder.{10 + s}.conv.weight"] = _rand(g, 1, DEC_CH[s], 3, 3)
        sd[f"decoder.{10 + s}.conv.bias"] = _rand(g, 1)
    return sd


def pose_decoder(g) -> dict:
    shapes = [(256, 512, 1, 1), (256, 256, 3, 3), (256, 256, 3, 3), (12, 256, 1, 1)]
    sd = {}
    for i, s in enumerate(shapes):
        sd[f"net.{i}.weight"] = _rand(g, *s)
        sd[f"net.{i}.bias"] = _rand(g, s[0])
    return sd


def mlp(g, prefix: str, sizes: list[int], stride: int = 2) -> dict:
    sd = {}
    for j in range(len(sizes) - 1):
        sd[f"{prefix}{stride * j}.weight"] = _rand(g, sizes[j + 1], sizes[j])
        sd[f"{prefix}{stride * j}.bias"] = _rand(g, sizes[j + 1])
    return sd


def prefixed(prefix: str, sd: dict) -> dict:
    return {prefix + k: v for k, v in sd.items()}


def lightning_stage1(seed=1) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    sd.update(prefixed("model.depth_encoder.encoder.", torchvision_resnet(18, 3, seed)))
    sd.update(prefixed("model.depth_decoder.", depth_decoder(g)))
    sd.update(prefixed("model.pose_encoder.encoder.", torchvision_resnet(18, 6, seed + 1)))
    sd.update(prefixed("model.pose_decoder.", pose_decoder(g)))
    sd.update(mlp(g, "model.fl.", [512, 256, 2]))
    sd.update(mlp(g, "model.offset.", [512, 256, 2]))
    return {"state_dict": sd, "epoch": 3, "global_step": 1000, "pytorch-lightning_version": "1.9.0"}


def lightning_stage2(seed=2) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = prefixed("motionnet.visual_encoder.encoder.", torchvision_resnet(34, 3, seed))
    sd.update(prefixed("motionnet.motion_decoder.", pose_decoder(g)))
    return {"state_dict": sd, "epoch": 1}


def released_visual_encoder(seed=3) -> dict:
    return {"state_dict": torchvision_resnet(34, 3, seed)}


def cilrs(seed=4) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = prefixed("_backbone.", torchvision_resnet(34, 3, seed))
    sd.update(mlp(g, "_speed_in.", [1, 256, 512]))
    sd.update(mlp(g, "_speed_out.", [512, 256, 256, 1]))
    for b in range(4):
        sd.update(mlp(g, f"_branches.{b}.", [512, 256, 256, 3]))
    return {"model": sd}


def planner(seed=5) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = prefixed("perception.", torchvision_resnet(34, 3, seed))
    sd.update(mlp(g, "join.", [512, 256, 256]))
    sd.update({"decoder.weight_ih": _rand(g, 768, 2), "decoder.weight_hh": _rand(g, 768, 256),
               "decoder.bias_ih": _rand(g, 768), "decoder.bias_hh": _rand(g, 768)})
    sd.update({"output.weight": _rand(g, 2, 256), "output.bias": _rand(g, 2)})
    return {"state_dict": sd}


def released_depthnet(seed=6) -> dict:
    g = torch.Generator().manual_seed(seed)
    enc = prefixed("encoder.", torchvision_resnet(18, 3, seed))
    enc.update({"height": 160, "width": 320, "use_stereo": False})
    return {"encoder": enc, "decoder": depth_decoder(g)}
