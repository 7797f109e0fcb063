"""Behaviour cloning: the visual encoder with the CILRS head and the GRU waypoint planner on
the simulator expert's labelled steps.

The encoder starts from stage 2's visual encoder (PPGeo-pretrained), or from random weights
(torchvision's initialisation: the paper's baseline at the same fine-tuning budget); it is
fine-tuned or frozen. One encoder feeds both heads, as `encoder.onnx` does in ppgeo-rt.

Losses: L1 on the control in the units ppgeo-rt publishes (steer in [-1, 1] from CILRS's
sigmoid as 2 o - 1; throttle and brake in [0, 1]), the speed head's L1 on speed / 25 weighted
0.05 (CILRS's speed-prediction regulariser), and the planner's L1 on the waypoints in metres,
weighted 0.1, on steps whose episode runs 3 s further.

Checkpoints: DI-drive's CILRS layout (`{'model': {'_backbone.*', '_speed_in.*', ...}}`) and
PPGeo's planner layout (`perception.*`, `join.*`, `decoder.*`, `output.*`), both with the same
encoder, which `python -m ppgeo_export` loads through its strict loaders.
"""
from __future__ import annotations

import torch
from torch import nn

from ppgeo_export.checkpoints import CheckpointError, load_checkpoint, load_strict
from ppgeo_export.encoders import ResnetEncoder
from ppgeo_export.policy import SPEED_SCALE, CILRSHead, WaypointPlanner

SPEED_WEIGHT = 0.05
WAYPOINT_WEIGHT = 0.1


class Policy(nn.Module):
    def __init__(self, encoder: ResnetEncoder | None = None, freeze_encoder: bool = False):
        super().__init__()
        self.encoder = encoder if encoder is not None else ResnetEncoder(34)
        self.cilrs = CILRSHead()
        self.planner = WaypointPlanner()
        self.freeze_encoder = freeze_encoder
        if freeze_encoder:
            for p in self.encoder.parameters():
                p.requires_grad_(False)
            self.encoder.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_encoder:
            self.encoder.eval()
        return self

    def control(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The shared feature, the control in the units ppgeo-rt publishes (steer 2 o - 1 from the
        sigmoid, throttle, brake) and the speed head's prediction."""
        feature = self.encoder(batch["image"])[-1].mean((2, 3))
        out, pred_speed = self.cilrs(feature, batch["speed"], batch["command"])
        return feature, torch.cat([2 * out[:, :1] - 1, out[:, 1:]], 1), pred_speed

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        feature, control, pred_speed = self.control(batch)
        control_l1 = (control - batch["control"]).abs().mean(0)
        speed_l1 = ((pred_speed - batch["speed"]) / SPEED_SCALE).abs().mean()
        waypoints = self.planner(feature)
        has = batch["has_waypoints"].float()
        per_step = (waypoints - batch["waypoints"]).abs().mean((1, 2))
        waypoint_l1 = (per_step * has).sum() / has.sum().clamp(min=1)
        loss = control_l1.sum() + SPEED_WEIGHT * speed_l1 + WAYPOINT_WEIGHT * waypoint_l1
        return loss, {"steer_l1": control_l1[0].detach(), "throttle_l1": control_l1[1].detach(),
                      "brake_l1": control_l1[2].detach(), "speed_l1_mps": speed_l1.detach() * SPEED_SCALE,
                      "waypoint_l1_m": waypoint_l1.detach()}

    def trainable(self) -> nn.Module:
        return self

    def checkpoints(self, meta: dict) -> dict:
        backbone = {k[len("encoder."):]: v for k, v in self.encoder.state_dict().items()}
        cilrs = {"_backbone." + k: v for k, v in backbone.items()}
        cilrs.update(self.cilrs.state_dict())
        planner = {"perception." + k: v for k, v in backbone.items()}
        planner.update(self.planner.state_dict())
        return {"cilrs.ckpt": {"model": cilrs, "ppgeo_train": meta},
                "planner.ckpt": {"state_dict": planner, "ppgeo_train": meta}}


def load_encoder(path: str):
    """The visual encoder of a stage-2 checkpoint or a released PPGeo encoder."""
    ck = load_checkpoint(path)
    if "motionnet" in ck.parts:
        sd = {k[len("visual_encoder."):]: v for k, v in ck.parts["motionnet"].items()
              if k.startswith("visual_encoder.")}
    elif "visual_encoder" in ck.parts:
        sd = ck.parts["visual_encoder"]
    else:
        raise CheckpointError(f"{path} ({ck.kind}) holds no visual encoder")
    encoder = ResnetEncoder(34)
    load_strict(encoder, sd, f"visual encoder from {path}")
    return encoder


def load_policy(cilrs_path: str, planner_path: str | None, freeze_encoder: bool = False) -> Policy:
    """A trained policy from its DI-drive CILRS checkpoint (and PPGeo planner checkpoint), through
    the export's strict loaders; without a planner checkpoint the planner is a fresh one."""
    ck = load_checkpoint(cilrs_path)
    if "cilrs" not in ck.parts:
        raise CheckpointError(f"{cilrs_path} ({ck.kind}) holds no CILRS head")
    encoder = ResnetEncoder(34)
    load_strict(encoder, ck.parts["cilrs_backbone"], f"CILRS backbone of {cilrs_path}")
    policy = Policy(encoder, freeze_encoder)
    load_strict(policy.cilrs, ck.parts["cilrs"], f"CILRS head of {cilrs_path}")
    if planner_path:
        pk = load_checkpoint(planner_path)
        if "planner" not in pk.parts:
            raise CheckpointError(f"{planner_path} ({pk.kind}) holds no waypoint planner")
        load_strict(policy.planner, pk.parts["planner"], f"planner of {planner_path}")
    return policy
