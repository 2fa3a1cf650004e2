"""Checkpoints: the shipped ones (package data) and the file format.

Shipped (the one registry, :data:`SHIPPED`): ``demo_estimator.pt`` — see ``docs/model_card_estimator.md``;
``demo_detector.pt`` — see ``docs/model_card_detector.md``. A command or a ``from_checkpoint`` takes a
path or a shipped name (``"demo"``); :func:`shipped_path` and :func:`resolve` turn either into a file.

The format (reading, writing, checksums, the fields of each kind): ``eprogdr.checkpoints.io`` and
``eprogdr.checkpoints.contents`` (they import torch; this module does not).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

from eprogdr.errors import InputError

Kind = Literal["estimator", "detector"]
ESTIMATOR: Kind = "estimator"
DETECTOR: Kind = "detector"
KINDS: tuple[Kind, ...] = (ESTIMATOR, DETECTOR)
DEMO = "demo"
"""The shipped checkpoints' name: the built-in demo objects."""


@dataclass(frozen=True)
class ShippedCheckpoint:
    """A checkpoint in this package: its ``kind``, name, file and model card."""

    kind: Kind
    name: str
    file: str
    model_card: str


SHIPPED: tuple[ShippedCheckpoint, ...] = (
    ShippedCheckpoint(ESTIMATOR, DEMO, "demo_estimator.pt", "docs/model_card_estimator.md"),
    ShippedCheckpoint(DETECTOR, DEMO, "demo_detector.pt", "docs/model_card_detector.md"),
)


def shipped(kind: Kind, name: str) -> ShippedCheckpoint | None:
    """The shipped checkpoint of ``kind`` called ``name``, or None."""
    for s in SHIPPED:
        if s.kind == kind and s.name == name:
            return s
    return None


def shipped_names(kind: Kind) -> tuple[str, ...]:
    return tuple(s.name for s in SHIPPED if s.kind == kind)


def shipped_path(kind: Kind, name: str) -> Path:
    """The file of the shipped checkpoint ``name`` of ``kind`` (it may be missing from an installation);
    InputError for a name that is not shipped."""
    s = shipped(kind, name)
    if s is None:
        raise InputError(f"no shipped {kind} checkpoint {name!r}; shipped: {list(shipped_names(kind))}")
    return Path(str(resources.files(__name__) / s.file))


def is_shipped_name(kind: Kind, path_or_name: object) -> bool:
    return isinstance(path_or_name, str) and shipped(kind, path_or_name) is not None


def resolve(kind: Kind, path_or_name: str | Path) -> Path:
    """A checkpoint path, or the file of a shipped name of ``kind`` (``"demo"``)."""
    if isinstance(path_or_name, str) and shipped(kind, path_or_name) is not None:
        return shipped_path(kind, path_or_name)
    return Path(path_or_name)
