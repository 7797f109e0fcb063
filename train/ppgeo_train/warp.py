"""Batched view synthesis and the photometric losses PPGeo trains with.

The same geometry as `ppgeo_export.photometric` (the unbatched reference the runtime's
photometric check is tested against), over a batch and differentiable:
  K from the intrinsics heads   fx = focal_x * W, fy = focal_y * H, cx = offset_x * W,
                                cy = offset_y * H (PPGeo's compute_K / add_K at scale 0)
  backproject / project         monodepth2's BackprojectDepth and Project3D, grid_sample with
                                align_corners=True, border padding
  reprojection loss             0.85 * SSIM + 0.15 * L1, channel mean
  auto-masking                  per-pixel min over [identity losses + 1e-5, reprojection losses]
  smoothness                    edge-aware, on the mean-normalised disparity
  coarse-to-fine (optional)     the frames the losses compare blurred by a Gaussian that fades
                                out over the first steps (`Blur`); off, the loss is PPGeo's
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ppgeo_export.photometric import IDENTITY_TIE_BREAK, PROJECT_EPS

SSIM_C1, SSIM_C2 = 0.01 ** 2, 0.03 ** 2


def intrinsics(focal: torch.Tensor, offset: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The heads' outputs (B, 2) as fractions of the image size -> K (B, 3, 3) in pixels."""
    zero, one = torch.zeros_like(focal[:, 0]), torch.ones_like(focal[:, 0])
    return torch.stack([
        torch.stack([focal[:, 0] * width, zero, offset[:, 0] * width], -1),
        torch.stack([zero, focal[:, 1] * height, offset[:, 1] * height], -1),
        torch.stack([zero, zero, one], -1)], 1)


def rot_from_axisangle(vec: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle -> (B, 4, 4) rotation, monodepth2's formula (axis = v / (|v| + 1e-7))."""
    angle = vec.norm(dim=1, keepdim=True)
    x, y, z = (vec / (angle + 1e-7)).unbind(1)
    ca, sa = torch.cos(angle[:, 0]), torch.sin(angle[:, 0])
    c = 1 - ca
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    return torch.stack([
        torch.stack([x * x * c + ca, x * y * c - z * sa, z * x * c + y * sa, zero], -1),
        torch.stack([x * y * c + z * sa, y * y * c + ca, y * z * c - x * sa, zero], -1),
        torch.stack([z * x * c - y * sa, y * z * c + x * sa, z * z * c + ca, zero], -1),
        torch.stack([zero, zero, zero, one], -1)], 1)


def transformation_from_parameters(axisangle: torch.Tensor, translation: torch.Tensor,
                                   invert: bool = False) -> torch.Tensor:
    """monodepth2: M = Trans(t) R, or with invert M = R^T Trans(-t); (B, 3) x 2 -> (B, 4, 4)."""
    R = rot_from_axisangle(axisangle)
    t = translation
    if invert:
        R, t = R.transpose(1, 2), -t
    T = _eye4(t)
    T[:, :3, 3] = t
    return R @ T if invert else T @ R


def _eye4(like: torch.Tensor) -> torch.Tensor:
    return torch.eye(4, dtype=like.dtype, device=like.device).repeat(like.shape[0], 1, 1)


def _pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    kw = {"dtype": like.dtype, "device": like.device}
    ys, xs = torch.meshgrid(torch.arange(height, **kw), torch.arange(width, **kw), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(height * width, **kw)])


def warp(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """The source frames (B, 3, H, W) synthesised in the target view from its depth (B, 1, H, W),
    K (B, 3, 3) and T (B, 4, 4), which maps target-camera points to source-camera points."""
    b, _, h, w = depth.shape
    cam = depth.reshape(b, 1, -1) * (torch.linalg.inv(K) @ _pixel_grid(h, w, depth))
    points = torch.cat([cam, torch.ones_like(cam[:, :1])], 1)
    K4 = _eye4(K)
    K4[:, :3, :3] = K
    proj = (K4 @ T)[:, :3] @ points
    pix = proj[:, :2] / (proj[:, 2:3] + PROJECT_EPS)
    grid = torch.stack([pix[:, 0] / (w - 1), pix[:, 1] / (h - 1)], -1).reshape(b, h, w, 2)
    return F.grid_sample(source, (grid - 0.5) * 2, mode="bilinear", padding_mode="border",
                         align_corners=True)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """monodepth2's SSIM dissimilarity map, (1 - SSIM) / 2 in [0, 1], (B, C, H, W) x 2. Its five
    3x3 means run as one depthwise convolution (AvgPool2d(3, 1) is four times slower on a CPU)."""
    c = x.shape[1]
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    box = torch.full((5 * c, 1, 3, 3), 1 / 9, dtype=x.dtype, device=x.device)
    mu_x, mu_y, xx, yy, xy = F.conv2d(torch.cat([x, y, x * x, y * y, x * y], 1), box, groups=5 * c).chunk(5, 1)
    sigma_x, sigma_y, sigma_xy = xx - mu_x ** 2, yy - mu_y ** 2, xy - mu_x * mu_y
    n = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    d = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def reprojection_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) x 2 -> (B, 1, H, W)."""
    l1 = (target - pred).abs().mean(1, True)
    return 0.85 * ssim(pred, target).mean(1, True) + 0.15 * l1


def identity_losses(target: torch.Tensor, sources: list[torch.Tensor]) -> torch.Tensor:
    """The unwarped sources' losses (B, S, H, W), plus a constant tie-break (so that the result
    is deterministic): auto-masking's reference, the same at every scale."""
    return torch.cat([reprojection_loss(s, target) for s in sources], 1) + IDENTITY_TIE_BREAK


def automasked_min(target: torch.Tensor, identity: torch.Tensor,
                   warped: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel min over the identity losses and the warped sources': (loss (B, H, W), fraction
    of pixels a warped source won)."""
    reprojection = torch.cat([reprojection_loss(p, target) for p in warped], 1)
    loss, idx = torch.cat([identity, reprojection], 1).min(1)
    return loss, (idx >= identity.shape[1]).float().mean()


def smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised disparity (B, 1, h, w) against the image
    at the same size."""
    disp = disp / (disp.mean((2, 3), True) + 1e-7)
    dx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


@dataclass(frozen=True)
class Blur:
    """Coarse-to-fine photometric loss: the frames the losses compare (never the networks' inputs)
    are blurred by a Gaussian whose sigma starts at `start` x the image width and falls linearly
    to none at step `steps`; from then on the loss is PPGeo's.

    Why: the photometric error of a textured image has its minimum in a basin about as wide as
    the texture's finest detail, while the motion between frames (a car turning a few degrees)
    moves the image further. From random weights the gradient then only says how to match the
    nearest wrong texture, and PoseNet settles on no rotation at all. Blur widens the basin,
    as the image pyramid of classical direct alignment does."""
    start: float
    steps: int

    def sigma(self, step: int, width: int) -> float:
        """sigma in pixels at `width`: 0 (no blur) once under half a pixel."""
        s = self.start * width * max(0.0, 1.0 - step / self.steps) if self.steps > 0 else 0.0
        return s if s >= 0.5 else 0.0


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) blurred by a separable Gaussian of `sigma` pixels (reflected borders, radius
    3 sigma, at most the image's), the identity for sigma 0."""
    if sigma <= 0:
        return x
    c, h, w = x.shape[1:]
    radius = max(1, min(math.ceil(3 * sigma), h - 1, w - 1))
    taps = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    g = torch.exp(-0.5 * (taps / sigma) ** 2)
    g = g / g.sum()
    x = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode="reflect"), g.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, radius, radius), mode="reflect"), g.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
