"""Checkpoint files: atomic, resumable, and loadable with ``torch.load(weights_only=True)`` only.

A checkpoint is a plain mapping of tensors and Python scalars/containers — model, optimizer and
scheduler state, step, RNG states, the resolved config and the object list — so the weights-only
unpickler reads it; anything else in a file (a pickled object) is refused with a clear error. An
inference copy (``export``) keeps the weights (float16 by default) and a few fields; the shipped ones
are package data of ``eprogdr.checkpoints``, found by name.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from eprogdr.atomic_io import atomic_path
from eprogdr.errors import InputError

FORMAT = "eprogdr-checkpoint"
VERSION = 1


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (plus the format tag) atomically: a crash never leaves a partial file."""
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "version": VERSION, **payload}, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; InputError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path=path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(e))
        if found is None:
            raise InputError("not a readable torch checkpoint (corrupt pickle data)", path=path) from None
        raise InputError(
            f"refused: the file holds a pickled Python object ({found.group(1)}); checkpoints are loaded "
            "weights-only and may hold only tensors and plain data", path=path) from None
    except Exception as e:  # noqa: BLE001 - torch reports a truncated/corrupt file as any of several types
        raise InputError(f"not a readable torch checkpoint ({type(e).__name__}: {e})", path=path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not an eprogdr checkpoint (expected a mapping with format {FORMAT!r})", path=path)
    if data.get("version") != VERSION:
        raise InputError(
            f"checkpoint version {data.get('version')!r}, this library reads {VERSION}", path=path
        )
    return data


def checkpoint_path(path_or_name: str | Path, packaged: Mapping[str, str]) -> Path:
    """A checkpoint path, or the file in ``eprogdr/checkpoints/`` of a shipped name (a key of ``packaged``,
    whose value is the file name)."""
    if isinstance(path_or_name, str) and path_or_name in packaged:
        return Path(str(resources.files("eprogdr.checkpoints") / packaged[path_or_name]))
    return Path(path_or_name)


def load_weights(
    model: torch.nn.Module,
    state: Mapping[str, torch.Tensor],
    path: str | Path | None,
    mismatch: str = "weights do not fit the network of its config",
) -> None:
    """``state`` into ``model``, float16 weights (an exported checkpoint) as float32; InputError naming
    ``path`` with ``mismatch`` when the weights do not fit the network."""
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except RuntimeError as e:
        raise InputError(f"{mismatch} ({str(e).splitlines()[0]})", path=path) from None


def save_inference_copy(ckpt: Mapping[str, Any], dst: str | Path, keep: Sequence[str], *, half: bool) -> None:
    """``dst``: the weights of ``ckpt`` (float16 when ``half``) and its fields ``keep`` that it has."""
    model = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    save_checkpoint(dst, {**{k: ckpt[k] for k in keep if k in ckpt}, "model": model})
