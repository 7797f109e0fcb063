"""PoseNet (stage 1) and MotionNet (stage 2).

PoseDecoder layout (monodepth2): `net.0` squeeze 1x1 512->256, `net.1` 3x3 256->256, `net.2` 3x3
256->256, `net.3` 1x1 256->6*frames; ReLU after the squeeze and the two 3x3 convs, spatial mean,
x0.01, reshaped to (frames, [axis-angle(3), translation(3)]).

PoseNet's intrinsics heads (PPGeo) act on the pooled 512-d bottleneck of the pose encoder:
`fl` = Linear(512,256), ReLU, Linear(256,2), Softplus  (focal lengths / image size)
`offset` = Linear(512,256), ReLU, Linear(256,2), Sigmoid (principal point / image size)
"""
import torch
from torch import nn

from .encoders import ResnetEncoder

FRAMES_TO_PREDICT = 2


class PoseDecoder(nn.Module):
    def __init__(self, num_ch_enc=(64, 64, 128, 256, 512), num_input_features: int = 1,
                 num_frames_to_predict_for: int = FRAMES_TO_PREDICT):
        super().__init__()
        self.num_frames = num_frames_to_predict_for
        self.net = nn.ModuleList([
            nn.Conv2d(num_ch_enc[-1], 256, 1),
            nn.Conv2d(num_input_features * 256, 256, 3, 1, 1),
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.Conv2d(256, 6 * num_frames_to_predict_for, 1),
        ])
        self.relu = nn.ReLU()

    def forward(self, feature_map: torch.Tensor):
        out = self.relu(self.net[0](feature_map))
        for i in (1, 2, 3):
            out = self.net[i](out)
            if i != 3:
                out = self.relu(out)
        out = 0.01 * out.mean(3).mean(2).view(-1, self.num_frames, 6)
        return out[..., :3], out[..., 3:]


def _intrinsics_head(final: nn.Module) -> nn.Sequential:
    return nn.Sequential(nn.Linear(512, 256), nn.ReLU(), nn.Linear(256, 2), final)


class PoseNet(nn.Module):
    """Stage-1 PoseNet over [prev, cur] stacked on channels (6 x H x W)."""

    def __init__(self):
        super().__init__()
        self.pose_encoder = ResnetEncoder(18, num_input_images=2)
        self.pose_decoder = PoseDecoder(self.pose_encoder.num_ch_enc)
        self.fl = _intrinsics_head(nn.Softplus())
        self.offset = _intrinsics_head(nn.Sigmoid())

    def forward(self, image_pair: torch.Tensor):
        bottleneck = self.pose_encoder(image_pair)[-1]
        axisangle, translation = self.pose_decoder(bottleneck)
        pooled = bottleneck.mean(dim=(2, 3))
        return axisangle, translation, self.fl(pooled), self.offset(pooled)


class MotionNet(nn.Module):
    """Stage-2: ResNet-34 visual encoder predicting ego-motion from a single frame."""

    def __init__(self):
        super().__init__()
        self.visual_encoder = ResnetEncoder(34)
        self.motion_decoder = PoseDecoder(self.visual_encoder.num_ch_enc)

    def forward(self, image: torch.Tensor):
        return self.motion_decoder(self.visual_encoder(image)[-1])
