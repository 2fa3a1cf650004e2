"""Checks of a command's output path, made before any work: never an input, never the ground truth.

Every command that writes calls :func:`check_output` first, so that a wrong ``--out`` is refused in
one line (InputError naming the argument) before minutes of work, and nothing a user owns is
replaced without ``--overwrite``:

- the output must not be one of the command's inputs (the same file, through any link);
- it must not lie inside a BOP dataset's ground truth (``models*/``, a split folder, ``camera*.json``,
  ``test_targets*.json``, ``dataset_info.md``);
- an existing output is refused unless ``overwrite``; a file is expected where a file is written
  and a folder where a folder is written; no folder above it may be a file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from eprogdr.bop.fields import bop_id
from eprogdr.errors import InputError

_GROUND_TRUTH_FILES = ("camera", "test_targets", "dataset_info")


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(path)))


def _is_split_folder(folder: Path) -> bool:
    try:
        with os.scandir(folder) as it:
            return any(e.is_dir() and bop_id(e.name) is not None for e in it)
    except OSError:
        return False


def ground_truth_part(dataset: str | Path, path: str | Path) -> Path | None:
    """The part of the BOP dataset ``dataset`` that holds ``path`` (a models or split folder, or a
    top-level ground-truth file), or None when ``path`` is outside the dataset's ground truth."""
    root = _resolved(Path(dataset))
    target = _resolved(Path(path))
    try:
        rel = target.relative_to(root)
    except ValueError:
        return None
    if not rel.parts:
        return root
    top = root / rel.parts[0]
    if len(rel.parts) == 1 and not top.is_dir():
        return top if rel.parts[0].startswith(_GROUND_TRUTH_FILES) else None
    if rel.parts[0].startswith("models") or _is_split_folder(top):
        return top
    return None


def check_output(
    out: str | Path,
    *,
    inputs: Mapping[str, str | Path | None] | None = None,
    dataset: str | Path | None = None,
    overwrite: bool = False,
    kind: Literal["file", "folder"] = "file",
    arg: str = "--out",
    existing_folder_ok: bool = False,
) -> Path:
    """Refuse (InputError naming ``arg``) an output that is an input, lies in ``dataset``'s ground
    truth, or exists without ``overwrite``; return ``out`` as a Path.

    ``inputs`` maps each input's argument name (``"--results"``) to its path. ``kind`` is what the
    command writes there. ``existing_folder_ok`` lets a folder output exist (a command that resumes
    into it checks its contents itself).
    """
    out = Path(out)
    real_out = _resolved(out)
    for name, path in (inputs or {}).items():
        if path is None:
            continue
        real_in = _resolved(Path(path))
        if real_out == real_in or (out.exists() and Path(path).exists() and os.path.samefile(out, path)):
            raise InputError(
                f"is also the input {name}; writing it would destroy the input: choose another path",
                path=out,
                field=arg,
            )
        if kind == "folder" and real_in.is_relative_to(real_out) and real_out != real_in:
            raise InputError(
                f"the input {name} ({path}) lies inside this output folder: choose another path",
                path=out,
                field=arg,
            )
    if dataset is not None:
        part = ground_truth_part(dataset, out)
        if part is not None:
            raise InputError(
                f"lies inside the dataset's ground truth ({part}); writing there would destroy it: "
                "choose a path outside the dataset's models and split folders",
                path=out,
                field=arg,
            )
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"cannot write the output ({parent} is not a folder)", path=out, field=arg)
            break
    if kind == "file":
        if out.is_dir():
            raise InputError("is a folder; expected the path of a file to write", path=out, field=arg)
        if out.exists() and not overwrite:
            raise InputError(
                "exists; pass --overwrite to replace it, or choose another path", path=out, field=arg
            )
    else:
        if out.exists() and not out.is_dir():
            raise InputError(
                "exists and is not a folder; expected a folder to write into", path=out, field=arg
            )
        if out.is_dir() and not existing_folder_ok and not overwrite and any(out.iterdir()):
            raise InputError(
                "is a folder that is not empty; pass --overwrite to replace its outputs, or choose another "
                "path",
                path=out,
                field=arg,
            )
    return out
