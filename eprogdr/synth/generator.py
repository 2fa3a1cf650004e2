"""Generate a complete synthetic BOP dataset (``synthetic.md``), resumably and deterministically.

Layout written under ``out``::

    camera.json  dataset_info.md  [test_targets_bop19.json]
    models/  models_eval/          (the same meshes, PLY in mm, with models_info.json)
    <split>/{scene_id:06d}/        scene_camera.json scene_gt.json scene_gt_info.json
                                   rgb/ depth/ mask/ mask_visib/  .synth_scene.json

Resuming: each scene is written into ``<split>/.{scene_id:06d}.partial`` and renamed into place
only when complete, with a hidden marker holding the configuration fingerprint. A re-run skips
complete scenes of the same fingerprint, deletes half-written ``.partial`` folders, and refuses
(InputError) a scene folder made with another configuration or not by this generator.

One writer at a time: a run holds the dataset folder (``eprogdr.locks.FolderLock``,
``<out>/.eprogdr.lock``) from reading what is on disk to its last file, so a second run into the
same dataset (the same split or another) is refused at once with a message naming the holder.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from eprogdr.atomic_io import atomic_write_text
from eprogdr.bop import writer
from eprogdr.bop.dataset import read_test_targets
from eprogdr.bop.fields import bop_id
from eprogdr.bop.json_io import read_json, write_bop_json
from eprogdr.bop.models import (
    MODELS_INFO,
    models_info_entry,
    read_models,
    read_models_info,
    resample_for_evaluation,
    write_models,
)
from eprogdr.bop.records import GTInstance, ObjectModel, TestTarget
from eprogdr.bop.scene_files import read_scene_gt
from eprogdr.errors import InputError
from eprogdr.locks import FolderLock
from eprogdr.processes import die_with_parent
from eprogdr.synth.cameras import intrinsics
from eprogdr.synth.config import SynthConfig
from eprogdr.synth.object_set import build_catalog, load_object_set, models_digest
from eprogdr.synth.objects import DEMO_OBJECT_NAMES
from eprogdr.synth.scene import SceneContext, write_scene
from eprogdr.text_files import read_text

SCENE_MARKER = ".synth_scene.json"
TEST_TARGETS = "test_targets_bop19.json"


@dataclass(frozen=True)
class GenerationStats:
    """What one run did: scenes rendered and skipped, images written, seconds in total and in rendering."""

    scenes_written: int
    scenes_skipped: int
    images_written: int
    seconds: float
    render_seconds: float


def _scene_name(scene_id: int) -> str:
    return f"{scene_id:06d}"


def _check_existing(folder: Path, fingerprint: str, scene_id: int, overwrite: bool = False) -> bool:
    """True when ``folder`` is a complete scene of this fingerprint (keep it); False when it is one of
    another configuration and ``overwrite`` is set (render it again); InputError otherwise."""
    marker = folder / SCENE_MARKER
    if not marker.is_file():
        raise InputError(
            f"scene folder exists but was not completed by the synthetic generator (no {SCENE_MARKER}); "
            "it is kept as it is: remove it, choose another output folder, or fewer --scenes",
            path=folder,
        )
    data = read_json(marker, keys_to_int=False)
    if (
        not isinstance(data, dict)
        or data.get("fingerprint") != fingerprint
        or data.get("scene_id") != scene_id
    ):
        if overwrite:
            return False
        got = data.get("fingerprint") if isinstance(data, dict) else None
        raise InputError(
            f"scene was generated with a different configuration (fingerprint {got}, "
            f"this run {fingerprint}); use the same settings to resume, another output folder, "
            "or --overwrite to render it again",
            path=marker,
            field="fingerprint",
        )
    return True


def _marker_text(fingerprint: str, scene_id: int) -> str:
    return json.dumps({"fingerprint": fingerprint, "scene_id": scene_id}, sort_keys=True) + "\n"


def _generate_one(
    ctx: SceneContext,
    split_dir: Path,
    scene_id: int,
    fingerprint: str,
    on_image: Callable[[float], None] | None,
) -> None:
    final = split_dir / _scene_name(scene_id)
    tmp = split_dir / f".{_scene_name(scene_id)}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        write_scene(ctx, scene_id, tmp, on_image)
        atomic_write_text(tmp / SCENE_MARKER, _marker_text(fingerprint, scene_id))
    except OSError:
        # A full disk or a lost folder: leave no half-written scene behind (an interrupt keeps it for
        # the next run to replace, as it does not free the space either way).
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():  # a scene of another configuration, replaced with --overwrite
        old = split_dir / f".{_scene_name(scene_id)}.old"
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old)
    else:
        os.replace(tmp, final)


# Each worker process receives the shared context once (pickled), not once per scene.
_WORKER: dict[str, SceneContext] = {}


def _worker_init(ctx: SceneContext, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        die_with_parent(parent_pid)
    _WORKER["ctx"] = ctx


def _worker_scene(split_dir: Path, scene_id: int, fingerprint: str) -> tuple[int, float]:
    ctx = _WORKER["ctx"]
    seconds = [0.0]
    _generate_one(ctx, split_dir, scene_id, fingerprint, lambda s: seconds.__setitem__(0, seconds[0] + s))
    return scene_id, seconds[0]


_DATASET_INFO_TITLE = "# Synthetic BOP dataset (eprogdr synth)\n"
_MODEL_ATOL_M = 1e-6  # 1 micrometre: a model read back from its PLY (float32 mm) is the same model


def _camera_info(config: SynthConfig) -> dict[str, float]:
    K = intrinsics(config.width, config.height, config.hfov_deg)
    return {
        "cx": (config.width - 1) / 2.0,
        "cy": (config.height - 1) / 2.0,
        "depth_scale": config.depth_scale,
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "height": config.height,
        "width": config.width,
    }


def _same_model(a: ObjectModel, b: ObjectModel) -> bool:
    va, vb = np.asarray(a.mesh.vertices), np.asarray(b.mesh.vertices)
    fa, fb = np.asarray(a.mesh.faces), np.asarray(b.mesh.faces)
    if va.shape != vb.shape or fa.shape != fb.shape or not np.array_equal(fa, fb):
        return False
    if not np.allclose(va, vb, rtol=0.0, atol=_MODEL_ATOL_M):
        return False
    ea, eb = models_info_entry(a), models_info_entry(b)
    if ea.keys() != eb.keys():
        return False
    for k in ea:
        if k == "symmetries_continuous":
            x = np.array([np.r_[c["axis"], c["offset"]] for c in ea[k]])
            y = np.array([np.r_[c["axis"], c["offset"]] for c in eb[k]])
        else:
            x, y = np.asarray(ea[k], dtype=float), np.asarray(eb[k], dtype=float)
        if x.shape != y.shape or not np.allclose(x, y, rtol=1e-6, atol=1e-3):
            return False
    return True


def _models_conflict(models_dir: Path, models: list[ObjectModel]) -> str | None:
    """None when ``models_dir`` is absent or already holds every model of this run unchanged; else why not."""
    if not models_dir.exists():
        return None
    if not (models_dir / MODELS_INFO).is_file():
        # write_models writes models_info.json last: without it, a folder of nothing but model files
        # is an earlier run's that stopped (a full disk), to be written again.
        names = [p.name for p in models_dir.iterdir()]
        if all(re.fullmatch(r"obj_\d{6}\.(ply|png)|\..*\.tmp.*", n) for n in names):
            return None
        return f"it exists but has no {MODELS_INFO}"
    ids = [m.obj_id for m in models]
    try:
        on_disk_ids = sorted(read_models_info(models_dir / MODELS_INFO))
    except InputError as e:
        return f"it cannot be read ({e.detail})"
    missing = [i for i in ids if i not in on_disk_ids]
    if missing:
        return f"it holds obj_ids {on_disk_ids}, this run's models are {ids}"
    try:
        on_disk = read_models(models_dir, ids)
    except InputError as e:
        return f"it cannot be read ({e})"
    changed = [m.obj_id for m in models if not _same_model(on_disk[m.obj_id], m)]
    if changed:
        return f"obj_id(s) {changed} there differ from this run's models"
    return None


def _dataset_info_section(config: SynthConfig, models, fingerprint: str) -> str:
    source = (
        f"models from {config.models_path}"
        if config.models_path is not None
        else "demo objects "
        + ", ".join(f"{m.obj_id} ({DEMO_OBJECT_NAMES.get(m.obj_id, '?')})" for m in models)
    )
    settings = json.dumps(
        {k: v for k, v in config.to_dict().items() if k not in ("workers", "n_scenes")}, sort_keys=True
    )
    return (
        f"- split `{config.split}`, {config.images_in_scene} images per scene, "
        f"{config.width}x{config.height} px, seed {config.seed}\n"
        f"- {source}\n"
        f"- configuration fingerprint `{fingerprint}` (every setting but n_scenes and workers)\n\n"
        f"Settings: `{settings}`\n"
    )


@dataclass(frozen=True)
class _DatasetFilesPlan:
    write_models: bool
    write_eval_models: bool
    write_camera: bool
    dataset_info: str | None  # the new text of dataset_info.md, None to leave it as it is


def _plan_dataset_files(
    out: Path, config: SynthConfig, models, fingerprint: str, overwrite: bool
) -> _DatasetFilesPlan:
    """What of the dataset-level files this run writes; InputError (before anything is written) when
    it would replace another dataset's models or camera without ``overwrite``."""
    conflict = _models_conflict(out / "models", models)
    if conflict is not None and not overwrite:
        raise InputError(
            f"the dataset already has other models ({conflict}); writing this run's models would leave "
            "its scenes unreadable. Use the same models (--models <this folder>) to add a split, another "
            "output folder, or --overwrite to replace them",
            path=out / "models",
        )
    replace_models = conflict is not None
    camera = _camera_info(config)
    cam_path = out / "camera.json"
    write_camera = True
    if cam_path.exists():
        try:
            old = read_json(cam_path, keys_to_int=False)
        except InputError:
            old = None
        same = (
            isinstance(old, dict)
            and old.keys() == camera.keys()
            and all(
                isinstance(old[k], (int, float)) and np.isclose(float(old[k]), float(v), rtol=1e-9, atol=1e-9)
                for k, v in camera.items()
            )
        )
        if same:
            write_camera = False
        elif not overwrite:
            raise InputError(
                f"the dataset's camera differs from this run's ({config.width}x{config.height} px, "
                f"fx {camera['fx']:.6g}, depth_scale {config.depth_scale}); use the same camera settings, "
                "another output folder, or --overwrite to replace it",
                path=cam_path,
            )
    section = _dataset_info_section(config, models, fingerprint)
    info_path = out / "dataset_info.md"
    if not info_path.exists():
        info: str | None = _DATASET_INFO_TITLE + "\n" + section
    else:
        old_text = read_text(info_path)
        info = None if section in old_text else old_text.rstrip("\n") + "\n\n" + section
    return _DatasetFilesPlan(
        write_models=replace_models or not (out / "models" / MODELS_INFO).exists(),
        write_eval_models=replace_models or not (out / "models_eval" / MODELS_INFO).exists(),
        write_camera=write_camera,
        dataset_info=info,
    )


def _write_dataset_files(out: Path, models, plan: _DatasetFilesPlan, config: SynthConfig) -> None:
    if plan.write_models:
        write_models(out / "models", models)
    if plan.write_eval_models:
        write_models(out / "models_eval", [resample_for_evaluation(m) for m in models])
    if plan.write_camera:
        write_bop_json(out / "camera.json", _camera_info(config))
    if plan.dataset_info is not None:
        atomic_write_text(out / "dataset_info.md", plan.dataset_info)


def _scene_dirs(split_dir: Path) -> list[int]:
    """Ids of the scene folders of a split on disk (six-digit names, as BOP), sorted."""
    if not split_dir.is_dir():
        return []
    with os.scandir(split_dir) as it:
        return sorted(int(e.name) for e in it if e.is_dir() and bop_id(e.name) is not None)


def _write_test_targets(out: Path, split_dir: Path) -> None:
    """The targets of every scene of the split on disk: computed for the generator's scenes, kept from
    the existing targets file for the others (a real BOP split's own selection), computed from their
    ground truth when the file lists none of them."""
    path = out / TEST_TARGETS
    existing = read_test_targets(path) if path.is_file() else []
    kept_by_scene: dict[int, list[TestTarget]] = {}
    for t in existing:
        kept_by_scene.setdefault(t.scene_id, []).append(t)
    by_image: dict[tuple[int, int], list[GTInstance]] = {}
    targets: list[TestTarget] = []
    for scene_id in _scene_dirs(split_dir):
        folder = split_dir / _scene_name(scene_id)
        if not (folder / SCENE_MARKER).is_file() and scene_id in kept_by_scene:
            targets += kept_by_scene[scene_id]
            continue
        gts = read_scene_gt(folder / "scene_gt.json", info_path=folder / "scene_gt_info.json")
        for im_id, gt in gts.items():
            by_image[(scene_id, im_id)] = gt
    writer.write_test_targets(path, targets + writer.compute_test_targets(by_image))


def generate_dataset(
    out: Path, config: SynthConfig, *, show_progress: bool = True, overwrite: bool = False
) -> Path:
    """Write (or complete) the dataset of ``config`` under ``out``; return ``out``.

    Scenes 0 .. n_scenes-1 that are already complete with the same configuration are kept as
    they are; the rest are generated (in ``config.workers`` processes when > 1). The same
    configuration always gives byte-identical files. See :func:`generate_dataset_stats` for timings.

    Into an existing dataset (another split, or a real BOP dataset): what is there is kept. Its
    models must be this run's (then the split is added), else InputError unless ``overwrite``; the
    same for ``camera.json``. Scene folders not made by the generator are never touched, and
    ``test_targets_bop19.json`` covers every scene of the split on disk. ``overwrite`` also renders
    again the generator's scenes made with another configuration.
    """
    generate_dataset_stats(out, config, show_progress=show_progress, overwrite=overwrite)
    return Path(out)


#: Bytes per pixel of one image on disk, a low estimate (compressed rgb + depth + two masks per
#: object: ~1.5 measured on the demo scenes; a refusal must never stop a run that fits).
_BYTES_PER_PIXEL_LOW = 0.5
_MAX_SCENE_ID = 999_999  # BOP scene folders are named with six digits


def _size(n: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n / 2**10:.1f} KiB"


def _check_size(out: Path, config: SynthConfig, n_new: int) -> None:
    """Refuse, before anything is written, a request the disk cannot hold (the estimate in the message)."""
    need = n_new * config.images_in_scene * config.width * config.height * _BYTES_PER_PIXEL_LOW
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if need > free:
        raise InputError(
            f"{n_new} scene(s) x {config.images_in_scene} images at {config.width}x{config.height} px "
            f"need at least {_size(need)}; {probe} has {_size(free)} free",
            field="n_scenes (--scenes)",
        )
    if config.n_scenes - 1 > _MAX_SCENE_ID:
        raise InputError(
            f"expected at most {_MAX_SCENE_ID + 1} scenes (BOP names scene folders with six digits), "
            f"got {config.n_scenes}",
            field="n_scenes (--scenes)",
        )


def generate_dataset_stats(
    out: Path,
    config: SynthConfig,
    *,
    show_progress: bool = True,
    overwrite: bool = False,
    command: str | None = None,
) -> GenerationStats:
    """:func:`generate_dataset`, returning what was done and how long it took.

    The dataset folder is held (``eprogdr.locks.FolderLock``) for the whole run: a second writer of
    the same dataset, in another process, is refused at once with an InputError naming this one
    (``command`` is what it is called there; default: this process's command line).
    """
    t_start = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("the output path exists and is not a folder", path=out)
    split_dir = out / config.split
    on_disk = set(_scene_dirs(split_dir))
    # (not set(range(n_scenes)): a hostile --scenes 100000000 would build a set of 10^8 ints first)
    _check_size(out, config, config.n_scenes - sum(0 <= s < config.n_scenes for s in on_disk))
    models = load_object_set(config)
    # One writer at a time: the dataset folder is held from the plan (what is on disk) to the last
    # file, so two runs (the same split, or two splits updating dataset_info.md) never interleave.
    lock = FolderLock(out, command=command, field=None).acquire()
    done = False
    try:
        stats = _generate_locked(out, config, models, t_start, show_progress, overwrite)
        done = True
        return stats
    finally:
        lock.release()
        if lock.created and not done:
            with contextlib.suppress(OSError):
                out.rmdir()  # refused before anything was written: leave no empty folder behind


def _generate_locked(
    out: Path,
    config: SynthConfig,
    models: list[ObjectModel],
    t_start: float,
    show_progress: bool,
    overwrite: bool,
) -> GenerationStats:
    """:func:`generate_dataset_stats` once the dataset folder is held."""
    split_dir = out / config.split
    on_disk = set(_scene_dirs(split_dir))
    fingerprint = config.fingerprint(models_digest(models))
    plan = _plan_dataset_files(out, config, models, fingerprint, overwrite)

    todo: list[int] = []
    skipped = 0
    for scene_id in range(config.n_scenes):
        folder = split_dir / _scene_name(scene_id)
        if scene_id in on_disk and _check_existing(folder, fingerprint, scene_id, overwrite):
            skipped += 1
        else:
            todo.append(scene_id)
    split_dir.mkdir(parents=True, exist_ok=True)
    _write_dataset_files(out, models, plan, config)

    per_scene = config.images_in_scene
    render_seconds = 0.0
    with Progress(
        TextColumn("[bold]synth[/] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("images"),
        TimeRemainingColumn(),
        disable=not show_progress,
    ) as progress:
        task = progress.add_task(f"{config.split} → {out}", total=config.n_scenes * per_scene)
        progress.advance(task, skipped * per_scene)
        ctx = None
        if todo:
            ctx = SceneContext.build(config, models, build_catalog(models, demo=config.models_path is None))
        if ctx is not None and config.workers > 1:
            # spawn, not fork: the parent may already hold Embree/OpenCV threads, which fork does not copy
            with ProcessPoolExecutor(
                max_workers=min(config.workers, len(todo)),
                mp_context=get_context("spawn"),
                initializer=_worker_init,
                initargs=(ctx, os.getpid()),  # workers die with this process (SIGTERM, SIGKILL)
            ) as pool:
                futures = [pool.submit(_worker_scene, split_dir, s, fingerprint) for s in todo]
                for fut in as_completed(futures):
                    _, secs = fut.result()
                    render_seconds += secs
                    progress.advance(task, per_scene)
        elif ctx is not None:

            def on_image(secs: float) -> None:
                nonlocal render_seconds
                render_seconds += secs
                progress.advance(task, 1)

            for scene_id in todo:
                _generate_one(ctx, split_dir, scene_id, fingerprint, on_image)
    if config.multiview:
        _write_test_targets(out, split_dir)
    return GenerationStats(
        scenes_written=len(todo),
        scenes_skipped=skipped,
        images_written=len(todo) * per_scene,
        seconds=time.perf_counter() - t_start,
        render_seconds=render_seconds,
    )
