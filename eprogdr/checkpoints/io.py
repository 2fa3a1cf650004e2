"""Checkpoint files: atomic, checksummed, and loadable with ``torch.load(weights_only=True)`` only.

A checkpoint is a plain mapping of tensors and Python scalars/containers — model, optimizer and
scheduler state, step, RNG states, the resolved config and the object list — so the weights-only
unpickler reads it; anything else in a file (a pickled object, a reference to a function) is refused
with a clear error and never run. An inference copy (:func:`export_checkpoint`) keeps the weights (float16
by default) and the fields its kind needs (``eprogdr.checkpoints.contents``).

- **Writes** are atomic (``eprogdr.atomic_io``): the file is serialised in memory, then written to a
  temporary file next to the target and renamed, so a full disk or a signal never leaves a partial file
  under the final name, and the previous ``last.pt`` stays intact. A failed write is an ``OSError``
  naming the final file (torch reports a failed ``torch.save`` to a file as a ``RuntimeError``).
- **Checksum**: every saved checkpoint holds ``checksum``, SHA-256 over the bytes of all its tensors (with
  their key paths, dtypes and shapes, in sorted key order); :func:`load_checkpoint` refuses a file whose
  tensors no longer match it (flipped bytes). Files written before checksums existed load unchecked.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.checkpoints import DETECTOR, ESTIMATOR, KINDS
from eprogdr.errors import InputError

FORMAT = "eprogdr-checkpoint"
VERSION = 1
CHECKSUM_KEY = "checksum"
CHECKSUM_ALGORITHM = "sha256-tensors-v1"

EXPORT_FIELDS: dict[str, tuple[str, ...]] = {
    ESTIMATOR: (
        "config",
        "phase",
        "obj_ids",
        "n_train_points",
        "step",
        "best",
        "train_images_per_s",
        "train_seconds",
        "calibration",
    ),
    DETECTOR: ("config", "obj_ids", "step", "best", "train_seconds", "train_images_per_s"),
}
"""The fields an inference copy keeps, per kind (besides ``kind`` and the weights)."""


# ----------------------------------------------------------------------------------------- checksum


def tensors_checksum(payload: Mapping[str, Any]) -> str:
    """SHA-256 (hex) over every tensor of ``payload`` but its ``checksum``: key path, dtype, shape and
    bytes of each, the mappings' keys in sorted order."""
    h = hashlib.sha256()

    def walk(obj: Any, where: str) -> None:
        if isinstance(obj, torch.Tensor):
            t = obj.detach()
            if t.layout != torch.strided:
                t = t.to_dense()
            t = t.cpu().contiguous().reshape(-1)
            h.update(f"{where}|{t.dtype}|{tuple(obj.shape)}|".encode())
            if t.numel():
                h.update(t.view(torch.uint8).numpy().data)
        elif isinstance(obj, Mapping):
            for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
                walk(obj[k], f"{where}/{k}")
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                walk(v, f"{where}/{i}")

    walk({k: v for k, v in payload.items() if k != CHECKSUM_KEY}, "")
    return h.hexdigest()


# ------------------------------------------------------------------------------------------ writing


def save_checkpoint(path: str | Path, payload: Mapping[str, Any]) -> None:
    """Write ``payload`` (plus the format tag and the checksum) atomically: a crash, a signal or a full
    disk never leaves a partial file, and an existing file is replaced only by a complete one. OSError
    naming ``path`` when it cannot be written."""
    data = {"format": FORMAT, "version": VERSION, **{k: v for k, v in payload.items() if k != CHECKSUM_KEY}}
    data[CHECKSUM_KEY] = {"algorithm": CHECKSUM_ALGORITHM, "value": tensors_checksum(data)}
    buf = io.BytesIO()
    torch.save(data, buf)
    atomic_write_bytes(path, buf.getbuffer())


# ------------------------------------------------------------------------------------------ reading


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; InputError naming the file otherwise (not a
    checkpoint, pickled code refused, or weights that fail their checksum)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            "checkpoint not found" if not path.is_dir() else "is a folder, not a checkpoint file", path=path
        )
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise _refusal(str(e), path) from None
    except Exception as e:  # noqa: BLE001 - torch reports a truncated/corrupt file as any of several types
        first = " ".join(str(e).split())[:200]
        raise InputError(
            f"not a readable torch checkpoint ({type(e).__name__}: {first})", path=path
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not an eprogdr checkpoint (expected a mapping with format {FORMAT!r})", path=path)
    if data.get("version") != VERSION:
        raise InputError(
            f"checkpoint version {data.get('version')!r}, this library reads {VERSION}", path=path
        )
    verify_checksum(data, path)
    return data


def _refusal(message: str, path: Path) -> InputError:
    """The InputError of a file the weights-only unpickler refused (``message``: torch's)."""
    found = re.search(r"GLOBAL ([\w.]+)", message)
    if found is not None:
        return InputError(
            f"refused: the file holds a pickled Python object ({found.group(1)}): it holds code objects, "
            "which a weights-only load never runs; checkpoints may hold only tensors and plain data",
            path=path,
        )
    if ("Weights only load failed" in message or "WeightsUnpickler" in message) and _looks_pickled(path):
        detail = re.search(
            r"WeightsUnpickler error:\s*(.+?)(?:\n\n|Check the documentation|$)", message, re.S
        )
        why = " ".join(detail.group(1).split())[:120] if detail else "instructions outside plain data"
        return InputError(
            f"refused: holds code objects or pickle instructions a weights-only load never runs ({why}); "
            "checkpoints may hold only tensors and plain data",
            path=path,
        )
    return InputError("not a readable torch checkpoint (corrupt pickle data)", path=path)


def _looks_pickled(path: Path) -> bool:
    """The file starts as a torch zip archive or a pickle (protocol 2+) would: not random bytes."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    return head == b"PK" or head[:1] == b"\x80"


def verify_checksum(data: Mapping[str, Any], path: str | Path | None) -> None:
    """Refuse ``data`` whose tensors do not match its stored checksum (none stored: not checked)."""
    stored = data.get(CHECKSUM_KEY)
    if stored is None:
        return
    if (
        not isinstance(stored, Mapping)
        or stored.get("algorithm") != CHECKSUM_ALGORITHM
        or not isinstance(stored.get("value"), str)
    ):
        raise InputError(
            f"expected {{algorithm: {CHECKSUM_ALGORITHM!r}, value: <hex>}}, got {str(stored)[:80]}",
            path=path,
            field=CHECKSUM_KEY,
        )
    if tensors_checksum(data) != stored["value"]:
        raise InputError(
            "refused: the weights do not match the checkpoint's checksum (the file is corrupt, e.g. flipped "
            "bytes on disk or in a copy); use an intact copy",
            path=path,
            field=CHECKSUM_KEY,
        )


def check_state_dict(state: Any, path: str | Path | None, field: str = "model") -> dict[str, torch.Tensor]:
    """``state`` as a non-empty mapping of parameter names to tensors; InputError naming ``field``."""
    if not isinstance(state, Mapping) or not state:
        raise InputError(
            f"expected a state dict (a mapping of parameter names to tensors), got {type(state).__name__}",
            path=path,
            field=field,
        )
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise InputError(
                f"expected a mapping of parameter names to tensors; {k!r} holds a {type(v).__name__}",
                path=path,
                field=field,
            )
    return dict(state)


def load_weights(
    model: torch.nn.Module,
    state: Mapping[str, torch.Tensor],
    path: str | Path | None,
    mismatch: str = "weights do not fit the network of its config",
) -> None:
    """``state`` into ``model``, float16 weights (an exported checkpoint) as float32; InputError naming
    ``path`` with ``mismatch`` when the weights do not fit the network."""
    state = check_state_dict(state, path)
    own = model.state_dict()
    try:
        model.load_state_dict(
            {
                k: v.to(own[k].dtype)
                if k in own and v.is_floating_point() and own[k].is_floating_point()
                else v
                for k, v in state.items()
            }
        )
    except RuntimeError as e:
        raise InputError(f"{mismatch} ({str(e).splitlines()[0]})", path=path) from None
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise InputError(f"the weights hold NaN or infinite values ({k})", path=path, field="model")


# ------------------------------------------------------------------------------------------ export


def checkpoint_kind(ckpt: Mapping[str, Any], path: str | Path | None) -> str:
    """The ``kind`` of a checkpoint (estimator checkpoints written before kinds existed have none)."""
    kind = ckpt.get("kind", ESTIMATOR)
    if kind is None:
        kind = ESTIMATOR
    if kind not in KINDS:
        raise InputError(
            f"unknown checkpoint kind {kind!r}; expected one of {list(KINDS)}", path=path, field="kind"
        )
    return kind


def save_inference_copy(ckpt: Mapping[str, Any], dst: str | Path, keep: Sequence[str], *, half: bool) -> None:
    """``dst``: the weights of ``ckpt`` (float16 when ``half``) and its fields ``keep`` that it has."""
    state = check_state_dict(ckpt.get("model"), None)
    model = {k: (v.half() if half and v.is_floating_point() else v) for k, v in state.items()}
    save_checkpoint(dst, {**{k: ckpt[k] for k in keep if k in ckpt}, "model": model})


def export_checkpoint(src: str | Path, dst: str | Path, *, half: bool = True, kind: str | None = None) -> str:
    """A weights-only inference copy of the checkpoint ``src`` (no optimizer; float16 by default) that keeps
    its ``kind`` and the fields that kind needs; ``kind``: refuse a checkpoint of another kind. Returns the
    kind."""
    ckpt = load_checkpoint(src)
    found = checkpoint_kind(ckpt, src)
    if kind is not None and found != kind:
        raise InputError(
            f"not {'an' if kind == ESTIMATOR else 'a'} {kind} checkpoint (kind {found!r})", path=src
        )
    check_state_dict(ckpt.get("model"), src)
    save_inference_copy({**ckpt, "kind": found}, dst, ("kind", *EXPORT_FIELDS[found]), half=half)
    return found
