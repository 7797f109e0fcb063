"""DepthNet: ResNet-18 encoder + monodepth2 multi-scale disparity decoder.

Decoder state-dict layout (monodepth2 `DepthDecoder`, its OrderedDict flattened into
`decoder.{0..13}`): for i = 4..0, `upconv(i,0)` then `upconv(i,1)` (ConvBlock: reflection pad,
3x3 conv, ELU; keys `decoder.k.conv.conv.*`), then `dispconv(s)` for s = 0..3 (keys
`decoder.k.conv.*`).
"""
import torch
from torch import nn
import torch.nn.functional as F

from .encoders import ResnetEncoder

NUM_CH_DEC = (16, 32, 64, 128, 256)
MIN_DEPTH = 0.1
MAX_DEPTH = 100.0


class Conv3x3(nn.Module):
    """Reflection pad by 1, then a 3x3 conv."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


def upconv_index(i: int, j: int) -> int:
    return 2 * (4 - i) + j


def dispconv_index(s: int) -> int:
    return 10 + s


class DepthDecoder(nn.Module):
    def __init__(self, num_ch_enc=(64, 64, 128, 256, 512), scales=(0, 1, 2, 3)):
        super().__init__()
        self.scales = tuple(scales)
        blocks: list[nn.Module] = []
        for i in range(4, -1, -1):
            c_in = num_ch_enc[-1] if i == 4 else NUM_CH_DEC[i + 1]
            blocks.append(ConvBlock(c_in, NUM_CH_DEC[i]))
            c_in = NUM_CH_DEC[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            blocks.append(ConvBlock(c_in, NUM_CH_DEC[i]))
        for s in range(4):
            blocks.append(Conv3x3(NUM_CH_DEC[s], 1))
        self.decoder = nn.ModuleList(blocks)

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        disps = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.decoder[upconv_index(i, 0)](x)
            x = [F.interpolate(x, scale_factor=2.0, mode="nearest")]
            if i > 0:
                x.append(features[i - 1])
            x = self.decoder[upconv_index(i, 1)](torch.cat(x, 1))
            if i in self.scales:
                disps[i] = torch.sigmoid(self.decoder[dispconv_index(i)](x))
        return disps


def disp_to_depth(disp: torch.Tensor) -> torch.Tensor:
    """monodepth2's disp_to_depth, returning depth in metres (0.1..100)."""
    min_disp = 1.0 / MAX_DEPTH
    max_disp = 1.0 / MIN_DEPTH
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


class DepthNet(nn.Module):
    """Stage-1 DepthNet. Attribute names mirror PPGeo (`depth_encoder`, `depth_decoder`)."""

    def __init__(self):
        super().__init__()
        self.depth_encoder = ResnetEncoder(18)
        self.depth_decoder = DepthDecoder(self.depth_encoder.num_ch_enc)

    def forward(self, image: torch.Tensor):
        disp = self.depth_decoder(self.depth_encoder(image))[0]
        return disp, disp_to_depth(disp)
