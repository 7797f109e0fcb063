"""ResNet encoders as PPGeo uses them (monodepth2's ResnetEncoder).

State-dict layout: everything under `encoder.` is a torchvision ResNet (`encoder.conv1.weight`,
`encoder.layer1.0.bn1.running_mean`, `encoder.layer2.0.downsample.0.weight`, ...). The ResNet is
written here with torchvision's attribute names rather than imported, so the export needs no
torchvision and can never download weights. The classifier `fc` is not used by PPGeo and is not
part of these modules; checkpoint loaders drop `fc.*` keys explicitly.

ImageNet mean/std normalisation happens inside `forward`, so exported graphs take [0,1] RGB.
For the two-frame PoseNet the statistics are repeated per 3 channels.
"""
import torch
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

NUM_CH_ENC = (64, 64, 128, 256, 512)
BLOCKS_PER_LAYER = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision's ResNet-18/34 trunk (BasicBlock), without avgpool/fc."""

    def __init__(self, num_layers: int, in_channels: int = 3):
        super().__init__()
        if num_layers not in BLOCKS_PER_LAYER:
            raise ValueError(f"ResNet-{num_layers} is not a PPGeo encoder (use 18 or 34)")
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = 64
        for i, (n, c_out) in enumerate(zip(BLOCKS_PER_LAYER[num_layers], NUM_CH_ENC[1:])):
            stride = 1 if i == 0 else 2
            blocks = [BasicBlock(c_in, c_out, stride)] + [BasicBlock(c_out, c_out, 1) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            c_in = c_out
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")


class ResnetEncoder(nn.Module):
    """ResNet feature pyramid: features after relu, layer1, layer2, layer3, layer4."""

    def __init__(self, num_layers: int, num_input_images: int = 1):
        super().__init__()
        self.num_ch_enc = NUM_CH_ENC
        self.encoder = ResNet(num_layers, 3 * num_input_images)
        mean = torch.tensor(IMAGENET_MEAN * num_input_images).view(1, -1, 1, 1)
        std = torch.tensor(IMAGENET_STD * num_input_images).view(1, -1, 1, 1)
        # Buffers, not parameters: they are constants of the method, not of a checkpoint.
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = (image - self.mean) / self.std
        e = self.encoder
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        f4 = e.layer4(f3)
        return [f0, f1, f2, f3, f4]
