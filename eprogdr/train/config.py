"""Training configuration: frozen dataclasses, loadable from YAML/JSON, written resolved into every run.

A file holds any subset of ``network``, ``data``, ``phase1``, ``phase2`` and the top-level fields of
:class:`TrainConfig`; unknown keys are refused with their path in the file (``phase2.optim.lr``).
Defaults are the published ones (GDRNPP for phase 1, EPRO-GDR for phase 2); the demo's CPU settings
live in ``configs/demo.yaml``. The generic readers and writer (:func:`build_config`,
:func:`read_config`, :func:`config_to_dict`) serve any such dataclass (the detector's too).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from eprogdr.data.config import RoiDataConfig
from eprogdr.errors import InputError
from eprogdr.net.config import NetworkConfig
from eprogdr.text_files import load_mapping

C = TypeVar("C")
Phase = Literal[1, 2]
Precision = Literal["float32", "bfloat16"]
"""The network forward's precision in training: ``bfloat16`` autocasts it (weights, losses, optimizer and
the pose decoding stay float32); fast on CPUs with AMX or AVX512-BF16 and on recent GPUs."""


def check_precision(value: Any, field: str = "precision") -> None:
    if value not in typing.get_args(Precision):
        raise InputError(f"expected one of {list(typing.get_args(Precision))}, got {value!r}", field=field)


def check_loss_weights(weights: Any) -> None:
    """Every field of the dataclass ``weights`` is a number >= 0; InputError naming the field otherwise."""
    for f in dataclasses.fields(weights):
        v = getattr(weights, f.name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
            raise InputError(f"expected a number >= 0, got {v!r}", field=f.name)


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (0 switches a term off)."""

    coord: float = 1.0
    mask_visib: float = 1.0
    mask_amodal: float = 1.0
    region: float = 1.0
    point_matching: float = 1.0
    centroid: float = 1.0
    z: float = 1.0
    kl: float = 0.0
    rotation: float = 0.0
    translation: float = 0.0

    def __post_init__(self) -> None:
        check_loss_weights(self)


PHASE1_LOSSES = LossWeights()
"""GDRNPP: coordinates, both masks, regions, symmetric point matching (rotation), centroid and depth."""
PHASE2_LOSSES = LossWeights(
    region=0.005, point_matching=0.0, centroid=0.0, z=0.0, kl=0.2, rotation=1.0, translation=1.0
)
"""EPRO-GDR: EPro-PnP's KL (0.2), region as a regulariser (0.005), angular loss (1.0) and EPro-PnP v2's
translation term (1.0) on the differentiable Gauss-Newton step; Patch-PnP's losses off."""


@dataclass(frozen=True)
class OptimConfig:
    """The optimizer's settings (the optimizer is ``PhaseConfig.optimizer``; GDRNPP's Ranger by default,
    which in GDRNPP also centralises gradients, timm's does not) and GDRNPP's flat-and-anneal schedule.

    The learning rate rises linearly from ``warmup_factor``·lr over ``warmup_steps``, stays flat until
    ``anneal_point``·max_steps, then follows a cosine to 0 at ``max_steps``.
    """

    lr: float = 8e-4
    weight_decay: float = 0.01
    warmup_steps: int = 1000
    warmup_factor: float = 0.001
    anneal_point: float = 0.72
    grad_clip: float = 10.0


@dataclass(frozen=True)
class PhaseConfig:
    """One training phase. ``batch_size`` is the global batch (split over processes); ``patience``: stop
    after this many validations without a better ADD(-S) 0.1d (0: never). ``optimizer``: a timm optimizer
    name (``timm.optim.create_optimizer_v2``); GDRNPP's Ranger by default, ``adamw`` for the CPU recipe
    (``docs/training.md``: RAdam's rectification and Lookahead cut the first few hundred steps' progress)."""

    optimizer: str = "lookahead_radamw"
    batch_size: int = 48
    max_steps: int = 10000
    optim: OptimConfig = OptimConfig()
    losses: LossWeights = PHASE1_LOSSES
    val_every: int = 500
    patience: int = 5
    checkpoint_every: int = 200
    log_every: int = 20


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    val_scenes: the last ``val_scenes`` scene ids of the split are held out for validation (disjoint
    scenes); val_max_rois caps the validation RoIs. num_workers: data-loader processes (0: in the
    training process). threads: torch intra-op threads per process (0: torch's default).
    time_limit_min: stop (with a checkpoint) after this many minutes of training, 0 = none.
    num_model_points: points of the point-matching loss (3000 published). precision: see
    :data:`Precision`; channels_last: NHWC tensors (faster convolutions on CPU).
    """

    network: NetworkConfig = NetworkConfig()
    data: RoiDataConfig = RoiDataConfig()
    phase1: PhaseConfig = PhaseConfig()
    phase2: PhaseConfig = PhaseConfig(
        batch_size=72, max_steps=4000, optim=OptimConfig(warmup_steps=400), losses=PHASE2_LOSSES
    )
    split: str = "train_pbr"
    val_scenes: int = 2
    val_max_rois: int = 256
    num_workers: int = 2
    threads: int = 0
    seed: int = 0
    time_limit_min: float = 0.0
    num_model_points: int = 3000
    precision: Precision = "float32"
    channels_last: bool = False
    object_ids: tuple[int, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        check_precision(self.precision)

    def phase(self, phase: int) -> PhaseConfig:
        return self.phase1 if phase == 1 else self.phase2


def build_config(cls: type[C], data: Any, path: Path | None = None) -> C:
    """A config dataclass ``cls`` from a mapping, recursively, over the defaults of ``cls()``; InputError
    with the key's path (``phase2.optim.lr``) and ``path`` (the file it came from) for a bad value."""
    return _update(cls(), data, "", path)


def read_config(cls: type[C], path: str | Path, what: str) -> C:
    """A config dataclass ``cls`` from a YAML or JSON file (``what`` names it in errors)."""
    path = Path(path)
    return build_config(cls, load_mapping(path, what), path)


def _update(base: Any, data: Any, where: str, path: Path | None):
    if not isinstance(data, dict):
        raise InputError(f"expected a mapping, got {type(data).__name__}", path=path, field=where or None)
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(
            f"unknown option(s) {unknown}; expected some of {sorted(names)}", path=path, field=where or None
        )
    changes = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _update(current, value, sub, path)
        else:
            changes[key] = _convert(hints[key], value, sub, path)
    try:
        return dataclasses.replace(base, **changes)
    except InputError as e:
        raise InputError(
            e.detail, path=path, field=f"{where}.{e.field}" if where and e.field else e.field or where or None
        ) from None


def _convert(hint: Any, value: Any, where: str, path: Path | None):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options[:-1]:
            try:
                return _convert(option, value, where, path)
            except InputError:
                pass
        return _convert(options[-1], value, where, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise InputError(f"expected a list, got {value!r}", path=path, field=where)
        return tuple(_convert(args[0], v, where, path) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"expected true or false, got {value!r}", path=path, field=where)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"expected an integer, got {value!r}", path=path, field=where)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"expected a number, got {value!r}", path=path, field=where)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise InputError(f"expected a string, got {value!r}", path=path, field=where)
        return value
    return value


def config_from_mapping(data: dict[str, Any], path: Path | None = None) -> TrainConfig:
    return build_config(TrainConfig, data, path)


def load_config(path: str | Path) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML or JSON file (defaults for what it leaves out)."""
    return read_config(TrainConfig, path, "training config")


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain JSON/YAML-able mapping (tuples as lists) of a config dataclass, that :func:`build_config`
    reads back."""

    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    def walk(obj):
        return {
            f.name: (
                walk(getattr(obj, f.name))
                if dataclasses.is_dataclass(getattr(obj, f.name))
                else plain(getattr(obj, f.name))
            )
            for f in dataclasses.fields(obj)
        }

    return walk(config)
