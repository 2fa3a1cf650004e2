"""``eprogdr.atomic_io``: atomic writes that keep the user's umask (mkstemp alone gives 0600)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from eprogdr.atomic_io import atomic_path, atomic_write_text, current_umask


@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


@pytest.mark.parametrize("mask, want", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_written_files_keep_the_umask(tmp_path, umask, mask, want):
    umask(mask)
    assert current_umask() == mask
    atomic_write_text(tmp_path / "a.json", "{}")
    with atomic_path(tmp_path / "b.npz") as tmp:
        np.savez(tmp, x=np.zeros(2))
    for name in ("a.json", "b.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == want, name
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "c.csv") as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
