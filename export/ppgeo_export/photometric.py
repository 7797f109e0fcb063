"""PPGeo/monodepth2 view synthesis and photometric error in torch: the reference the Rust
photometric check is compared against.

Owns, as in PPGeo's layers.py / loss.py / model.py (which copy monodepth2's), unbatched, float32,
CPU:
  BackprojectDepth   cam = depth * K^-1 [x y 1], pixel grid x in 0..W-1, y in 0..H-1
  Project3D          P = (K @ T)[:3]; pix = (P cam)[:2] / (z + 1e-7); normalised with x/(W-1),
                     y/(H-1), then (v - 0.5) * 2
  sampling           grid_sample(bilinear, padding_mode="border", align_corners=True): the
                     normalisation above is align_corners=True's. (PPGeo and monodepth2 pass no
                     align_corners; monodepth2 ran torch 0.4.1, whose behaviour was True; PPGeo's
                     torch 1.10 defaults to False, an inconsistency we do not copy.)
  SSIM               ReflectionPad2d(1), AvgPool2d(3, 1), C1 = 0.01^2, C2 = 0.03^2,
                     clamp((1 - n / d) / 2, 0, 1)
  reprojection loss  0.85 * SSIM.mean(channels) + 0.15 * |pred - target|.mean(channels)
  auto-masking       identity losses (unwarped sources) concatenated before the reprojection
                     losses, per-pixel min. monodepth2 adds randn * 1e-5 to the identity losses to
                     break ties; we add the constant +1e-5 instead, so that the result is
                     deterministic (ties then go to the warped source).
T maps target-camera points to source-camera points (X_s = T X_t), for frame -1
transformation_from_parameters(..., invert=True), for +1 invert=False.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

PROJECT_EPS = 1e-7
IDENTITY_TIE_BREAK = 1e-5


def as_f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, np.float32))


def inverse_intrinsics(K) -> torch.Tensor:
    """K^-1, inverted in float64 and rounded once to float32 (PPGeo uses a float32 pinv)."""
    return as_f32(np.linalg.inv(np.asarray(K, np.float64)))


def pixel_grid(height: int, width: int) -> torch.Tensor:
    """Homogeneous pixel coordinates (3, H*W): x fastest, as BackprojectDepth's meshgrid."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                            torch.arange(width, dtype=torch.float32), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(height * width)])


def backproject_depth(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Depth (H, W) -> homogeneous camera points (4, H*W)."""
    h, w = depth.shape
    cam = depth.reshape(1, -1) * (inv_K[:3, :3] @ pixel_grid(h, w))
    return torch.cat([cam, torch.ones(1, h * w)])


def project_3d(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Points (4, H*W) -> source pixel coordinates (H, W, 2), before normalisation."""
    K4 = torch.eye(4)
    K4[:3, :3] = K
    cam = (K4 @ T)[:3] @ points
    pix = cam[:2] / (cam[2:3] + PROJECT_EPS)
    return pix.reshape(2, height, width).permute(1, 2, 0)


def sample(image: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """Bilinear, border-padded sampling of image (C, h, w) at pixel coordinates (H, W, 2)."""
    h, w = image.shape[1:]  # Project3D normalises by the (source) image size
    g = torch.stack([pix[..., 0] / (w - 1), pix[..., 1] / (h - 1)], -1)
    g = (g - 0.5) * 2
    return F.grid_sample(image[None], g[None], mode="bilinear", padding_mode="border",
                         align_corners=True)[0]


def warp(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor):
    """The source (3, H, W) synthesised in the target view: (warped (3, H, W), grid (H, W, 2))."""
    h, w = depth.shape
    pix = project_3d(backproject_depth(depth, inverse_intrinsics(K)), K, T, h, w)
    return sample(source, pix), pix


class SSIM(nn.Module):
    """monodepth2's SSIM dissimilarity map, (1 - SSIM) / 2 clamped to [0, 1]."""

    def __init__(self):
        super().__init__()
        self.pool = nn.AvgPool2d(3, 1)
        self.refl = nn.ReflectionPad2d(1)
        self.C1 = 0.01 ** 2
        self.C2 = 0.03 ** 2

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x, y = self.refl(x), self.refl(y)
        mu_x, mu_y = self.pool(x), self.pool(y)
        sigma_x = self.pool(x ** 2) - mu_x ** 2
        sigma_y = self.pool(y ** 2) - mu_y ** 2
        sigma_xy = self.pool(x * y) - mu_x * mu_y
        n = (2 * mu_x * mu_y + self.C1) * (2 * sigma_xy + self.C2)
        d = (mu_x ** 2 + mu_y ** 2 + self.C1) * (sigma_x + sigma_y + self.C2)
        return torch.clamp((1 - n / d) / 2, 0, 1)


_ssim = SSIM()


def compute_reprojection_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(3, H, W) x 2 -> (H, W)."""
    l1 = (target - pred).abs().mean(0)
    return 0.85 * _ssim(pred, target).mean(0) + 0.15 * l1


def automask(target: torch.Tensor, sources: list, warped: list) -> dict:
    """monodepth2's auto-masked per-pixel minimum over [identity..., reprojection...]."""
    identity = torch.stack([compute_reprojection_loss(s, target) for s in sources])
    reprojection = torch.stack([compute_reprojection_loss(p, target) for p in warped])
    combined = torch.cat([identity + IDENTITY_TIE_BREAK, reprojection])
    to_optimise, idxs = combined.min(0)
    return {"min": to_optimise, "keep": idxs >= len(sources), "identity": identity,
            "reprojection": reprojection}


def photometric_check(target, sources: list, depth, K, Ts: list) -> dict:
    """The full check: scalar summary of automask() over the given sources and poses."""
    target, depth, K = as_f32(target), as_f32(depth), as_f32(K)
    srcs = [as_f32(s) for s in sources]
    warped = [warp(s, depth, K, as_f32(T))[0] for s, T in zip(srcs, Ts)]
    m = automask(target, srcs, warped)
    return {"min_error_mean": float(m["min"].mean()),
            "identity_mean": float(m["identity"].min(0).values.mean()),
            "automask_fraction": float(m["keep"].float().mean()),
            "maps": m}


def rot_from_axisangle(vec) -> torch.Tensor:
    """PPGeo's rot_from_axisangle for one 3-vector (axis = v / (|v| + 1e-7)) -> 4x4."""
    vec = as_f32(vec)
    angle = vec.norm()
    x, y, z = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle), torch.sin(angle)
    C = 1 - ca
    rot = torch.eye(4)
    rot[:3, :3] = torch.stack([
        torch.stack([x * x * C + ca, x * y * C - z * sa, z * x * C + y * sa]),
        torch.stack([x * y * C + z * sa, y * y * C + ca, y * z * C - x * sa]),
        torch.stack([z * x * C - y * sa, y * z * C + x * sa, z * z * C + ca])])
    return rot


def transformation_from_parameters(axisangle, translation, invert: bool = False) -> torch.Tensor:
    """monodepth2: M = Trans(t) R, or with invert M = R^T Trans(-t)."""
    R = rot_from_axisangle(axisangle)
    t = as_f32(translation)
    if invert:
        R, t = R.T, -t
    Tm = torch.eye(4)
    Tm[:3, 3] = t
    return R @ Tm if invert else Tm @ R
