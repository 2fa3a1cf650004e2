"""``train-detector``: the CenterNet detector on a BOP training split, single- or multi-process (torchrun).

The run folder follows ``eprogdr train`` (``eprogdr.train.trainer``), whose pieces it reuses: rank 0
writes ``config.yaml`` (resolved), ``metrics.jsonl`` and ``tb/`` (TensorBoard), ``last.pt`` (resumable:
model, optimizer, scheduler, step, RNG and early-stopping state; atomic, weights-only), ``best.pt`` (best
validation recall at IoU ``val_iou``) and ``summary.json``. The batch stream is the same global-batch
sampler sharded by rank, so one process with batch B and W processes with B / W see the same batches.
Validation runs the detector as at inference (``Detector``, default ``DetectorOptions``) on the last
``val_scenes`` scenes of the split (disjoint from training).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import timm.optim
import torch
import yaml
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from eprogdr.atomic_io import atomic_write_text
from eprogdr.bop.dataset import BopDataset, load_rgb
from eprogdr.detector.config import DetectorTrainConfig, detector_config_from_mapping, detector_config_to_dict
from eprogdr.detector.dataset import DetectorDataset
from eprogdr.detector.detector import KIND, Detector, DetectorOptions
from eprogdr.detector.losses import detector_loss
from eprogdr.detector.model import CenterNet
from eprogdr.detector.recall import detection_recall
from eprogdr.errors import InputError
from eprogdr.train.checkpoint import load_checkpoint, save_checkpoint
from eprogdr.train.distributed import DistInfo, barrier, init_distributed, shutdown
from eprogdr.train.sampler import GlobalBatchSampler
from eprogdr.train.schedule import lr_factor
from eprogdr.train.trainer import _check_run_dir, _Logs, _rng_state, _set_rng_state, _to

VAL_BATCH = 8


@dataclass(frozen=True)
class DetectorTrainResult:
    """What a finished (or stopped) run reports. ``stopped``: "max_steps", "early_stop" or "time_limit"."""

    run_dir: Path
    step: int
    stopped: str
    best_recall: float
    train_images_per_s: float
    data_wait_fraction: float


@torch.no_grad()
def validate_detector(
    model: CenterNet,
    dataset: BopDataset,
    val_set: DetectorDataset,
    config: DetectorTrainConfig,
    device: torch.device,
) -> dict[str, float]:
    """Dense losses on the letterboxed images, and recall/precision of the detector at inference."""
    model.eval()
    sums: dict[str, float] = {}
    for start in range(0, len(val_set), VAL_BATCH):
        batch = _to(
            torch.utils.data.default_collate(
                [val_set[i] for i in range(start, min(start + VAL_BATCH, len(val_set)))]
            ),
            device,
        )
        _, terms = detector_loss(config.losses, model(batch["image"]), batch)
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v * len(batch["image"])
    det = Detector(model, val_set.obj_ids, val_set.input_wh, DetectorOptions(), device)
    dets, keys = [], []
    for start in range(0, len(val_set), VAL_BATCH):
        items = val_set.items[start : start + VAL_BATCH]
        ids = [(it.scene_id, it.im_id) for it in items]
        images = [load_rgb(dataset.image(config.split, s, i)) for s, i in ids]
        for d in det.detect_many(images, ids):
            dets += d
        keys += ids
    report = detection_recall(
        dets,
        dataset,
        config.split,
        iou=config.val_iou,
        min_visib_fract=config.data.min_visib_fract,
        obj_ids=val_set.obj_ids,
        images=keys,
    )
    model.train()
    metrics = {f"val/loss_{k}": v / max(len(val_set), 1) for k, v in sums.items()}
    metrics["val/recall"] = report.recall
    metrics["val/precision"] = report.precision if report.overall.detections else 0.0
    for o, r in report.per_object.items():
        if r.instances:
            metrics[f"val/recall_obj{o}"] = r.recall
    return metrics


def train_detector(
    config: DetectorTrainConfig,
    dataset_dir: str | Path,
    run_dir: str | Path,
    *,
    init: str | Path | None = None,
    resume: bool = False,
    on_log: Callable[[int, int, dict[str, float]], None] | None = None,
) -> DetectorTrainResult:
    """Train the detector; ``on_log(step, max_steps, values)`` is called on rank 0 at every log step.

    init: a detector checkpoint whose weights start the run (a fresh optimizer and schedule; the same
    objects and network). resume: continue the run in ``run_dir`` from its ``last.pt``.
    """
    info = init_distributed()
    try:
        return _train(config, Path(dataset_dir), Path(run_dir), init, resume, on_log, info)
    finally:
        shutdown(info)


def _subset(items: list, n: int) -> list[int]:
    keep = np.linspace(0, len(items) - 1, min(n, len(items))).round().astype(int)
    return sorted(set(keep.tolist()))


def _train(config, dataset_dir: Path, run_dir: Path, init, resume: bool, on_log, info: DistInfo):
    _check_run_dir(run_dir, resume)
    ckpt = load_checkpoint(run_dir / "last.pt") if resume else None
    init_ckpt = load_checkpoint(init) if init is not None and ckpt is None else None
    if init_ckpt is not None and init_ckpt.get("kind") != KIND:
        raise InputError("--init: not a detector checkpoint", path=init)
    if ckpt is not None:
        if ckpt.get("kind") != KIND:
            raise InputError("--resume: last.pt is not a detector run", path=run_dir / "last.pt")
        config = detector_config_from_mapping(ckpt["config"])
    if config.threads:
        torch.set_num_threads(config.threads)
    ds = BopDataset(dataset_dir)
    known = ds.model_ids()
    if known is None:
        raise InputError("the dataset has no models/models_info.json (the object list)", path=ds.models_dir)
    obj_ids = tuple(config.object_ids) if config.object_ids else tuple(sorted(known))
    if ckpt is not None and tuple(int(o) for o in ckpt["obj_ids"]) != obj_ids:
        raise InputError(
            f"--resume: last.pt is for objects {list(ckpt['obj_ids'])}, the dataset's are {list(obj_ids)}",
            path=run_dir / "last.pt",
        )
    if init_ckpt is not None and tuple(int(o) for o in init_ckpt["obj_ids"]) != obj_ids:
        raise InputError(
            f"--init: the checkpoint is for objects {list(init_ckpt['obj_ids'])}, the run for "
            f"{list(obj_ids)}",
            path=init,
        )
    missing = sorted(set(obj_ids) - set(known))
    if missing:
        raise InputError(f"objects {missing} have no model in {ds.models_dir}", field="object_ids")
    scenes = ds.scene_ids(config.split)
    if len(scenes) <= config.val_scenes:
        raise InputError(
            f"split {config.split!r} has {len(scenes)} scene(s); {config.val_scenes} are held out for "
            "validation and at least one must remain",
            path=ds.split_dir(config.split),
        )
    n_train = len(scenes) - config.val_scenes
    s = config.network.output_stride
    train_set = DetectorDataset(
        ds, config.split, obj_ids, config.data, s, scene_ids=scenes[:n_train], train=True, seed=config.seed
    )
    val_full = DetectorDataset(
        ds, config.split, obj_ids, config.data, s, scene_ids=scenes[n_train:], train=False
    )
    val_full.items = [val_full.items[i] for i in _subset(val_full.items, config.val_max_images)]

    device = info.device
    torch.manual_seed(config.seed + info.rank)
    model = CenterNet(config.network, len(obj_ids)).to(device)
    if init_ckpt is not None:
        try:
            model.load_state_dict(
                {k: v.float() if v.is_floating_point() else v for k, v in init_ckpt["model"].items()}
            )
        except RuntimeError as e:
            raise InputError(
                f"--init: its weights do not fit this run's network ({str(e).splitlines()[0]})", path=init
            ) from None
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    params = [p for p in model.parameters() if p.requires_grad]
    try:
        optimizer = timm.optim.create_optimizer_v2(
            params, config.optimizer, lr=config.optim.lr, weight_decay=config.optim.weight_decay
        )
    except (AssertionError, ValueError, KeyError) as e:
        raise InputError(f"timm has no optimizer {config.optimizer!r} ({e})", field="optimizer") from None
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda k: lr_factor(k, config.max_steps, config.optim)
    )
    gen = torch.Generator().manual_seed(config.seed * 7919 + info.rank)
    step, best, bad_vals, seconds_before = 0, -1.0, 0, 0.0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step, best, bad_vals = int(ckpt["step"]), float(ckpt["best"]), int(ckpt["bad_validations"])
        seconds_before = float(ckpt["train_seconds"])
        _set_rng_state(ckpt["rng"][info.rank] if info.rank < len(ckpt["rng"]) else ckpt["rng"][0], gen)
    ddp = DistributedDataParallel(model) if info.world_size > 1 else model

    logs = None
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        resolved = {
            "dataset": str(dataset_dir),
            "init": None if init is None else str(init),
            "obj_ids": list(obj_ids),
            "world_size": info.world_size,
        }
        atomic_write_text(
            run_dir / "config.yaml",
            yaml.safe_dump({**detector_config_to_dict(config), "resolved_for": resolved}, sort_keys=False),
        )
        logs = _Logs(run_dir)

    compute_time, wait_time, n_imgs = 0.0, 0.0, 0

    def images_per_s() -> float:
        return n_imgs * info.world_size / max(compute_time + wait_time, 1e-9)

    def wait_fraction() -> float:
        return wait_time / max(wait_time + compute_time, 1e-9)

    def payload(finished: bool = False) -> dict[str, Any]:
        states = [_rng_state(gen)]
        if info.world_size > 1:
            gathered: list[Any] = [None] * info.world_size
            torch.distributed.all_gather_object(gathered, states[0])
            states = gathered
        return {
            "kind": KIND,
            "config": detector_config_to_dict(config),
            "obj_ids": list(obj_ids),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "step": step,
            "best": best,
            "bad_validations": bad_vals,
            "rng": states,
            "train_seconds": seconds_before + time.time() - t_start,
            "train_images_per_s": images_per_s(),
            "stopped": finished,
        }

    batches = GlobalBatchSampler(
        len(train_set),
        config.batch_size,
        info.rank,
        info.world_size,
        config.seed,
        start_step=step,
        max_steps=config.max_steps,
    )
    loader = DataLoader(
        train_set,
        batch_sampler=batches,
        num_workers=config.num_workers,
        pin_memory=device.type == "cuda",
    )
    stopped = "max_steps"
    t_start = time.time()
    t_wait = time.perf_counter()
    model.train()
    for keys_batch in loader:
        t0 = time.perf_counter()
        wait_time += t0 - t_wait
        batch = _to(keys_batch, device)
        image = batch["image"]
        if config.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.precision == "bfloat16"):
            out = ddp(image)
        loss, terms = detector_loss(config.losses, out, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, config.optim.grad_clip)
        if torch.isfinite(grad_norm):
            optimizer.step()
        scheduler.step()
        step += 1
        n_imgs += batch["image"].shape[0]
        t_wait = time.perf_counter()
        compute_time += t_wait - t0
        if info.is_main and (step % config.log_every == 0 or step == config.max_steps):
            values = {
                "loss": float(loss.detach()),
                **{f"loss/{k}": v for k, v in terms.items()},
                "lr": scheduler.get_last_lr()[0],
                "grad_norm": float(grad_norm),
                "images_per_s": images_per_s(),
                "data_wait_fraction": wait_fraction(),
            }
            logs.write(step, values)
            if on_log is not None:
                on_log(step, config.max_steps, values)
        if config.time_limit_min:
            # rank 0's clock decides for every process, so that no process waits on a stopped one
            over = torch.tensor(float(time.time() - t_start > 60 * config.time_limit_min), device=device)
            if info.world_size > 1:
                torch.distributed.broadcast(over, 0)
            if over.item():
                stopped = "time_limit"
        # validated at the last step too when the time limit stops the run, so best.pt sees the last weights
        if step % config.val_every == 0 or step == config.max_steps or stopped == "time_limit":
            improved = False
            if info.is_main:
                metrics = validate_detector(model, ds, val_full, config, device)
                improved = metrics["val/recall"] > best
                if improved:
                    best, bad_vals = metrics["val/recall"], 0
                else:
                    bad_vals += 1
                metrics["val/best_recall"] = best
                logs.write(step, metrics)
                if on_log is not None:
                    on_log(step, config.max_steps, metrics)
            flags = torch.tensor([best, float(bad_vals), float(improved)], device=device)
            if info.world_size > 1:
                torch.distributed.broadcast(flags, 0)
            best, bad_vals, improved = float(flags[0]), int(flags[1]), bool(flags[2])
            state = payload()
            if info.is_main:
                if improved:
                    save_checkpoint(run_dir / "best.pt", state)
                save_checkpoint(run_dir / "last.pt", state)
            if config.patience and bad_vals >= config.patience:
                stopped = "early_stop"
        elif step % config.checkpoint_every == 0:
            state = payload()
            if info.is_main:
                save_checkpoint(run_dir / "last.pt", state)
        if stopped != "max_steps":
            break
    state = payload(finished=stopped != "time_limit")
    if info.is_main:
        save_checkpoint(run_dir / "last.pt", state)
        if not (run_dir / "best.pt").exists():
            save_checkpoint(run_dir / "best.pt", state)
        summary = {
            "step": step,
            "stopped": stopped,
            "best_val_recall": best,
            "train_images_per_s": images_per_s(),
            "data_wait_fraction": wait_fraction(),
            "train_seconds": seconds_before + time.time() - t_start,
            "world_size": info.world_size,
        }
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        logs.close()
    barrier(info)
    return DetectorTrainResult(run_dir, step, stopped, best, images_per_s(), wait_fraction())
