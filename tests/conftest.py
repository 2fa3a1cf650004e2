"""Shared fixtures. The tiny synthetic dataset is generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Two cores: keep the math libraries from oversubscribing them while pytest runs.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def tiny_multiview_dataset(tmp_path_factory) -> Path:
    """A small multi-view BOP dataset (test split: 2 scenes x 3 views, 160x120, demo objects)."""
    from tests.synth_fixtures import make_tiny_multiview_dataset

    return make_tiny_multiview_dataset(tmp_path_factory.mktemp("tiny_multiview"))


@pytest.fixture(scope="session")
def tiny_train_dataset(tmp_path_factory) -> Path:
    """A tiny train_pbr dataset (3 scenes x 3 images, 160x120) of the tiny multi-view dataset's objects."""
    from tests.network_fixtures import make_tiny_train_dataset

    return make_tiny_train_dataset(tmp_path_factory.mktemp("tiny_train"))


@pytest.fixture(scope="session")
def tiny_checkpoints(tiny_train_dataset, tmp_path_factory) -> dict[str, Path]:
    """Phase-1 and phase-2 checkpoints of ``configs/tiny.yaml`` trained for a few steps."""
    from tests.network_fixtures import train_tiny

    return train_tiny(tiny_train_dataset, tmp_path_factory.mktemp("tiny_runs"))


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "slow: runs whole commands, scripts or documents as written, multi-process training or full-size "
        "renders; `make test` leaves them out, `make test-all` (and CI) runs them",
    )
