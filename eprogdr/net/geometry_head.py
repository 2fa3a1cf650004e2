"""GDRNPP's geometry head (``TopDownDoubleMaskXyzRegionHead``) with EPRO-GDR's w2D outputs.

Stride-32 features → deconv ×2, bilinear ×2, bilinear ×2 (each followed by two 3×3 conv + GN + GELU)
→ F (B, C_h, R, R) with R = input_res / 4. One class-aware 1×1 conv gives, per class: visible mask 1,
amodal mask 1, x̂ 3, region logits 1 + ``num_regions`` (64 published), and the two w2D logit channels
(EPro-PnP). A global scale branch Linear(C_h → 2) on GAP(F), exponentiated, scales w2D per image axis.
Init as EPro-PnP v2: the w2D rows of the output conv start at 0 (uniform weights), the scale branch at
weight 0, bias 3 (e³ ≈ 20).
The convolutions in front of GroupNorm start as GDRNPP's (std 0.001) or PyTorch's default (``init``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

NUM_REGIONS = 64
"""GDRNPP's surface regions (``NetworkConfig.num_regions``)."""


def channels_per_class(num_regions: int = NUM_REGIONS) -> int:
    """Output channels per class: visible and amodal mask, x̂ (3), background + regions, w2D logits (2)."""
    return 1 + 1 + 3 + (1 + num_regions) + 2


PER_CLASS = channels_per_class()
"""The channels per class at the published 64 regions."""


@dataclass(frozen=True, eq=False)
class HeadOutput:
    """Per-RoI maps of the RoI's own class. R = output resolution.

    mask_visib, mask_amodal: (B, R, R) raw (trained with L1 to {0, 1}); xyz: (B, 3, R, R) x̂ ∈ [0, 1];
    region: (B, 1 + num_regions, R, R) logits, channel 0 = background; w2d_logits: (B, 2, R, R);
    scale: (B, 2) > 0; features: (B, C_h, R, R).
    """

    mask_visib: torch.Tensor
    mask_amodal: torch.Tensor
    xyz: torch.Tensor
    region: torch.Tensor
    w2d_logits: torch.Tensor
    scale: torch.Tensor
    features: torch.Tensor


def _block(c_in: int, c: int, up: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    if up == "deconv":
        layers += [
            nn.ConvTranspose2d(c_in, c, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.GroupNorm(32, c),
            nn.GELU(),
        ]
    else:
        layers += [nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)]
    for i in range(2):
        layers += [
            nn.Conv2d(c if (i or up == "deconv") else c_in, c, 3, padding=1, bias=False),
            nn.GroupNorm(32, c),
            nn.GELU(),
        ]
    return nn.Sequential(*layers)


class GeometryHead(nn.Module):
    def __init__(
        self,
        in_channels: int,
        channels: int,
        num_classes: int,
        init: str = "gdrnpp",
        num_regions: int = NUM_REGIONS,
    ):
        """init: ``gdrnpp`` (std 0.001) or ``torch`` (PyTorch's default) for the convolutions in front of
        GroupNorm (``eprogdr.net.config.HeadInit``); num_regions: the region logits besides background."""
        super().__init__()
        self.num_classes = num_classes
        self.num_regions = num_regions
        self.per_class = channels_per_class(num_regions)
        self.blocks = nn.Sequential(
            _block(in_channels, channels, "deconv"),
            _block(channels, channels, "bilinear"),
            _block(channels, channels, "bilinear"),
        )
        self.out = nn.Conv2d(channels, num_classes * self.per_class, 1)
        self.scale = nn.Linear(channels, 2)
        for m in self.blocks.modules():
            if isinstance(m, nn.Conv2d | nn.ConvTranspose2d) and init == "gdrnpp":
                nn.init.normal_(m.weight, std=0.001)
            elif isinstance(m, nn.GroupNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.out.weight, std=0.01)
        nn.init.zeros_(self.out.bias)
        with torch.no_grad():
            w = self.out.weight.view(num_classes, self.per_class, channels, 1, 1)
            w[:, -2:] = 0.0
        nn.init.zeros_(self.scale.weight)
        nn.init.constant_(self.scale.bias, 3.0)

    def forward(self, feats: torch.Tensor, class_index: torch.Tensor) -> HeadOutput:
        """feats (B, C_in, r, r), class_index (B,) int64 → :class:`HeadOutput` at R = 8r."""
        f = self.blocks(feats)
        b, _, R, _ = f.shape
        out = self.out(f).view(b, self.num_classes, self.per_class, R, R)
        own = out[torch.arange(b, device=f.device), class_index]  # (B, per_class, R, R)
        w2d = 5 + 1 + self.num_regions
        return HeadOutput(
            mask_visib=own[:, 0],
            mask_amodal=own[:, 1],
            xyz=own[:, 2:5],
            region=own[:, 5:w2d],
            w2d_logits=own[:, w2d : w2d + 2],
            scale=self.scale(f.mean(dim=(2, 3))).exp(),
            features=f,
        )
