"""Checks of a set of pose distributions against the dataset they claim to describe."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

from eprogdr.bop.records import ImageRecord, ObjectModel, Scene
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError


class DatasetLike(Protocol):
    """The part of ``eprogdr.bop.dataset.BopDataset`` used here."""

    def scene_ids(self, split: str) -> list[int]: ...
    def scene(self, split: str, scene_id: int) -> Scene: ...
    def models(self) -> Mapping[int, ObjectModel]: ...
    def image_size(self, record: ImageRecord) -> tuple[int, int]: ...


def validate_detections(
    dataset: DatasetLike,
    split: str,
    detections: Sequence[DetectionDistribution],
    models: Mapping[int, ObjectModel],
    source: Path | None = None,
) -> None:
    """Every detection must name an image of ``split`` and an object with a model."""
    scene_ids = set(dataset.scene_ids(split))
    images: dict[int, set[int]] = {}
    for i, det in enumerate(detections):
        if det.scene_id not in scene_ids:
            raise InputError(
                f"detection {i}: scene_id {det.scene_id} is not in split {split!r} of the dataset "
                f"(scenes {sorted(scene_ids)})",
                path=source,
                field="scene_id",
            )
        if det.scene_id not in images:
            images[det.scene_id] = set(dataset.scene(split, det.scene_id).images)
        if det.im_id not in images[det.scene_id]:
            raise InputError(
                f"detection {i}: scene_id {det.scene_id} has no image im_id {det.im_id} in the "
                f"dataset (has {sorted(images[det.scene_id])})",
                path=source,
                field="im_id",
            )
        if det.distribution.obj_id not in models:
            raise InputError(
                f"detection {i}: unknown obj_id {det.distribution.obj_id}; the dataset's models are "
                f"{sorted(models)}",
                path=source,
                field="obj_id",
            )
