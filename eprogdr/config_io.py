"""Configuration files: frozen dataclasses read from YAML/JSON with every bad key named, and written back.

The generic loader of every configuration in the library (the estimator's training config, the
detector's, the simulator's): :func:`read_config` reads a file, :func:`build_config` a mapping, over the
defaults of the dataclass; :func:`config_to_dict` writes one back in the form they read. Light: no torch.

- **Errors** are one-line ``InputError``\\ s naming the file and the key path (``phase2.optim.lr``): an
  unknown key, a value of the wrong type, a value the dataclass's ``__post_init__`` refuses, a malformed
  file (with its line and column), a key given twice.
- **Inheritance**: a file may start from another, ``base: demo.yaml`` (a path relative to the file that
  names it). The base is read first (itself perhaps with a base) and the file's keys are laid over it:
  mappings merge key by key, any other value replaces the base's. A missing base and a cycle of bases
  are refused with the chain of files.
- **Checks** shared by the dataclasses: :func:`check_int`, :func:`check_number` (finite, in a range)
  and :func:`check_loss_weights`.
- The optimizer settings both trainers share (:class:`OptimConfig`, :data:`Precision`) live here, so
  that inference code, which reads a checkpoint's config, never imports the training package.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from eprogdr.errors import InputError
from eprogdr.text_files import read_text

C = TypeVar("C")
BASE_KEY = "base"
MAX_BASE_DEPTH = 16
MAX_OBJECT_ID = 10**6

# ------------------------------------------------------------------------------------------ checks


def check_int(value: Any, field: str, *, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an integer in [lo, hi] (either bound optional); InputError naming ``field``."""
    ok = not isinstance(value, bool) and isinstance(value, int)
    if ok and lo is not None and value < lo:
        ok = False
    if ok and hi is not None and value > hi:
        ok = False
    if not ok:
        raise InputError(f"expected {_int_range(lo, hi)}, got {_short(value)}", field=field)
    return value


def check_number(
    value: Any,
    field: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> float:
    """``value`` as a finite number within the bounds given (``ge``: >=, ``gt``: >, ...); InputError
    naming ``field`` (NaN and infinities are refused)."""
    ok = not isinstance(value, bool) and isinstance(value, int | float)
    if ok:
        try:
            v = float(value)
        except OverflowError:
            ok = False
        else:
            ok = math.isfinite(v)
            ok = ok and (ge is None or v >= ge) and (gt is None or v > gt)
            ok = ok and (le is None or v <= le) and (lt is None or v < lt)
    if not ok:
        bounds = [f"{op} {b:g}" for op, b in ((">=", ge), (">", gt), ("<=", le), ("<", lt)) if b is not None]
        want = "a finite number" + (f" {' and '.join(bounds)}" if bounds else "")
        raise InputError(f"expected {want}, got {_short(value)}", field=field)
    return float(value)


def check_loss_weights(weights: Any) -> None:
    """Every field of the dataclass ``weights`` is a finite number >= 0, and one at least is > 0
    (all off would train nothing); InputError naming the field otherwise."""
    fields = dataclasses.fields(weights)
    for f in fields:
        check_number(getattr(weights, f.name), f.name, ge=0)
    if not any(getattr(weights, f.name) > 0 for f in fields):
        raise InputError("every loss weight is 0: the run would learn nothing", field=fields[0].name)


def check_split(value: Any, field: str = "split") -> None:
    """A split folder name (``train_pbr``): a non-empty string that is not a path."""
    if (
        not isinstance(value, str)
        or not value.strip()
        or "/" in value
        or "\\" in value
        or value in (".", "..")
    ):
        raise InputError(
            f"expected the name of a split folder (e.g. 'train_pbr'), got {value!r}", field=field
        )


def check_object_ids(value: Any, field: str = "object_ids") -> None:
    """None (every model of the dataset) or a non-empty list of distinct object ids >= 1."""
    if value is None:
        return
    if not isinstance(value, tuple) or not value:
        raise InputError(
            f"expected a non-empty list of object ids (or none: every model), got {value!r}", field=field
        )
    for o in value:
        check_int(o, field, lo=1, hi=MAX_OBJECT_ID)
    if len(set(value)) != len(value):
        raise InputError(f"expected distinct object ids, got {list(value)}", field=field)


def _int_range(lo: int | None, hi: int | None) -> str:
    if lo is not None and hi is not None:
        return f"an integer in [{lo}, {hi}]"
    if lo is not None:
        return f"an integer >= {lo}"
    if hi is not None:
        return f"an integer <= {hi}"
    return "an integer"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:40]}... ({len(text)} characters)"


# ------------------------------------------------------------------------- settings both trainers share

Precision = Literal["float32", "bfloat16"]
"""The network forward's precision in training: ``bfloat16`` autocasts it (weights, losses, optimizer and
the pose decoding stay float32); fast on CPUs with AMX or AVX512-BF16 and on recent GPUs."""


def check_precision(value: Any, field: str = "precision") -> None:
    if value not in typing.get_args(Precision):
        raise InputError(f"expected one of {list(typing.get_args(Precision))}, got {value!r}", field=field)


MAX_STEPS = 10**8
"""The most steps (and warm-up steps) a config may ask for."""
MAX_BATCH_SIZE = 4096
"""The largest global batch a training config may ask for (GDRNPP trains with 48 and 72)."""
MAX_SEED = 2**32 - 1
MAX_WORKERS = 256
MAX_THREADS = 4096


def check_training_loop(config: Any) -> None:
    """The loop settings both trainers' configs share: ``optimizer`` (a timm optimizer name),
    ``batch_size``, ``max_steps``, ``val_every``, ``checkpoint_every``, ``log_every`` and ``patience``."""
    if not isinstance(config.optimizer, str) or not config.optimizer.strip():
        raise InputError(f"expected a timm optimizer name, got {config.optimizer!r}", field="optimizer")
    check_int(config.batch_size, "batch_size", lo=1, hi=MAX_BATCH_SIZE)
    for name in ("max_steps", "val_every", "checkpoint_every", "log_every"):
        check_int(getattr(config, name), name, lo=1, hi=MAX_STEPS)
    check_int(config.patience, "patience", lo=0, hi=MAX_STEPS)


def check_val_scenes(value: Any, field: str = "val_scenes") -> None:
    """The scenes held out for validation: an integer >= 1 (training validates on scenes it does not
    train on)."""
    if isinstance(value, int) and not isinstance(value, bool) and value < 1:
        raise InputError(
            f"expected the number of scenes held out for validation (>= 1), got {value}: "
            "training validates on scenes it does not train on",
            field=field,
        )
    check_int(value, field, lo=1, hi=10**6)


@dataclass(frozen=True)
class OptimConfig:
    """The optimizer's settings and GDRNPP's flat-and-anneal schedule (``eprogdr.train.schedule``).

    The learning rate rises linearly from ``warmup_factor``·lr over ``warmup_steps``, stays flat until
    ``anneal_point``·max_steps, then follows a cosine to 0 at ``max_steps``. ``grad_clip``: the largest
    gradient norm (larger ones are scaled down to it). ``backbone_lr_scale``: the backbone's learning rate
    as a multiple of the rest's (pretrained features are often fine-tuned slower than a new head);
    ``backbone_freeze_steps``: the backbone's learning rate is 0 for this many first steps, so a new head
    first learns on the pretrained features (``eprogdr.train.run.create_scheduler``).
    """

    lr: float = 8e-4
    weight_decay: float = 0.01
    warmup_steps: int = 1000
    warmup_factor: float = 0.001
    anneal_point: float = 0.72
    grad_clip: float = 10.0
    backbone_lr_scale: float = 1.0
    backbone_freeze_steps: int = 0

    def __post_init__(self) -> None:
        check_number(self.lr, "lr", gt=0, le=10)
        check_number(self.weight_decay, "weight_decay", ge=0, le=10)
        check_int(self.warmup_steps, "warmup_steps", lo=0, hi=MAX_STEPS)
        check_number(self.warmup_factor, "warmup_factor", gt=0, le=1)
        check_number(self.anneal_point, "anneal_point", ge=0, le=1)
        check_number(self.grad_clip, "grad_clip", gt=0)
        check_number(self.backbone_lr_scale, "backbone_lr_scale", gt=0, le=10)
        check_int(self.backbone_freeze_steps, "backbone_freeze_steps", lo=0, hi=MAX_STEPS)


# ----------------------------------------------------------------------------------------- reading


def build_config(cls: type[C], data: Any, path: Path | None = None, base: C | None = None) -> C:
    """A config dataclass ``cls`` from a mapping, recursively, over ``base`` (default ``cls()``);
    InputError with the key's path (``phase2.optim.lr``) and ``path`` (the file it came from)."""
    return _update(cls() if base is None else base, data, "", path)


def read_config(cls: type[C], path: str | Path, what: str, base: C | None = None) -> C:
    """A config dataclass ``cls`` from a YAML or JSON file and its ``base:`` files (``what`` names it in
    errors), over ``base`` (default ``cls()``)."""
    path = Path(path)
    return build_config(cls, read_mapping(path, what), path, base)


def read_mapping(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The mapping of a YAML/JSON config file with its ``base:`` chain resolved (module docstring)."""
    return _resolve(Path(path), what, [])


def load_mapping_file(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """A mapping from a ``.json`` file, or a YAML one (any other suffix), without resolving ``base:``;
    an empty file is ``{}``. A malformed file is one line naming it, with the line and column."""
    path = Path(path)
    text = read_text(path, what)
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text, object_pairs_hook=_unique_json_keys)
        else:
            data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}", path=path) from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = " ".join(str(e.problem or e.context or "cannot parse").split())
        raise InputError(f"malformed YAML{where}: {problem}", path=path) from None
    except (yaml.YAMLError, RecursionError, ValueError) as e:
        raise InputError(f"malformed {what}: {' '.join(str(e).split())[:200]}", path=path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"expected a mapping of options, got {type(data).__name__}", path=path)
    return data


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last)."""

    def construct_mapping(self, node, deep=False):
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:
                continue  # an unhashable key: construct_mapping below reports it
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _unique_json_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"the key {k!r} is given twice")
        out[k] = v
    return out


def _resolve(path: Path, what: str, chain: list[Path]) -> dict[str, Any]:
    real = path.resolve()
    if real in chain:
        names = " -> ".join(str(p) for p in [*chain, real])
        raise InputError(f"the config's bases form a cycle ({names})", path=path, field=BASE_KEY)
    if len(chain) >= MAX_BASE_DEPTH:
        raise InputError(f"more than {MAX_BASE_DEPTH} nested bases", path=path, field=BASE_KEY)
    data = load_mapping_file(path, what)
    if BASE_KEY not in data:
        return data
    base = data.pop(BASE_KEY)
    if not isinstance(base, str) or not base.strip():
        raise InputError(
            f"expected the path of the config file to start from, got {_short(base)}",
            path=path,
            field=BASE_KEY,
        )
    base_path = (path.parent / base).expanduser()
    if not base_path.is_file():
        raise InputError(
            f"no such base config {base!r} (looked for {base_path}; a base is relative to the file "
            "naming it)",
            path=path,
            field=BASE_KEY,
        )
    return merge_mappings(_resolve(base_path, what, [*chain, real]), data)


def merge_mappings(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` laid over ``base``: mappings merge key by key, other values replace."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_mappings(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _update(base: Any, data: Any, where: str, path: Path | None):
    if not isinstance(data, dict):
        raise InputError(f"expected a mapping, got {type(data).__name__}", path=path, field=where or None)
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(data) - names, key=str)
    if unknown:
        raise InputError(
            f"unknown option(s) {unknown}; expected some of {sorted(names)}", path=path, field=where or None
        )
    changes = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _update(current, value, sub, path)
        else:
            changes[key] = _convert(hints[key], value, sub, path)
    try:
        return dataclasses.replace(base, **changes)
    except InputError as e:
        raise InputError(
            e.detail, path=path, field=f"{where}.{e.field}" if where and e.field else e.field or where or None
        ) from None


def _convert(hint: Any, value: Any, where: str, path: Path | None):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options[:-1]:
            try:
                return _convert(option, value, where, path)
            except InputError:
                pass
        return _convert(options[-1], value, where, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise InputError(f"expected a list, got {_short(value)}", path=path, field=where)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where, path) for v in value)
        if len(value) != len(args):
            raise InputError(f"expected a list of {len(args)}, got {_short(value)}", path=path, field=where)
        return tuple(_convert(a, v, where, path) for a, v in zip(args, value, strict=True))
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"expected true or false, got {_short(value)}", path=path, field=where)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"expected an integer, got {_short(value)}", path=path, field=where)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"expected a number, got {_short(value)}", path=path, field=where)
        try:
            return float(value)
        except OverflowError:
            raise InputError(
                f"expected a finite number, got {_short(value)}", path=path, field=where
            ) from None
    if hint is str:
        if not isinstance(value, str):
            raise InputError(f"expected a string, got {_short(value)}", path=path, field=where)
        return value
    return value


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain JSON/YAML-able mapping (tuples as lists) of a config dataclass, that :func:`build_config`
    reads back."""

    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    def walk(obj):
        return {
            f.name: (
                walk(getattr(obj, f.name))
                if dataclasses.is_dataclass(getattr(obj, f.name))
                else plain(getattr(obj, f.name))
            )
            for f in dataclasses.fields(obj)
        }

    return walk(config)


def changed_fields(a: Any, b: Any, where: str = "") -> list[str]:
    """The key paths at which two configs (dataclasses or their mappings) differ, sorted."""
    da = config_to_dict(a) if dataclasses.is_dataclass(a) else a
    db = config_to_dict(b) if dataclasses.is_dataclass(b) else b
    out: list[str] = []
    for k in sorted(set(da) | set(db), key=str):
        sub = f"{where}.{k}" if where else str(k)
        va, vb = da.get(k), db.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += changed_fields(va, vb, sub)
        elif va != vb:
            out.append(sub)
    return out
