"""Tiny training data and tiny trained checkpoints for the network, training and estimator tests.

Wired into ``tests/conftest.py`` as session fixtures: ``tiny_train_dataset`` (train_pbr, objects of
``TINY_OBJECT_IDS``) and ``tiny_checkpoints`` (phase-1 and phase-2 runs of ``configs/tiny.yaml``).
"""

from __future__ import annotations

from pathlib import Path

from eprogdr.synth import SynthConfig, generate_dataset
from tests.synth_fixtures import TINY_OBJECT_IDS

REPO = Path(__file__).resolve().parents[1]
TINY_CONFIG = REPO / "configs" / "tiny.yaml"


def tiny_train_config() -> SynthConfig:
    """train_pbr: 3 scenes x 3 images, 160x120, the tiny multi-view dataset's objects."""
    return SynthConfig(
        split="train_pbr",
        n_scenes=3,
        images_per_scene=3,
        width=160,
        height=120,
        seed=3,
        object_ids=TINY_OBJECT_IDS,
        objects_per_scene=(4, 5),
        distractors_per_scene=(0, 1),
    )


def make_tiny_train_dataset(root: Path) -> Path:
    return generate_dataset(Path(root) / "tiny_train", tiny_train_config(), show_progress=False)


def train_tiny(dataset: Path, root: Path) -> dict[str, Path]:
    """Phase 1 then phase 2 of the tiny config (a few steps each); the runs' best checkpoints."""
    from eprogdr.train.config import load_config
    from eprogdr.train.trainer import train

    cfg = load_config(TINY_CONFIG)
    train(cfg, dataset, 1, root / "phase1")
    train(cfg, dataset, 2, root / "phase2", init=root / "phase1" / "best.pt")
    return {"phase1": root / "phase1" / "best.pt", "phase2": root / "phase2" / "best.pt"}
