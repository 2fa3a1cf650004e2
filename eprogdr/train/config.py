"""Training configuration: frozen dataclasses, loadable from YAML/JSON, written resolved into every run.

A file holds any subset of ``network``, ``data``, ``phase1``, ``phase2`` and the top-level fields of
:class:`TrainConfig`, and may start from another file (``base: demo.yaml``); unknown keys are refused
with their path in the file (``phase2.optim.lr``), and so is every value out of its range, before any
work (the generic loader is ``eprogdr.config_io``, which the detector's config shares). Defaults are the
published ones (GDRNPP for phase 1, EPRO-GDR for phase 2); the demo's CPU settings live in
``configs/demo.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from eprogdr.config_io import (
    MAX_BATCH_SIZE,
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
from eprogdr.data.config import RoiDataConfig
from eprogdr.errors import InputError
from eprogdr.net.config import NetworkConfig
from eprogdr.pnp.config import PnPConfig

Phase = Literal[1, 2]
MAX_MODEL_POINTS = 100_000

__all__ = [
    "MAX_BATCH_SIZE",
    "LossWeights",
    "OptimConfig",
    "PhaseConfig",
    "Precision",
    "TrainConfig",
    "build_config",
    "check_loss_weights",
    "check_object_ids",
    "check_precision",
    "check_split",
    "config_from_mapping",
    "config_to_dict",
    "load_config",
    "read_config",
]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (0 switches a term off; finite, one at least > 0)."""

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
class PhaseConfig:
    """One training phase. ``batch_size`` is the global batch (split over processes; at most
    :data:`MAX_BATCH_SIZE`); ``patience``: stop after this many validations without a better ADD(-S) 0.1d
    (0: never). ``optimizer``: a timm optimizer name (``timm.optim.create_optimizer_v2``); GDRNPP's Ranger
    by default, ``adamw`` for the CPU recipe (``docs/training.md``: RAdam's rectification and Lookahead
    cut the first few hundred steps' progress). ``optim``: :class:`~eprogdr.config_io.OptimConfig`.
    ``val_every``, ``checkpoint_every``, ``log_every``: in steps (>= 1)."""

    optimizer: str = "lookahead_radamw"
    batch_size: int = 48
    max_steps: int = 10000
    optim: OptimConfig = OptimConfig()
    losses: LossWeights = PHASE1_LOSSES
    val_every: int = 500
    patience: int = 5
    checkpoint_every: int = 200
    log_every: int = 20

    def __post_init__(self) -> None:
        check_training_loop(self)


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    pnp: EPro-PnP's cost (:class:`~eprogdr.pnp.config.PnPConfig`: its Huber threshold), which phase 2
    trains under and the checkpoint carries to inference (phase 1 does not use it).
    val_scenes: the last ``val_scenes`` scene ids of the split are held out for validation (disjoint
    scenes; at least 1); val_max_rois caps the validation RoIs. num_workers: data-loader processes (0: in
    the training process). threads: torch intra-op threads per process (0: torch's default).
    time_limit_min: stop (with a checkpoint) after this many minutes of training, 0 = none.
    num_model_points: points of the point-matching loss (3000 published). precision: see
    :data:`~eprogdr.config_io.Precision`; channels_last: NHWC tensors (faster convolutions on CPU).
    object_ids: the objects to train for (each must have a model in the dataset; default: every model).
    seed: in [0, 2^32 - 1].
    """

    network: NetworkConfig = NetworkConfig()
    data: RoiDataConfig = RoiDataConfig()
    pnp: PnPConfig = PnPConfig()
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
        check_split(self.split)
        check_val_scenes(self.val_scenes)
        check_int(self.val_max_rois, "val_max_rois", lo=1, hi=10**6)
        check_int(self.num_workers, "num_workers", lo=0, hi=MAX_WORKERS)
        check_int(self.threads, "threads", lo=0, hi=MAX_THREADS)
        check_int(self.seed, "seed", lo=0, hi=MAX_SEED)
        check_number(self.time_limit_min, "time_limit_min", ge=0)
        check_int(self.num_model_points, "num_model_points", lo=16, hi=MAX_MODEL_POINTS)
        check_precision(self.precision)
        if not isinstance(self.channels_last, bool):
            raise InputError(f"expected true or false, got {self.channels_last!r}", field="channels_last")
        check_object_ids(self.object_ids)

    def phase(self, phase: int) -> PhaseConfig:
        return self.phase1 if phase == 1 else self.phase2


def config_from_mapping(data: dict[str, Any], path: Path | None = None) -> TrainConfig:
    return build_config(TrainConfig, data, path)


def load_config(path: str | Path) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML or JSON file and its bases (defaults for what it leaves out)."""
    return read_config(TrainConfig, path, "training config")
