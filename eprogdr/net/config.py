"""Configuration of the EPRO-GDR network (a frozen dataclass; part of every run's config file)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from eprogdr.errors import InputError


@dataclass(frozen=True)
class NetworkConfig:
    """The network's shape.

    backbone: a timm model name (``convnext_base`` as GDRNPP on GPU; ``convnext_atto``/``resnet18`` on CPU);
    pretrained: load timm's ImageNet weights (needs them downloaded or cached; nothing here can be).
    input_res / output_res: crop and dense-map sizes (256 / 64 published). head_channels: the geometry
    head's width (256 published). pnp_channels: Patch-PnP's conv width (128 published).
    backbone_kwargs: extra arguments of ``timm.create_model``, e.g. ``{ls_init_value: 1.0}``: ConvNeXt's
    layer scales start at 1e-6, which keeps a from-scratch network's blocks nearly off for the first
    thousands of steps (fine over 300 ImageNet epochs, not on a CPU budget).
    """

    backbone: str = "convnext_base"
    pretrained: bool = False
    input_res: int = 256
    output_res: int = 64
    head_channels: int = 256
    pnp_channels: int = 128
    num_regions: int = 64
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.backbone_kwargs, dict) or not all(
            isinstance(k, str) for k in self.backbone_kwargs
        ):
            raise InputError(
                f"expected a mapping of timm arguments, got {self.backbone_kwargs!r}", field="backbone_kwargs"
            )
        if not isinstance(self.backbone, str) or not self.backbone:
            raise InputError(f"expected a timm model name, got {self.backbone!r}", field="backbone")
        for name in ("input_res", "output_res", "head_channels", "pnp_channels", "num_regions"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise InputError(f"expected a positive integer, got {v!r}", field=name)
        if self.input_res % 32:
            raise InputError(
                f"expected a multiple of 32 (the backbone's stride), got {self.input_res}", field="input_res"
            )
        if self.output_res != self.input_res // 32 * 8:
            raise InputError(
                f"the head upsamples the stride-32 feature map 8x: output_res must be input_res / 4 = "
                f"{self.input_res // 4}, got {self.output_res}",
                field="output_res",
            )
        for name in ("head_channels", "pnp_channels"):
            if getattr(self, name) % 32:
                raise InputError(
                    f"expected a multiple of 32 (GroupNorm groups), got {getattr(self, name)}", field=name
                )
