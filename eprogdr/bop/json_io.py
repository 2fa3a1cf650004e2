"""BOP-style JSON: reading with integer keys, and deterministic, atomic, compact writing.

The writer reproduces the layout of the toolkit's ``inout.save_json`` (one top-level entry per
line, inner values on one line with sorted keys) so that files diff well and look like the
official datasets. Floats are written with Python's shortest round-trip repr, so a value read
back is bit-identical to the value written; the same input gives a byte-identical file.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.atomic_io import atomic_write_text
from eprogdr.errors import InputError
from eprogdr.text_files import read_text

MAX_JSON_INT = 2**63 - 1
"""Largest magnitude of an integer in a JSON file read here (int64): a larger one is refused by name,
where numpy and torch would raise OverflowError later."""

_ASCII_INT = re.compile(r"-?[0-9]+")
# Only numbers with 20+ digits or a 3-digit exponent can overflow: without one, the C parser reads them.
_LONG_NUMBER = re.compile(r"[0-9]{20}|[eE][+-]?[0-9]{3}")


def parse_int_key(text: str) -> int | None:
    """``text`` as an id when it is a decimal integer of ASCII digits (``"000048"``, ``"-4"``), else None.

    ``str.isdigit`` accepts ``"²"`` or ``"①"``, which ``int()`` refuses; ``"--0"`` is no integer either.
    The rule of bop_toolkit's ``keys_to_int`` and of BOP folder names, in one place.
    """
    if not _ASCII_INT.fullmatch(text) or len(text.lstrip("-")) > 19:
        return None
    value = int(text)
    return value if abs(value) <= MAX_JSON_INT else None


class _Problem:
    """A value the parser refused, left in the parsed tree so that its place can be named."""

    __slots__ = ()


def _json_path(tree: Any, target: Any) -> str:
    """The place of ``target`` (by identity) in the parsed tree, e.g. ``images.a.png.K[0][2]``."""
    stack: list[tuple[Any, str]] = [(tree, "")]
    while stack:
        node, where = stack.pop()
        if node is target:
            return where or "(top level)"
        if isinstance(node, dict):
            stack.extend((v, f"{where}.{k}" if where else str(k)) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(node))
    return "(unknown place)"


def read_json(path: str | Path, keys_to_int: bool = True) -> Any:
    """Read a JSON file; with ``keys_to_int`` every dict key that is an ASCII decimal integer
    (:func:`parse_int_key`) becomes an ``int``.

    Raises InputError naming the file when it is missing, unreadable or not valid JSON, and naming the
    place in the file (``at 2[1].cam_R_m2c[8]``) of a value no reader could use: NaN or Infinity, a
    number beyond a double (``1e400``), an integer beyond int64 (``MAX_JSON_INT``), or a key given twice
    in one object (also ``"1"`` and ``"01"`` when both become the int 1). Nesting too deep for Python's
    parser is refused by name, not with a RecursionError.
    """
    path = Path(path)
    text = read_text(path)
    problems: list[tuple[Any, str]] = []  # (the _Problem or the dict holding a duplicate key, detail)

    def number(message: str) -> _Problem:
        p = _Problem()
        problems.append((p, message))
        return p

    def parse_int(literal: str) -> Any:
        digits = len(literal.lstrip("-"))
        if digits > 19 or abs(int(literal)) > MAX_JSON_INT:
            shown = literal if digits <= 24 else f"{literal[:12]}...{literal[-4:]}"
            return number(f"integer {shown} ({digits} digits) is out of range (|n| <= 2^63 - 1)")
        return int(literal)

    def parse_float(literal: str) -> Any:
        value = float(literal)
        if not math.isfinite(value):
            shown = literal if len(literal) <= 24 else f"{literal[:12]}...{literal[-4:]}"
            return number(f"number {shown} is beyond the range of a double")
        return value

    def parse_constant(name: str) -> Any:
        # NaN / Infinity are not JSON; BOP files never contain them and a NaN pose is garbage.
        return number(f"non-finite number {name!r} in JSON (expected finite numbers)")

    def pairs(items: list[tuple[str, Any]]) -> dict[Any, Any]:
        out: dict[Any, Any] = {}
        spelled: dict[Any, str] = {}
        for k, v in items:
            key = k
            if keys_to_int:
                as_int = parse_int_key(k)
                key = k if as_int is None else as_int
            if key in out:
                same = f"key {k!r}" if spelled[key] == k else f"keys {spelled[key]!r} and {k!r} (both {key})"
                problems.append((out, f"duplicate {same}: a key is given once per object"))
            else:
                out[key] = v
                spelled[key] = k
        return out

    hooks: dict[str, Any] = {}
    if _LONG_NUMBER.search(text):
        hooks = {"parse_int": parse_int, "parse_float": parse_float}
    try:
        data = json.loads(text, object_pairs_hook=pairs, parse_constant=parse_constant, **hooks)
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}", path=path) from None
    except RecursionError:
        raise InputError(
            f"JSON nested too deeply (more than about {sys.getrecursionlimit()} levels of [ or {{)", path=path
        ) from None
    except ValueError as e:
        raise InputError(str(e), path=path) from None
    if problems:
        node, detail = problems[0]
        raise InputError(f"{detail}, at {_json_path(data, node)}", path=path)
    return data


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
