"""The six PPGeo networks as exported: each file's torch graph, inputs, outputs and weights.

`build_networks` takes every network from the checkpoint that holds it, or from seeded random
weights (marked untrained) where none does, and records where each file's weights came from.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .checkpoints import Checkpoint, CheckpointError, load_strict
from .depth import DepthNet
from .encoders import ResnetEncoder
from .policy import CILRSHead, WaypointPlanner
from .pose import MotionNet, PoseDecoder, PoseNet
from .untrained import seeded, smooth_images


# The graphs as exported: thin wrappers giving each network its file's inputs and outputs.

class EncoderGraph(nn.Module):
    def __init__(self, encoder: ResnetEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, image):
        feature_map = self.encoder(image)[-1]
        return feature_map.mean(dim=(2, 3)), feature_map


class MotionGraph(nn.Module):
    def __init__(self, decoder: PoseDecoder):
        super().__init__()
        self.decoder = decoder

    def forward(self, feature_map):
        return self.decoder(feature_map)


@dataclass
class Network:
    """One exported file: its torch graph, input/output names and example inputs."""
    file: str
    graph: nn.Module
    inputs: dict[str, tuple[int, ...]]
    outputs: list[str]
    weights: dict            # provenance
    feature_source: str | None = None  # which model produced the 512-d feature it consumes/makes
    reference: nn.Module | None = None  # float64 copy of `graph`, made on first use


def _provenance_untrained(seed: int) -> dict:
    return {"trained": False, "untrained_seed": seed,
            "note": "UNTRAINED: seeded random init with calibrated BatchNorm statistics"}


def _provenance(ck: Checkpoint) -> dict:
    return {"trained": True, "checkpoint": ck.path, "checkpoint_sha256": ck.sha256, "kind": ck.kind}


def build_networks(checkpoints: list[Checkpoint], seed: int, height: int, width: int,
                   log=print) -> list[Network]:
    """The six networks, each from the checkpoint that holds it or from seeded random init."""
    parts: dict[str, tuple[dict, Checkpoint]] = {}
    for ck in checkpoints:
        for name, sd in ck.parts.items():
            if name in parts:
                raise CheckpointError(f"{name} is given twice: by {parts[name][1].path} and {ck.path}")
            parts[name] = (sd, ck)

    def make(name: str, factory, seed_offset: int, calib_channels: int | None, what: str):
        if name in parts:
            sd, ck = parts[name]
            m = factory()
            load_strict(m, sd, f"{what} from {ck.path}")
            return m.eval(), _provenance(ck)
        log(f"warning: no checkpoint for {what}: using UNTRAINED seeded weights (seed {seed + seed_offset})")
        return seeded(factory, seed + seed_offset, calib_channels, height, width), \
            _provenance_untrained(seed + seed_offset)

    # The policy feature must come from the model the heads were trained with: a CILRS or
    # planner checkpoint brings its own backbone, which then becomes encoder.onnx.
    backbone_source = next((n for n in ("cilrs_backbone", "planner_backbone") if n in parts), None)
    if "cilrs_backbone" in parts and "planner_backbone" in parts:
        a, b = parts["cilrs_backbone"][0], parts["planner_backbone"][0]
        if a.keys() != b.keys() or any(not torch.equal(a[k], b[k]) for k in a):
            raise CheckpointError(
                "the CILRS and planner checkpoints have different backbones, but encoder.onnx "
                "feeds both heads; export them in two runs (two models/ folders)")
    motion = None
    if backbone_source is not None:
        encoder, enc_prov = make(backbone_source, lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        enc_prov["part"] = backbone_source
    elif "motionnet" in parts:
        motion, enc_prov = make("motionnet", MotionNet, 0, 3, "stage-2 MotionNet")
        encoder = motion.visual_encoder
        enc_prov["part"] = "motionnet.visual_encoder"
        backbone_source = "motionnet"
    elif "visual_encoder" in parts:
        encoder, enc_prov = make("visual_encoder", lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        backbone_source = "visual_encoder"
    else:
        encoder, enc_prov = make("visual_encoder", lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        backbone_source = "untrained"

    if motion is None:
        if "motionnet" in parts:
            motion, motion_prov = make("motionnet", MotionNet, 0, 3, "stage-2 MotionNet")
        else:
            decoder, motion_prov = make("motion_decoder", PoseDecoder, 1, None, "motion decoder")
            motion = None
    if motion is not None:
        decoder = motion.motion_decoder
        motion_prov = dict(enc_prov) if backbone_source == "motionnet" else motion_prov
        motion_prov["part"] = "motionnet.motion_decoder"
    motion_feature = "motionnet" if "motionnet" in parts else "untrained"

    cilrs, cilrs_prov = make("cilrs", CILRSHead, 2, None, "CILRS head")
    planner, planner_prov = make("planner", WaypointPlanner, 3, None, "waypoint planner")
    depthnet, depth_prov = make("depthnet", DepthNet, 4, 3, "DepthNet")
    posenet, pose_prov = make("posenet", PoseNet, 5, 6, "PoseNet")

    def head_source(trained_with: str, prov: dict) -> str:
        src = trained_with if prov["trained"] else "untrained"
        if src != backbone_source:
            log(f"warning: a head trained on features of '{src}' is fed by encoder.onnx from "
                f"'{backbone_source}'; its outputs are only meaningful if those match")
        return src

    img = (1, 3, height, width)
    fmap = (1, 512, height // 32, width // 32)
    return [
        Network("encoder.onnx", EncoderGraph(encoder), {"image": img}, ["feature", "feature_map"],
                enc_prov, backbone_source),
        Network("motion.onnx", MotionGraph(decoder), {"feature_map": fmap}, ["axisangle", "translation"],
                motion_prov, head_source(motion_feature, motion_prov)),
        Network("cilrs.onnx", cilrs, {"feature": (1, 512), "speed": (1, 1), "command": (1, 4)},
                ["control", "pred_speed"], cilrs_prov, head_source("cilrs_backbone", cilrs_prov)),
        Network("planner.onnx", planner, {"feature": (1, 512)}, ["waypoints"], planner_prov,
                head_source("planner_backbone", planner_prov)),
        Network("depth.onnx", depthnet, {"image": img}, ["disp", "depth"], depth_prov),
        Network("pose.onnx", posenet, {"image_pair": (1, 6, height, width)},
                ["axisangle", "translation", "focal", "offset"], pose_prov),
    ]


def example_inputs(net: Network, g: torch.Generator) -> dict[str, torch.Tensor]:
    """Inputs to trace `net` with and to check it on first: seeded, in each input's range."""
    xs = {}
    for name, shape in net.inputs.items():
        if name in ("image", "image_pair"):
            xs[name] = smooth_images(g, 1, shape[1], shape[2], shape[3])
        elif name == "command":
            xs[name] = torch.nn.functional.one_hot(torch.tensor([3]), 4).float()
        elif name == "speed":
            xs[name] = torch.tensor([[5.0]])
        elif name == "feature_map":
            xs[name] = torch.relu(torch.randn(*shape, generator=g))
        else:
            xs[name] = torch.rand(*shape, generator=g)
    return xs
