"""SHA-256 of files and of a run's inputs: the one place that hashes what a resumable run depends on."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in blocks."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def fingerprint(paths: Iterable[Path | None], settings: Mapping[str, Any]) -> str:
    """16 hex digits over the named files (name and bytes, in the given order; None counts as a gap)
    and the settings (JSON, keys sorted): equal exactly when every input and option is."""
    h = hashlib.sha256()
    for p in paths:
        if p is None:
            h.update(b"-\0")
            continue
        h.update(Path(p).name.encode() + b"\0" + sha256_file(p).encode())
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]
