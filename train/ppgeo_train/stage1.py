"""Stage 1: DepthNet and PoseNet (with the intrinsics heads) from photometric reprojection.

For the triplet (-1, 0, +1), DepthNet predicts the disparity of frame 0 at four scales; PoseNet
predicts, for the pairs [-1, 0] and [0, +1], the motion and the camera's intrinsics (averaged over
the two pairs). Frames -1 and +1 are warped into frame 0 with each scale's depth upsampled to
full resolution; the loss is the auto-masked per-pixel minimum of 0.85 SSIM + 0.15 L1, plus
1e-3 / 2^s edge-aware smoothness, averaged over the scales (PPGeo's model.py). Optionally the
compared frames start blurred (`warp.Blur`, coarse-to-fine).

The module's attributes are PPGeo's `Monodepth`'s, so its state dict under `model.` is the
Lightning checkpoint the export loads (`lightning-stage1`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ppgeo_export import INPUT_HEIGHT, INPUT_WIDTH
from ppgeo_export.checkpoints import CheckpointError, load_checkpoint, load_strict
from ppgeo_export.depth import DepthNet, disp_to_depth
from ppgeo_export.pose import PoseNet

from . import warp

SCALES = (0, 1, 2, 3)
SMOOTHNESS = 1e-3


class Stage1(nn.Module):
    """`intrinsics`: a known camera's (fx, fy, cx, cy) in pixels at 320x160, used in place of the
    heads' K (which then get no gradient): for a calibrated camera, and to check whether depth
    and motion converge when K is right. None (PPGeo's recipe): the heads learn K.
    `blur`: the coarse-to-fine schedule of the compared frames (None: PPGeo's loss throughout).
    `prior_steps`: with `intrinsics`, hold K at them for that many steps only, while the heads
    learn to predict them (the squared difference of their fractions, added to the loss); from
    then on the heads' K and PPGeo's loss alone: a nominal K (a datasheet's, or a similar
    camera's) refined by self-calibration once depth and motion have a start."""

    def __init__(self, intrinsics: tuple[float, float, float, float] | None = None,
                 blur: warp.Blur | None = None, prior_steps: int | None = None):
        super().__init__()
        if prior_steps is not None and intrinsics is None:
            raise ValueError("prior_steps needs the intrinsics it holds K at")
        self.blur, self.step, self.prior_steps = blur, 0, prior_steps
        depth, pose = DepthNet(), PoseNet()
        self.depth_encoder, self.depth_decoder = depth.depth_encoder, depth.depth_decoder
        self.pose_encoder, self.pose_decoder = pose.pose_encoder, pose.pose_decoder
        self.fl, self.offset = pose.fl, pose.offset
        self.known = None
        if intrinsics is not None:
            fx, fy, cx, cy = intrinsics
            # As the heads' fractions of the image: the same at any training size.
            self.known = (torch.tensor([fx / INPUT_WIDTH, fy / INPUT_HEIGHT]),
                          torch.tensor([cx / INPUT_WIDTH, cy / INPUT_HEIGHT]))

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """The stage-1 loss of a batch of triplets, and what to log."""
        size = batch["cur"].shape[2:]
        disps = self.depth_decoder(self.depth_encoder(batch["cur_aug"]))
        K, T, prior = self.intrinsics_motion_and_prior(batch["prev_aug"], batch["cur_aug"], batch["next_aug"])
        sigma = blur_sigma(self.blur, self.step, size)
        compared = compared_frames(batch, sigma)
        identity = identity_losses(compared)
        total, photometric, kept = 0.0, None, None
        for s in SCALES:
            error, frac = photometric_terms(compared, identity, upsampled_depth(disps[s], size), K, T)
            colour = batch["cur"] if s == 0 else F.interpolate(batch["cur"], disps[s].shape[2:], mode="area")
            total = total + error.mean() + SMOOTHNESS * warp.smoothness(disps[s], colour) / 2 ** s
            if s == 0:
                photometric, kept = error.mean(), frac
        logged = {"photometric": photometric.detach(), "automask_kept": kept, "blur_px": sigma,
                  **intrinsics_fractions(K.detach(), size)}
        if self.prior_steps is not None:
            logged["intrinsics_prior"] = prior.detach()
        return total / len(SCALES) + prior, logged

    def set_step(self, step: int) -> None:
        """The training step about to run (the blur's schedule, and when a prior K is released)."""
        self.step = step

    def trainable(self) -> nn.Module:
        return self

    def checkpoints(self, meta: dict) -> dict:
        """PPGeo's Lightning layout: the engine's state dict, the networks under `model.`."""
        return {"stage1.ckpt": {"state_dict": {"model." + k: v for k, v in self.state_dict().items()},
                                "ppgeo_train": meta}}

    def pose(self, earlier: torch.Tensor, later: torch.Tensor):
        """Motion of the pair and its intrinsics heads: axisangle, translation, focal, offset (B, ...)."""
        bottleneck = self.pose_encoder(torch.cat([earlier, later], 1))[-1]
        axisangle, translation = self.pose_decoder(bottleneck)
        pooled = bottleneck.mean((2, 3))
        return axisangle[:, 0], translation[:, 0], self.fl(pooled), self.offset(pooled)

    def holds_known(self) -> bool:
        """Whether this step warps with the known K rather than the heads'."""
        return self.known is not None and (self.prior_steps is None or self.step < self.prior_steps)

    def intrinsics_and_motion(self, prev, cur, nxt):
        """K (B, 3, 3) averaged over both pairs, and T for frames -1 and +1 (target to source)."""
        K, T, _ = self.intrinsics_motion_and_prior(prev, cur, nxt)
        return K, T

    def intrinsics_motion_and_prior(self, prev, cur, nxt):
        """`intrinsics_and_motion`, and the prior's loss: while K is held at a prior, the heads'
        squared distance to it (fractions of the image, summed over fx, fy, cx, cy, averaged over
        the two pairs); zero otherwise."""
        h, w = cur.shape[2:]
        aa1, t1, f1, o1 = self.pose(prev, cur)
        aa2, t2, f2, o2 = self.pose(cur, nxt)
        prior = cur.new_zeros(())
        if self.holds_known():
            f, o = (v.to(cur).expand(len(cur), 2) for v in self.known)
            if self.prior_steps is not None:
                pairs = ((f1, f), (o1, o), (f2, f), (o2, o))
                prior = sum(((head - held) ** 2).sum(1).mean() for head, held in pairs) / 2
            f1, o1, f2, o2 = f, o, f, o
        K = (warp.intrinsics(f1, o1, h, w) + warp.intrinsics(f2, o2, h, w)) / 2
        return K, {-1: warp.transformation_from_parameters(aa1, t1, invert=True),
                   1: warp.transformation_from_parameters(aa2, t2)}, prior


def blur_sigma(blur: warp.Blur | None, step: int, size) -> float:
    return blur.sigma(step, size[1]) if blur else 0.0


def compared_frames(batch: dict, sigma: float) -> dict:
    """The clean frames the photometric losses compare, blurred by `sigma` pixels (0: as they are)."""
    return {k: warp.gaussian_blur(batch[k], sigma) for k in ("prev", "cur", "next")}


def photometric_terms(batch: dict, identity: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T: dict):
    """Auto-masked reprojection loss (B, H, W) of frames -1 and +1 warped into frame 0."""
    warped = [warp.warp(batch[name], depth, K, T[i]) for i, name in ((-1, "prev"), (1, "next"))]
    return warp.automasked_min(batch["cur"], identity, warped)


def identity_losses(batch: dict) -> torch.Tensor:
    return warp.identity_losses(batch["cur"], [batch["prev"], batch["next"]])


def upsampled_depth(disp: torch.Tensor, size) -> torch.Tensor:
    return disp_to_depth(F.interpolate(disp, size, mode="bilinear", align_corners=False))


def intrinsics_fractions(K: torch.Tensor, size) -> dict:
    """The batch's mean intrinsics as fractions of the image size (the heads' own units),
    comparable at any training size."""
    h, w = size
    return {"focal_x": K[:, 0, 0].mean() / w, "focal_y": K[:, 1, 1].mean() / h,
            "offset_x": K[:, 0, 2].mean() / w, "offset_y": K[:, 1, 2].mean() / h}


def load_stage1(path: str):
    """A stage-1 module from any checkpoint holding DepthNet and PoseNet (through the export's
    loaders), with the known K it was trained with, if any (our own checkpoints record it; a K
    held only as a prior for the first steps is not one: the heads' K is the result)."""
    ck = load_checkpoint(path)
    if not {"depthnet", "posenet"} <= ck.parts.keys():
        raise CheckpointError(f"{path} ({ck.kind}) does not hold both DepthNet and PoseNet")
    known = ck.training.get("intrinsics")
    model = Stage1(tuple(known) if known else None)
    load_strict(model, {**ck.parts["depthnet"], **ck.parts["posenet"]}, f"stage 1 from {path}")
    return model.eval()
