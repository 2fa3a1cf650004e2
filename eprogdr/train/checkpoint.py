"""Checkpoint I/O moved to ``eprogdr.checkpoints.io`` (inference code does not import the training
package); these names stay importable from here for older callers."""

from __future__ import annotations

from eprogdr.checkpoints.io import (
    FORMAT,
    VERSION,
    export_checkpoint,
    load_checkpoint,
    load_weights,
    save_checkpoint,
    save_inference_copy,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "export_checkpoint",
    "load_checkpoint",
    "load_weights",
    "save_checkpoint",
    "save_inference_copy",
]
