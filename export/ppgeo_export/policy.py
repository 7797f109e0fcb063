"""Downstream policy heads used in the PPGeo paper, on a 512-d visual feature.

CILRS (DI-drive layout): `_speed_in` = Linear(1,256), ReLU, Linear(256,512) on speed/25, added to
the feature; `_branches.{0..3}` = 512-256-256-3 + Sigmoid for LEFT, RIGHT, STRAIGHT, LANEFOLLOW;
`_speed_out` = 512-256-256-1 on the feature. The command arrives one-hot, so the selected branch is
sum_i command[i] * branch_i(embedding): no data-dependent control flow in the graph.

Waypoint planner (PPGeo): `join` = Linear(512,256), ReLU, Linear(256,256), ReLU; `decoder` =
GRUCell(2, 256) unrolled 6 steps from x = 0; `output` = Linear(256, 2); x += output(h) each step.
"""
import torch
from torch import nn

COMMANDS = ("LEFT", "RIGHT", "STRAIGHT", "LANEFOLLOW")
SPEED_SCALE = 25.0
NUM_WAYPOINTS = 6
WAYPOINT_DT_S = 0.5


def _mlp(sizes: list[int], final: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if final is not None:
        layers.append(final)
    return nn.Sequential(*layers)


class CILRSHead(nn.Module):
    def __init__(self, embedding_dim: int = 512, hidden: int = 256):
        super().__init__()
        self._speed_in = _mlp([1, hidden, embedding_dim])
        self._speed_out = _mlp([embedding_dim, hidden, hidden, 1])
        self._branches = nn.ModuleList(
            [_mlp([embedding_dim, hidden, hidden, 3], nn.Sigmoid()) for _ in COMMANDS])

    def forward(self, feature: torch.Tensor, speed: torch.Tensor, command: torch.Tensor):
        embedding = feature + self._speed_in(speed / SPEED_SCALE)
        outs = torch.stack([b(embedding) for b in self._branches], dim=1)  # [B, 4, 3]
        control = (outs * command.unsqueeze(-1)).sum(dim=1)
        return control, self._speed_out(feature)


class WaypointPlanner(nn.Module):
    def __init__(self, hidden: int = 256, num_waypoints: int = NUM_WAYPOINTS):
        super().__init__()
        self.num_waypoints = num_waypoints
        self.join = nn.Sequential(nn.Linear(512, 256), nn.ReLU(), nn.Linear(256, hidden), nn.ReLU())
        self.decoder = nn.GRUCell(2, hidden)
        self.output = nn.Linear(hidden, 2)

    def forward(self, feature: torch.Tensor):
        z = self.join(feature)
        x = torch.zeros(feature.shape[0], 2, dtype=feature.dtype, device=feature.device)
        waypoints = []
        for _ in range(self.num_waypoints):
            z = self.decoder(x, z)
            x = x + self.output(z)
            waypoints.append(x)
        return torch.stack(waypoints, dim=1)
