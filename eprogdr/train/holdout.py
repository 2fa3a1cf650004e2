"""What a training run validates on: the last scenes of its split, and an evenly spaced subset of them."""

from __future__ import annotations

import numpy as np

from eprogdr.bop.dataset import BopDataset
from eprogdr.errors import InputError


def held_out_scenes(dataset: BopDataset, split: str, n_val: int) -> tuple[list[int], list[int]]:
    """The scenes of ``split`` to train on and the last ``n_val`` to validate on (disjoint scenes)."""
    scenes = dataset.scene_ids(split)
    if len(scenes) <= n_val:
        raise InputError(
            f"split {split!r} has {len(scenes)} scene(s); {n_val} are held out for validation and at "
            "least one must remain",
            path=dataset.split_dir(split),
        )
    return scenes[: len(scenes) - n_val], scenes[len(scenes) - n_val :]


def evenly_spaced(n_items: int, n: int) -> list[int]:
    """At most ``n`` indices of ``range(n_items)``, spread evenly from the first to the last (sorted)."""
    keep = np.linspace(0, n_items - 1, min(n, n_items)).round().astype(int)
    return sorted(set(keep.tolist()))
