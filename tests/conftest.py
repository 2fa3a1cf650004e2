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


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: renders full-size datasets or runs whole commands (minutes)")
