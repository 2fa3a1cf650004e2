"""The CenterNet-style detector network: timm backbone → top-down fusion at the output stride → 3 heads.

Input (B, 3, H, W) RGB in [0, 1] (the normalisation its weights need is inside the network,
``eprogdr.net.backbone``); H and W multiples of the output stride s. Output at (H / s, W / s):
class-heatmap logits (B, C, ·, ·), box size (B, 2, ·, ·) in output cells and sub-pixel centre offset
(B, 2, ·, ·) in output cells (``eprogdr.detector.targets``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from eprogdr.detector.config import DetectorNetConfig
from eprogdr.errors import InputError
from eprogdr.net.backbone import InputNormalization, create_backbone, input_normalization
from eprogdr.net.weights import IMAGENET

HEATMAP_PRIOR = 0.1
"""Initial heatmap probability (CenterNet's bias of -2.19): keeps the focal loss finite at step 0."""


@dataclass(frozen=True, eq=False)
class DetectorOutput:
    heatmap: torch.Tensor
    size: torch.Tensor
    offset: torch.Tensor


def _head(c_in: int, c_hidden: int, c_out: int, bias: float = 0.0) -> nn.Sequential:
    last = nn.Conv2d(c_hidden, c_out, 1)
    nn.init.constant_(last.bias, bias)
    return nn.Sequential(nn.Conv2d(c_in, c_hidden, 3, padding=1), nn.ReLU(inplace=True), last)


class CenterNet(nn.Module):
    def __init__(self, config: DetectorNetConfig, num_classes: int, *, load_pretrained: bool = True):
        """load_pretrained: load the weights of ``config.pretrained`` (False when a checkpoint follows)."""
        super().__init__()
        self.config = config
        self.num_classes = int(num_classes)
        self.input_norm = InputNormalization(
            input_normalization(config.backbone, config.pretrained, IMAGENET)
        )
        self.backbone = create_backbone(config.backbone, config.pretrained, load_weights=load_pretrained)
        reductions = self.backbone.feature_info.reduction()
        channels = self.backbone.feature_info.channels()
        s = config.output_stride
        self.levels = [i for i, r in enumerate(reductions) if r >= s]
        if s not in reductions:
            raise InputError(
                f"{config.backbone} has no stride-{s} features (its strides: {reductions})",
                field="network.output_stride",
            )
        n = config.neck_channels
        self.lateral = nn.ModuleList(nn.Conv2d(channels[i], n, 1) for i in self.levels)
        self.smooth = nn.Sequential(nn.Conv2d(n, n, 3, padding=1, bias=False), nn.BatchNorm2d(n), nn.ReLU())
        h = config.head_channels
        self.heatmap = _head(n, h, self.num_classes, bias=-math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))
        self.size = _head(n, h, 2)
        self.offset = _head(n, h, 2)

    def forward(self, image: torch.Tensor) -> DetectorOutput:
        s = self.config.output_stride
        out_hw = (image.shape[-2] // s, image.shape[-1] // s)
        feats = self.backbone(self.input_norm(image))
        y = self.lateral[-1](feats[self.levels[-1]])
        for lat, i in zip(reversed(self.lateral[:-1]), reversed(self.levels[:-1]), strict=True):
            f = feats[i]
            y = F.interpolate(y, size=f.shape[-2:], mode="nearest") + lat(f)
        if tuple(y.shape[-2:]) != out_hw:
            y = F.interpolate(y, size=out_hw, mode="nearest")
        y = self.smooth(y)
        return DetectorOutput(self.heatmap(y), self.size(y), self.offset(y))
