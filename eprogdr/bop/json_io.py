"""BOP-style JSON: reading with integer keys, and deterministic, atomic, compact writing.

The writer reproduces the layout of the toolkit's ``inout.save_json`` (one top-level entry per
line, inner values on one line with sorted keys) so that files diff well and look like the
official datasets. Floats are written with Python's shortest round-trip repr, so a value read
back is bit-identical to the value written; the same input gives a byte-identical file.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.atomic_io import atomic_write_text
from eprogdr.errors import InputError
from eprogdr.text_files import read_text


def _int_keys(obj: dict[str, Any]) -> dict[Any, Any]:
    # Same rule as bop_toolkit's ``read_json(keys_to_int=True)``: keys that look like ints become ints.
    out: dict[Any, Any] = {}
    for k, v in obj.items():
        s = k[1:] if k.startswith("-") else k
        out[int(k) if s.isdigit() else k] = v
    return out


def read_json(path: str | Path, keys_to_int: bool = True) -> Any:
    """Read a JSON file; with ``keys_to_int`` every dict key made of digits becomes an ``int``.

    Raises InputError naming the file when it is missing, unreadable or not valid JSON.
    """
    path = Path(path)
    text = read_text(path)
    try:
        return json.loads(
            text,
            object_hook=_int_keys if keys_to_int else None,
            parse_constant=_reject_constant,
        )
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}", path=path) from None
    except ValueError as e:
        raise InputError(str(e), path=path) from None


def _reject_constant(name: str) -> float:
    # NaN / Infinity are not JSON; BOP files never contain them and a NaN pose is garbage.
    raise ValueError(f"non-finite number {name!r} in JSON (expected finite numbers)")


def to_jsonable(obj: Any) -> Any:
    """Convert numpy arrays and scalars (recursively) to plain Python lists, ints and floats."""
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return 0.0 if v == 0.0 else v  # no "-0.0" in files: it reads the same and diffs badly
    if isinstance(obj, Mapping):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    return obj


def _key_order(keys: Sequence[Any]) -> list[Any]:
    if all(isinstance(k, (int, np.integer)) for k in keys):
        return sorted(keys, key=int)
    return sorted(keys, key=str)


def dumps_bop_json(content: Any, sort_top_level: bool = True) -> str:
    """Serialise ``content`` in BOP's compact layout (see module docstring)."""
    content = to_jsonable(content)

    def one(v: Any) -> str:
        return json.dumps(v, sort_keys=True, allow_nan=False)

    if isinstance(content, dict):
        keys = _key_order(list(content)) if sort_top_level else list(content)
        lines = [f"  {json.dumps(str(k))}: {one(content[k])}" for k in keys]
        return "{\n" + ",\n".join(lines) + ("\n" if lines else "") + "}"
    if isinstance(content, list):
        lines = [f"  {one(v)}" for v in content]
        return "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]"
    return one(content)


def write_bop_json(path: str | Path, content: Any, sort_top_level: bool = True) -> None:
    """Atomically write ``content`` as BOP-style JSON. Non-finite floats raise InputError."""
    path = Path(path)
    try:
        text = dumps_bop_json(content, sort_top_level=sort_top_level)
    except ValueError as e:
        raise InputError(f"cannot write non-finite numbers to JSON ({e})", path=path) from None
    atomic_write_text(path, text)
