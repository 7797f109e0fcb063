"""Seeded random weights for users without PPGeo checkpoints yet, clearly marked `untrained`.

Default initialisation leaves BatchNorm at mean 0 / variance 1, which lets activations grow through
a deep ResNet until the heads saturate. We instead calibrate the running statistics: a few forward
passes in train mode over seeded smooth random images, with a cumulative moving average
(momentum=None). The result behaves like a trained network numerically (unit-scale activations,
sigmoid outputs well inside (0,1)) while meaning nothing.

Calibrated statistics alone still let the residual stream of a random ResNet-34 grow block after
block: frames unlike the calibration images then reach feature values of ~100, and float32
rounding noise is amplified past 1e-4. Halving each residual branch's last BatchNorm (a damping in
the spirit of SkipInit/Fixup) keeps features at unit scale on any input.
"""
import torch
import torch.nn.functional as F
from torch import nn


def smooth_images(generator: torch.Generator, n: int, channels: int, height: int, width: int) -> torch.Tensor:
    """Images in [0,1] with structure at several scales (closer to camera frames than white noise)."""
    out = torch.zeros(n, channels, height, width)
    for cells in (4, 16, 64):
        coarse = torch.rand(n, channels, max(1, height * cells // width), cells, generator=generator)
        out += F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    return (out / 3.0).clamp(0.0, 1.0)


@torch.no_grad()
def calibrate_batchnorm(module: nn.Module, inputs: list[torch.Tensor]) -> None:
    bns = [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]
    if not bns:
        return
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    module.train()
    for x in inputs:
        module(x)
    for bn in bns:
        bn.momentum = 0.1
    module.eval()


RESIDUAL_DAMPING = 0.5


@torch.no_grad()
def damp_residual_branches(module: nn.Module) -> None:
    from .encoders import BasicBlock
    for m in module.modules():
        if isinstance(m, BasicBlock):
            m.bn2.weight.mul_(RESIDUAL_DAMPING)
            m.bn2.bias.mul_(RESIDUAL_DAMPING)


def seeded(module_factory, seed: int, calib_input_channels: int | None, height: int, width: int,
           batches: int = 2, batch_size: int = 4) -> nn.Module:
    """Build `module_factory()` under `torch.manual_seed(seed)` and calibrate its BatchNorms."""
    torch.manual_seed(seed)
    module = module_factory()
    if calib_input_channels is not None:
        g = torch.Generator().manual_seed(seed + 1)
        inputs = [smooth_images(g, batch_size, calib_input_channels, height, width) for _ in range(batches)]
        calibrate_batchnorm(module, inputs)
        damp_residual_branches(module)
    return module.eval()
