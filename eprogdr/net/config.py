"""Configuration of the EPRO-GDR network (a frozen dataclass; part of every run's config file)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from eprogdr.errors import InputError
from eprogdr.net.weights import check_pretrained

HeadInit = Literal["gdrnpp", "torch"]
"""Initial weights of the geometry head's convolutions (each followed by GroupNorm): ``gdrnpp``, normal
with std 0.001 as GDRNPP; ``torch``, PyTorch's default (Kaiming-uniform). Under Adam-type optimizers a
step moves every weight by about the learning rate, so weights of 0.001 in front of a scale-invariant
GroupNorm change direction almost completely at each step until they have grown: ``docs/training.md``."""
BatchNorm = Literal["train", "frozen"]
"""The backbone's BatchNorm layers: ``train`` (batch statistics, learnt affine, as GDRNPP) or ``frozen``
(the pretrained running statistics and affine kept fixed: timm's ``FrozenBatchNorm2d``, the usual choice
where the batch is small; it needs pretrained weights to keep)."""
MAX_INPUT_RES = 2048
MAX_CHANNELS = 4096
MAX_REGIONS = 1024


@dataclass(frozen=True)
class NetworkConfig:
    """The network's shape.

    backbone: a timm model name (``convnext_base`` as GDRNPP on GPU; ``tf_efficientnet_lite0`` on CPU);
    pretrained: the weights it starts from (``eprogdr.net.backbone``): None (random), a package-shipped
    ImageNet checkpoint (``efficientnet-lite0``/``1``/``2``), ``timm`` (timm's hub) or a state-dict path.
    input_res / output_res: crop and dense-map sizes (256 / 64 published; output_res = input_res / 4).
    head_channels: the geometry head's width (256 published). pnp_channels: Patch-PnP's conv width (128
    published). num_regions: the surface regions of the head's region classification and of Patch-PnP's
    attention (64 published; the training labels use as many farthest-point regions).
    head_init: :data:`HeadInit`. batch_norm: :data:`BatchNorm`.
    backbone_kwargs: extra arguments of ``timm.create_model``, e.g. ``{ls_init_value: 1.0}``: ConvNeXt's
    layer scales start at 1e-6, which keeps a from-scratch network's blocks nearly off for the first
    thousands of steps (fine over 300 ImageNet epochs, not on a CPU budget).
    """

    backbone: str = "convnext_base"
    pretrained: str | bool | None = None
    input_res: int = 256
    output_res: int = 64
    head_channels: int = 256
    pnp_channels: int = 128
    num_regions: int = 64
    head_init: HeadInit = "gdrnpp"
    batch_norm: BatchNorm = "train"
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pretrained", check_pretrained(self.pretrained))
        if self.head_init not in get_args(HeadInit):
            raise InputError(
                f"expected one of {list(get_args(HeadInit))}, got {self.head_init!r}", field="head_init"
            )
        if self.batch_norm not in get_args(BatchNorm):
            raise InputError(
                f"expected one of {list(get_args(BatchNorm))}, got {self.batch_norm!r}", field="batch_norm"
            )
        if self.batch_norm == "frozen" and self.pretrained is None:
            raise InputError(
                "frozen keeps the pretrained statistics, and pretrained is null (random weights): "
                "set pretrained or batch_norm: train",
                field="batch_norm",
            )
        if not isinstance(self.backbone_kwargs, dict) or not all(
            isinstance(k, str) for k in self.backbone_kwargs
        ):
            raise InputError(
                f"expected a mapping of timm arguments, got {self.backbone_kwargs!r}", field="backbone_kwargs"
            )
        if not isinstance(self.backbone, str) or not self.backbone:
            raise InputError(f"expected a timm model name, got {self.backbone!r}", field="backbone")
        for name, hi in (
            ("input_res", MAX_INPUT_RES),
            ("output_res", MAX_INPUT_RES),
            ("head_channels", MAX_CHANNELS),
            ("pnp_channels", MAX_CHANNELS),
            ("num_regions", MAX_REGIONS),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= hi:
                raise InputError(f"expected a positive integer <= {hi}, got {v!r}", field=name)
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
