"""Stage 2: the single-frame visual encoder (ResNet-34 + motion decoder, `MotionNet`) learns
ego-motion through the photometric warp of the frozen stage 1.

MotionNet sees one frame: frame -1 gives the motion from -1 to 0, frame 0 the motion from 0 to
+1. Depth (DepthNet on the clean frame 0) and intrinsics (PoseNet's heads on the clean pairs)
come from stage 1, frozen and in eval mode. The loss is stage 1's auto-masked photometric error at
full resolution (optionally coarse-to-fine, as stage 1's); the smoothness term has no gradient
here and is left out.

The module's attributes are PPGeo's `PPGeoEngine`'s (`model`, `motionnet`), so its state dict is
the Lightning checkpoint the export loads (`lightning-stage2`): the visual encoder's weights are
what `encoder.onnx` then runs.
"""
from __future__ import annotations

import torch
from torch import nn

from ppgeo_export.pose import MotionNet

from . import warp
from .stage1 import (Stage1, blur_sigma, compared_frames, identity_losses, intrinsics_fractions,
                     photometric_terms, upsampled_depth)


class Stage2(nn.Module):
    def __init__(self, stage1: Stage1, blur: warp.Blur | None = None):
        super().__init__()
        self.blur, self.step = blur, 0
        self.model = stage1
        self.motionnet = MotionNet()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.model.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # frozen: BatchNorm keeps stage 1's statistics
        return self

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        size = batch["cur"].shape[2:]
        with torch.no_grad():
            disp = self.model.depth_decoder(self.model.depth_encoder(batch["cur"]))[0]
            K, _ = self.model.intrinsics_and_motion(batch["prev"], batch["cur"], batch["next"])
            depth = upsampled_depth(disp, size)
            sigma = blur_sigma(self.blur, self.step, size)
            compared = compared_frames(batch, sigma)
            identity = identity_losses(compared)
        aa1, t1 = self.motionnet(batch["prev_aug"])
        aa2, t2 = self.motionnet(batch["cur_aug"])
        T = {-1: warp.transformation_from_parameters(aa1[:, 0], t1[:, 0], invert=True),
             1: warp.transformation_from_parameters(aa2[:, 0], t2[:, 0])}
        error, kept = photometric_terms(compared, identity, depth, K, T)
        loss = error.mean()
        return loss, {"photometric": loss.detach(), "automask_kept": kept, "blur_px": sigma,
                      **intrinsics_fractions(K, size)}

    def set_step(self, step: int) -> None:
        """The training step about to run (the blur's schedule)."""
        self.step = step

    def trainable(self) -> nn.Module:
        return self.motionnet

    def checkpoints(self, meta: dict) -> dict:
        """PPGeo's Lightning layout: `motionnet.` and the frozen stage 1 under `model.`."""
        return {"stage2.ckpt": {"state_dict": self.state_dict(), "ppgeo_train": meta}}
