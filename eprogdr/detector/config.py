"""Detector configuration: frozen dataclasses, loadable from YAML/JSON, written resolved into every run.

A file holds any subset of ``network``, ``data``, ``optim``, ``losses`` and the top-level fields of
:class:`DetectorTrainConfig`; unknown keys are refused with their path in the file (``data.flip_prob``),
by the same loader as the estimator's training config (``eprogdr.config_io``; a file may start from
another with ``base:``), and every value out of its range is refused before any work. No torch import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eprogdr.config_io import (
    MAX_SEED,
    MAX_THREADS,
    MAX_WORKERS,
    OptimConfig,
    Precision,
    build_config,
    check_int,
    check_loss_weights,
    check_number,
    check_object_ids,
    check_precision,
    check_split,
    check_training_loop,
    check_val_scenes,
    config_to_dict,
    read_config,
)
from eprogdr.errors import InputError
from eprogdr.net.weights import check_pretrained

MAX_INPUT_SIDE = 4096
MAX_CHANNELS = 4096


def _positive_int(obj: Any, *names: str, hi: int | None = None) -> None:
    for name in names:
        check_int(getattr(obj, name), name, lo=1, hi=hi)


def _unit_interval(obj: Any, *names: str) -> None:
    for name in names:
        check_number(getattr(obj, name), name, ge=0.0, le=1.0)


@dataclass(frozen=True)
class DetectorNetConfig:
    """The CenterNet-style network (Zhou et al. 2019, "Objects as Points").

    backbone: a timm model name, built with ``features_only``; its levels at ``output_stride`` and
    coarser are fused top-down (1x1 laterals, nearest upsampling, sum) into one map at ``output_stride``
    (4 or 8 px of the network input), where three heads predict class heatmaps, box size and sub-pixel
    centre offset. pretrained: the weights the backbone starts from (``eprogdr.net.backbone``): None
    (random), a package-shipped ImageNet checkpoint (``efficientnet-lite0``/``1``/``2``), ``timm`` (timm's
    hub) or a state-dict path. neck_channels / head_channels: widths of the fused map and of
    the heads' hidden 3x3 convolution.
    """

    backbone: str = "regnetx_002"
    pretrained: str | bool | None = None
    output_stride: int = 8
    neck_channels: int = 64
    head_channels: int = 64

    def __post_init__(self) -> None:
        if not isinstance(self.backbone, str) or not self.backbone:
            raise InputError(f"expected a timm model name, got {self.backbone!r}", field="backbone")
        object.__setattr__(self, "pretrained", check_pretrained(self.pretrained))
        if self.output_stride not in (4, 8):
            raise InputError(f"expected 4 or 8, got {self.output_stride!r}", field="output_stride")
        _positive_int(self, "neck_channels", "head_channels", hi=MAX_CHANNELS)


@dataclass(frozen=True)
class DetectorDataConfig:
    """Network input and training augmentation.

    input_width / input_height: network input in pixels (multiples of the output stride); an image is
    resized to fit inside it keeping its aspect ratio (letterbox, padded right and bottom).
    min_visib_fract: training instances need at least this visible fraction (``scene_gt_info.json``);
    their boxes are ``bbox_visib``. min_box_px: boxes smaller than this (input pixels, after
    augmentation and clipping) are dropped. color_aug_prob: chance of the colour chain
    (``eprogdr.data.augment``). flip_prob: horizontal flip. scale_jitter / shift_jitter: the image is
    scaled by a factor in [1 - scale_jitter, 1 + scale_jitter] and shifted by up to shift_jitter of the
    input size (training only).
    """

    input_width: int = 320
    input_height: int = 240
    min_visib_fract: float = 0.1
    min_box_px: float = 4.0
    color_aug_prob: float = 0.8
    flip_prob: float = 0.5
    scale_jitter: float = 0.25
    shift_jitter: float = 0.1

    def __post_init__(self) -> None:
        _positive_int(self, "input_width", "input_height", hi=MAX_INPUT_SIDE)
        _unit_interval(self, "min_visib_fract", "color_aug_prob", "flip_prob", "shift_jitter")
        check_number(self.scale_jitter, "scale_jitter", ge=0.0, lt=1.0)
        check_number(self.min_box_px, "min_box_px", ge=0.0)


@dataclass(frozen=True)
class DetectorLossWeights:
    """CenterNet's weights: focal heatmap loss 1, size L1 0.1, offset L1 1."""

    heatmap: float = 1.0
    size: float = 0.1
    offset: float = 1.0

    def __post_init__(self) -> None:
        check_loss_weights(self)


@dataclass(frozen=True)
class DetectorTrainConfig:
    """A detector training run (``eprogdr train-detector``).

    batch_size: the global batch (split over ``torchrun`` processes). precision: ``float32``, or
    ``bfloat16`` (autocast of the forward; weights, losses and optimizer stay float32; fast on CPUs with
    AMX or AVX512-BF16 and on GPUs). channels_last: NHWC tensors (faster convolutions on CPU). optim:
    learning rate, weight decay, warm-up and flat-and-anneal schedule (``eprogdr.train.schedule``);
    optimizer: a timm optimizer name.
    val_scenes: the last ``val_scenes`` scene ids of the split are held out; validation runs the detector
    with the default ``DetectorOptions`` on at most ``val_max_images`` of their images and reports
    recall at IoU ``val_iou`` (the metric of ``best.pt``) and precision. patience: stop after this many
    validations without a better recall (0: never). num_workers: data-loader processes. threads: torch
    intra-op threads per process (0: torch's default). time_limit_min: stop (with a checkpoint) after this
    many minutes of training in one invocation, 0 = none. object_ids: the classes (each must have a model
    in the dataset; default: every model). batch_size: at most :data:`MAX_BATCH_SIZE`; seed: in
    [0, 2^32 - 1].
    """

    network: DetectorNetConfig = DetectorNetConfig()
    data: DetectorDataConfig = DetectorDataConfig()
    optim: OptimConfig = OptimConfig(lr=2e-3, weight_decay=1e-4, warmup_steps=100, anneal_point=0.6)
    losses: DetectorLossWeights = DetectorLossWeights()
    optimizer: str = "adamw"
    precision: Precision = "float32"
    channels_last: bool = False
    batch_size: int = 16
    max_steps: int = 3000
    val_every: int = 250
    checkpoint_every: int = 100
    log_every: int = 20
    patience: int = 0
    split: str = "train_pbr"
    val_scenes: int = 2
    val_max_images: int = 64
    val_iou: float = 0.5
    num_workers: int = 1
    threads: int = 0
    seed: int = 0
    time_limit_min: float = 0.0
    object_ids: tuple[int, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        check_training_loop(self)
        check_int(self.val_max_images, "val_max_images", lo=1, hi=10**6)
        check_val_scenes(self.val_scenes)
        check_int(self.num_workers, "num_workers", lo=0, hi=MAX_WORKERS)
        check_int(self.threads, "threads", lo=0, hi=MAX_THREADS)
        check_int(self.seed, "seed", lo=0, hi=MAX_SEED)
        check_precision(self.precision)
        if not isinstance(self.channels_last, bool):
            raise InputError(f"expected true or false, got {self.channels_last!r}", field="channels_last")
        check_number(self.val_iou, "val_iou", gt=0.0, le=1.0)
        check_number(self.time_limit_min, "time_limit_min", ge=0.0)
        check_split(self.split)
        check_object_ids(self.object_ids)
        s = self.network.output_stride
        for name in ("input_width", "input_height"):
            if getattr(self.data, name) % s:
                raise InputError(
                    f"expected a multiple of the output stride {s}, got {getattr(self.data, name)}",
                    field=f"data.{name}",
                )


def detector_config_from_mapping(data: dict[str, Any], path: Path | None = None) -> DetectorTrainConfig:
    return build_config(DetectorTrainConfig, data, path)


def load_detector_config(path: str | Path) -> DetectorTrainConfig:
    """A :class:`DetectorTrainConfig` from a YAML or JSON file (defaults for what it leaves out)."""
    return read_config(DetectorTrainConfig, path, "detector training config")


detector_config_to_dict = config_to_dict
"""Plain YAML/JSON-able mapping that :func:`detector_config_from_mapping` reads back."""
