"""What an estimator or a detector checkpoint must hold, checked field by field before a network is built.

A crafted or damaged file (``model`` a tensor, ``n_train_points`` NaN, ``obj_ids`` strings, a detector
checkpoint where an estimator is expected) is one InputError naming the file and the field. Inference
reads only the parts of the training config it needs (``network`` and, for the estimator, ``data.pad`` and
``pnp``, the cost its distributions are sampled under; a checkpoint without it was trained at the default),
and for the estimator its ``calibration`` (the temperatures ``eprogdr calibrate`` fitted; none: 1)
through the generic loader (``eprogdr.config_io``): no import of the training package, and the weights
always come from the checkpoint (``pretrained`` only tells which input normalisation they were trained
with; no model hub or weights file is ever read when a trained checkpoint is loaded).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from eprogdr.checkpoints import DETECTOR, ESTIMATOR
from eprogdr.checkpoints.io import check_state_dict, checkpoint_kind, load_checkpoint
from eprogdr.config_io import build_config
from eprogdr.data.config import RoiDataConfig
from eprogdr.errors import InputError
from eprogdr.estimator.temperature import Calibration
from eprogdr.net.config import NetworkConfig
from eprogdr.pnp.config import PnPConfig

MAX_OBJECTS = 100_000


@dataclass(frozen=True, eq=False)
class EstimatorCheckpoint:
    """The fields of an estimator checkpoint that inference uses."""

    path: Path
    network: NetworkConfig
    pad: float
    pnp: PnPConfig
    calibration: Calibration
    obj_ids: tuple[int, ...]
    n_train_points: int
    state: dict[str, torch.Tensor]


@dataclass(frozen=True, eq=False)
class DetectorCheckpoint:
    """The fields of a detector checkpoint that inference uses (``network``: a ``DetectorNetConfig``)."""

    path: Path
    network: Any
    input_wh: tuple[int, int]
    obj_ids: tuple[int, ...]
    state: dict[str, torch.Tensor]


def read_estimator_checkpoint(path: str | Path) -> EstimatorCheckpoint:
    """An estimator checkpoint (training or exported), every field checked; InputError naming the file
    and the field, or saying that it is a detector checkpoint."""
    path = Path(path)
    ckpt = load_checkpoint(path)
    kind = checkpoint_kind(ckpt, path)
    if kind != ESTIMATOR:
        raise InputError(
            f"is a {kind} checkpoint (kind {kind!r}): it finds 2D boxes, it does not estimate poses; give it "
            "as the detector (--detector, Detector.from_checkpoint) and an estimator checkpoint here",
            path=path,
        )
    config = _mapping(ckpt, "config", path)
    network = _section(NetworkConfig, config, "network", path)
    data = _section(RoiDataConfig, config, "data", path)
    pnp = _section(PnPConfig, config, "pnp", path)
    calibration = _section(Calibration, ckpt, "calibration", path, prefix="")
    n_train = _field(ckpt, "n_train_points", path)
    if (
        isinstance(n_train, bool)
        or not isinstance(n_train, int | float)
        or not math.isfinite(n_train)
        or n_train != int(n_train)
        or not 0 < n_train <= 10**8
    ):
        raise InputError(f"expected a positive integer, got {n_train!r}", path=path, field="n_train_points")
    return EstimatorCheckpoint(
        path=path,
        network=network,
        pad=data.pad,
        pnp=pnp,
        calibration=calibration,
        obj_ids=obj_ids_of(ckpt, path),
        n_train_points=int(n_train),
        state=check_state_dict(_field(ckpt, "model", path), path),
    )


def read_detector_checkpoint(path: str | Path) -> DetectorCheckpoint:
    """A detector checkpoint (training or exported), every field checked; InputError naming the file and
    the field, or saying that it is an estimator checkpoint."""
    from eprogdr.detector.config import DetectorDataConfig, DetectorNetConfig

    path = Path(path)
    ckpt = load_checkpoint(path)
    kind = checkpoint_kind(ckpt, path)
    if ckpt.get("kind") != DETECTOR:
        raise InputError(
            f"not a detector checkpoint (kind {ckpt.get('kind')!r}, expected {DETECTOR!r}; an estimator "
            "checkpoint goes to Estimator.from_checkpoint, --checkpoint of predict or --estimator)",
            path=path,
            field="kind" if kind == DETECTOR else None,
        )
    config = _mapping(ckpt, "config", path)
    network = _section(DetectorNetConfig, config, "network", path)
    data = _section(DetectorDataConfig, config, "data", path)
    s = network.output_stride
    for name in ("input_width", "input_height"):
        if getattr(data, name) % s:
            raise InputError(
                f"expected a multiple of the output stride {s}, got {getattr(data, name)}",
                path=path,
                field=f"config.data.{name}",
            )
    return DetectorCheckpoint(
        path=path,
        network=network,
        input_wh=(data.input_width, data.input_height),
        obj_ids=obj_ids_of(ckpt, path),
        state=check_state_dict(_field(ckpt, "model", path), path),
    )


def _field(ckpt: Mapping[str, Any], name: str, path: Path) -> Any:
    if name not in ckpt:
        raise InputError("missing: not a checkpoint of this kind, or a damaged one", path=path, field=name)
    return ckpt[name]


def _mapping(ckpt: Mapping[str, Any], name: str, path: Path) -> Mapping[str, Any]:
    value = _field(ckpt, name, path)
    if not isinstance(value, Mapping):
        raise InputError(f"expected a mapping, got {type(value).__name__}", path=path, field=name)
    return value


def _section(cls: type, config: Mapping[str, Any], name: str, path: Path, prefix: str = "config."):
    value = config.get(name, {})
    try:
        return build_config(cls, value)
    except InputError as e:
        where = f"{prefix}{name}" + (f".{e.field}" if e.field else "")
        raise InputError(f"invalid ({e.detail})", path=path, field=where) from None


def obj_ids_of(ckpt: Mapping[str, Any], path: str | Path) -> tuple[int, ...]:
    """The checkpoint's ``obj_ids``: distinct integers; InputError naming the file and the field."""
    ids = _field(ckpt, "obj_ids", path)
    ok = isinstance(ids, list | tuple) and 0 < len(ids) <= MAX_OBJECTS
    ok = ok and all(not isinstance(o, bool) and isinstance(o, int) and 0 <= o <= 10**9 for o in ids)
    if not ok or len(set(ids)) != len(ids):
        shown = repr(ids) if len(repr(ids)) <= 80 else repr(ids)[:77] + "..."
        raise InputError(
            f"expected a list of distinct integer object ids, got {shown}", path=path, field="obj_ids"
        )
    return tuple(int(o) for o in ids)
