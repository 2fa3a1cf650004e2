"""``train-detector``: the CenterNet detector on a BOP training split, single- or multi-process (torchrun).

The run folder follows ``eprogdr train``, through the same ``eprogdr.train.run.TrainingRun``: rank 0
writes ``config.yaml`` (resolved), ``metrics.jsonl`` and ``tb/`` (TensorBoard), ``last.pt`` (resumable:
model, optimizer, scheduler, step, RNG and early-stopping state; atomic, weights-only), ``best.pt`` (best
validation recall at IoU ``val_iou``) and ``summary.json``. The batch stream is the same global-batch
sampler sharded by rank, so one process with batch B and W processes with B / W see the same batches.
Validation runs the detector as at inference (``Detector``, default ``DetectorOptions``) on the last
``val_scenes`` scenes of the split (disjoint from training).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel

from eprogdr.bop.dataset import BopDataset, load_rgb
from eprogdr.checkpoints.contents import obj_ids_of
from eprogdr.checkpoints.io import load_checkpoint, load_weights
from eprogdr.detector.config import DetectorTrainConfig, detector_config_from_mapping, detector_config_to_dict
from eprogdr.detector.dataset import DetectorDataset
from eprogdr.detector.detector import KIND, Detector, DetectorOptions
from eprogdr.detector.losses import detector_loss
from eprogdr.detector.model import CenterNet
from eprogdr.detector.recall import detection_recall
from eprogdr.errors import InputError
from eprogdr.train.distributed import DistInfo, init_distributed, shutdown
from eprogdr.train.holdout import evenly_spaced, held_out_scenes
from eprogdr.train.run import (
    OnLog,
    TrainingRun,
    check_init_network,
    create_optimizer,
    create_scheduler,
    load_optimizer_state,
    open_run_dir,
    optimizer_step,
    parameter_groups,
    to_device,
)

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
        batch = to_device(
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
    on_log: OnLog | None = None,
) -> DetectorTrainResult:
    """Train the detector; ``on_log(step, max_steps, values)`` is called on rank 0 at every log step.

    init: a detector checkpoint whose weights start the run (a fresh optimizer and schedule; the same
    objects and network). resume: continue the run in ``run_dir`` from its ``last.pt``.
    """
    if not isinstance(config, DetectorTrainConfig):
        raise InputError(f"expected a DetectorTrainConfig, got {type(config).__name__}", field="config")
    info = init_distributed()
    try:
        return _train(config, Path(dataset_dir), Path(run_dir), init, resume, on_log, info)
    finally:
        shutdown(info)


def _train(config, dataset_dir: Path, run_dir: Path, init, resume: bool, on_log, info: DistInfo):
    inputs = {"--dataset": dataset_dir, "--init": None if resume else init}
    ckpt = open_run_dir(run_dir, resume, dataset=dataset_dir, inputs=inputs)
    init_ckpt = load_checkpoint(init) if init is not None and ckpt is None else None
    if init_ckpt is not None and init_ckpt.get("kind") != KIND:
        raise InputError("--init: not a detector checkpoint", path=init)
    if ckpt is not None:
        if ckpt.get("kind") != KIND:
            raise InputError("--resume: last.pt is not a detector run", path=run_dir / "last.pt")
        try:
            config = detector_config_from_mapping(ckpt["config"])
        except (KeyError, InputError) as e:
            raise InputError(
                f"--resume: the run's config is invalid ({e})", path=run_dir / "last.pt"
            ) from None
    if init_ckpt is not None:
        check_init_network(init_ckpt.get("config"), config.network, init)
    if config.batch_size % info.world_size:
        raise InputError(
            f"the global batch {config.batch_size} does not split over {info.world_size} processes",
            field="batch_size",
        )
    ds = BopDataset(dataset_dir)
    known = ds.model_ids()
    if known is None:
        raise InputError("the dataset has no models/models_info.json (the object list)", path=ds.models_dir)
    obj_ids = tuple(config.object_ids) if config.object_ids else tuple(sorted(known))
    if ckpt is not None and obj_ids_of(ckpt, run_dir / "last.pt") != obj_ids:
        raise InputError(
            f"--resume: last.pt is for objects {list(ckpt['obj_ids'])}, the dataset's are {list(obj_ids)}",
            path=run_dir / "last.pt",
        )
    if init_ckpt is not None and obj_ids_of(init_ckpt, init) != obj_ids:
        raise InputError(
            f"--init: the checkpoint is for objects {list(init_ckpt['obj_ids'])}, the run for "
            f"{list(obj_ids)}",
            path=init,
        )
    missing = sorted(set(obj_ids) - set(known))
    if missing:
        raise InputError(f"objects {missing} have no model in {ds.models_dir}", field="object_ids")
    train_scenes, val_scenes = held_out_scenes(ds, config.split, config.val_scenes)
    if config.threads:
        torch.set_num_threads(config.threads)
    s = config.network.output_stride
    train_set = DetectorDataset(
        ds, config.split, obj_ids, config.data, s, scene_ids=train_scenes, train=True, seed=config.seed
    )
    val_full = DetectorDataset(ds, config.split, obj_ids, config.data, s, scene_ids=val_scenes, train=False)
    val_full.items = [val_full.items[i] for i in evenly_spaced(len(val_full.items), config.val_max_images)]

    device = info.device
    torch.manual_seed(config.seed + info.rank)
    model = CenterNet(config.network, len(obj_ids), load_pretrained=init_ckpt is None and ckpt is None).to(
        device
    )
    if init_ckpt is not None:
        load_weights(model, init_ckpt["model"], init, "--init: its weights do not fit this run's network")
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = create_optimizer(
        parameter_groups(model, config.optim), config.optimizer, config.optim.lr, config.optim.weight_decay
    )
    scheduler = create_scheduler(optimizer, config.max_steps, config.optim)
    gen = torch.Generator().manual_seed(config.seed * 7919 + info.rank)
    run = TrainingRun(run_dir, info, config.max_steps, on_log, ckpt)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        load_optimizer_state(optimizer, scheduler, ckpt, run_dir)
        run.restore_rng(ckpt, gen)
    ddp = DistributedDataParallel(model) if info.world_size > 1 else model

    run.write_config(
        detector_config_to_dict(config),
        {
            "dataset": str(dataset_dir),
            "init": None if init is None else str(init),
            "obj_ids": list(obj_ids),
            "world_size": info.world_size,
        },
    )

    def payload(finished: bool = False) -> dict[str, Any]:
        return {
            "kind": KIND,
            "config": detector_config_to_dict(config),
            "obj_ids": list(obj_ids),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            **run.state(gen),
            "stopped": finished,
        }

    with run.interrupts():
        stopped = "max_steps"
        model.train()
        for batch in run.batches(train_set, config.batch_size, config.seed, config.num_workers):
            image = batch["image"]
            if config.channels_last:
                image = image.contiguous(memory_format=torch.channels_last)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.precision == "bfloat16"):
                out = ddp(image)
            loss, terms = detector_loss(config.losses, out, batch)
            grad_norm = optimizer_step(loss, params, optimizer, scheduler, config.optim.grad_clip)
            run.step_done(batch["image"].shape[0])
            if run.is_log_step(config.log_every):
                run.log(run.train_values(loss, terms, scheduler.get_last_lr()[0], grad_norm))
            if config.time_limit_min:
                # rank 0's clock decides for every process, so that no process waits on a stopped one
                over = torch.tensor(float(run.over_time(config.time_limit_min)), device=device)
                if info.world_size > 1:
                    torch.distributed.broadcast(over, 0)
                if over.item():
                    stopped = "time_limit"
            # validated at the last step too when the time limit stops the run: best.pt sees the last weights
            if run.step % config.val_every == 0 or run.step == config.max_steps or stopped == "time_limit":
                metrics = validate_detector(model, ds, val_full, config, device) if info.is_main else None
                run.validated(metrics, "val/recall", "val/best_recall", payload)
                if config.patience and run.bad_validations >= config.patience:
                    stopped = "early_stop"
            elif run.step % config.checkpoint_every == 0:
                run.checkpoint(payload())
            if stopped != "max_steps":
                break
        run.finish(payload(finished=stopped != "time_limit"), stopped, "best_val_recall")
    return DetectorTrainResult(run_dir, run.step, stopped, run.best, run.images_per_s(), run.wait_fraction())
