"""GDRNPP's Patch-PnP (``ConvPnPNet``): a learned PnP from dense geometry to an allocentric 6D rotation
and SITE translation.

Input (B, 3 + 2 + 64, R, R): object coordinates in metres, the crop's image coordinates (x/W, y/H), and the
surface-region attention softmax(region[1:]). Three stride-2 3×3 convs (GN, GELU) reduce R to R/8; two
fully connected layers (1024, 256) feed ``fc_r`` (6) and ``fc_t`` (3). GDRNPP's R/8 is 8; at smaller
output resolutions the flattened size shrinks with it.
"""

from __future__ import annotations

import torch
from torch import nn


class PatchPnP(nn.Module):
    def __init__(self, output_res: int, num_regions: int = 64, channels: int = 128):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3 + 2 + num_regions
        for _ in range(3):
            layers += [
                nn.Conv2d(c_in, channels, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(32, channels),
                nn.GELU(),
            ]
            c_in = channels
        self.convs = nn.Sequential(*layers)
        side = -(-output_res // 8)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(channels * side * side, 1024), nn.GELU(), nn.Linear(1024, 256), nn.GELU()
        )
        self.fc_r = nn.Linear(256, 6)
        self.fc_t = nn.Linear(256, 3)
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Linear):
                nn.init.normal_(m.weight, std=0.001)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in (self.fc_r, self.fc_t):
            nn.init.normal_(m.weight, std=0.01)

    def forward(self, xyz_m: torch.Tensor, coord2d: torch.Tensor, region_attention: torch.Tensor):
        """(B, 3, R, R), (B, 2, R, R), (B, 64, R, R) → rot6d (B, 6), site (B, 3)."""
        h = self.fc(self.convs(torch.cat([xyz_m, coord2d, region_attention], dim=1)))
        return self.fc_r(h), self.fc_t(h)
