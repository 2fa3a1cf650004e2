"""``train``: one training phase of EPRO-GDR on a BOP training split, single- or multi-process.

Run folder (rank 0 writes it): ``config.yaml`` (resolved), ``metrics.jsonl`` (one JSON object per log and
validation step), ``tb/`` (TensorBoard events), ``last.pt`` (resumable: model, optimizer, scheduler,
step, RNG and early-stopping state), ``best.pt`` (best validation ADD(-S) 0.1d) and ``summary.json``.

Phase 1 trains GDRNPP with Patch-PnP; phase 2 starts from a phase-1 checkpoint (``init``), freezes
Patch-PnP (kept as an extra initial pose at inference) and trains the w2D head and the rest through
EPro-PnP. Validation runs on the last ``val_scenes`` scenes of the split (disjoint from training).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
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
from eprogdr.bop.dataset import BopDataset
from eprogdr.data.object_geometry import object_geometries
from eprogdr.data.roi_dataset import RoiDataset
from eprogdr.errors import InputError
from eprogdr.metrics.pose_errors import add, adi
from eprogdr.net.model import EProGDR, NetworkOutput
from eprogdr.pnp.layer import EProPnP, EProPnPOptions
from eprogdr.pnp.pose_vector import matrix_to_yvec
from eprogdr.pnp.solve import solve_pnp
from eprogdr.train.checkpoint import load_checkpoint, save_checkpoint
from eprogdr.train.config import PhaseConfig, TrainConfig, config_from_mapping, config_to_dict
from eprogdr.train.distributed import DistInfo, all_reduce_mean, barrier, init_distributed, shutdown
from eprogdr.train.losses import ObjectTensors, total_loss
from eprogdr.train.sampler import GlobalBatchSampler
from eprogdr.train.schedule import lr_factor

NET_INPUTS = ("roi_img", "class_index", "coord2d", "x2d", "center", "box_wh", "zoom", "scale", "K")
BOUNDS_MARGIN = 30 / 64
"""EPro-PnP's training bounds: the crop ± 30 output pixels of 64, as a fraction of the crop side."""


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or stopped) phase reports. ``stopped``: "max_steps", "early_stop" or "time_limit"."""

    run_dir: Path
    step: int
    stopped: str
    best_metric: float
    train_images_per_s: float
    data_wait_fraction: float


def object_tensors(geoms: dict, obj_ids: tuple[int, ...], device: torch.device) -> ObjectTensors:
    s_max = max(len(geoms[o].symmetries) for o in obj_ids)
    syms = np.tile(np.eye(4), (len(obj_ids), s_max, 1, 1))
    for i, o in enumerate(obj_ids):
        syms[i, : len(geoms[o].symmetries)] = geoms[o].symmetries
    return ObjectTensors(
        model_points=torch.tensor(
            np.stack([geoms[o].model_points for o in obj_ids]), dtype=torch.float32, device=device
        ),
        symmetries=torch.tensor(syms, dtype=torch.float32, device=device),
        n_sym=torch.tensor([len(geoms[o].symmetries) for o in obj_ids], device=device),
    )


def crop_bounds(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """EPro-PnP's training projection bounds (B, 2) each: the crop window ± ``BOUNDS_MARGIN``."""
    half = batch["scale"][:, None] * (0.5 + BOUNDS_MARGIN)
    return batch["center"] - half, batch["center"] + half


def set_trainable(model: EProGDR, phase: int) -> None:
    """Phase 1: all but the w2D scale branch; phase 2: all but Patch-PnP (frozen, kept for inference)."""
    for p in model.parameters():
        p.requires_grad_(True)
    frozen = model.head.scale if phase == 1 else model.patch_pnp
    for p in frozen.parameters():
        p.requires_grad_(False)


def _to(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _forward(model, batch: dict[str, torch.Tensor], config: TrainConfig) -> NetworkOutput:
    inputs = {k: batch[k] for k in NET_INPUTS}
    if config.channels_last:
        inputs["roi_img"] = inputs["roi_img"].contiguous(memory_format=torch.channels_last)
    device = inputs["roi_img"].device.type
    with torch.autocast(device, dtype=torch.bfloat16, enabled=config.precision == "bfloat16"):
        return model(**inputs)


def _rng_state(gen: torch.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "generator": gen.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict[str, Any], gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["generator"])
    random.setstate(_tuples(state["python"]))


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, list | tuple) else x


def pose_accuracy(T_est: np.ndarray, T_gt: np.ndarray, obj_ids: np.ndarray, geoms: dict) -> float:
    """Fraction of RoIs with ADD (ADD-S for symmetric objects) below 0.1 · diameter."""
    ok = []
    for Te, Tg, o in zip(T_est, T_gt, obj_ids, strict=True):
        g = geoms[int(o)]
        err = adi(Te, Tg, g.model_points) if len(g.symmetries) > 1 else add(Te, Tg, g.model_points)
        ok.append(float(err) < 0.1 * g.diameter)
    return float(np.mean(ok)) if ok else 0.0


@torch.no_grad()
def validate(
    model: EProGDR,
    loader: DataLoader,
    phase: int,
    cfg: PhaseConfig,
    objects: ObjectTensors,
    geoms: dict,
    device: torch.device,
    config: TrainConfig,
) -> dict[str, float]:
    """Dense losses and ADD(-S) 0.1d of the phase's pose (Patch-PnP, or the EPro-PnP mode)."""
    model.eval()
    # the dense terms only: the pose terms need the training-time EPro-PnP forward (or differ in meaning)
    dense = dataclasses.replace(
        cfg.losses, point_matching=0, centroid=0, z=0, kl=0, rotation=0, translation=0
    )
    sums: dict[str, float] = {}
    n = 0
    T_est, T_gt, ids = [], [], []
    for batch in loader:
        batch = _to(batch, device)
        out = _forward(model, batch, config)
        _, terms = total_loss(dense, out, batch, objects)
        b = batch["roi_img"].shape[0]
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v * b
        n += b
        T_net = torch.eye(4, device=device).repeat(b, 1, 1)
        T_net[:, :3, :3], T_net[:, :3, 3] = out.R, out.t
        if phase == 1:
            T = T_net
        else:
            T = solve_pnp(out.x3d, out.x2d, out.w2d, batch["K"], candidates=T_net).T_cam_obj
        T_est.append(T.double().cpu().numpy())
        T_gt.append(batch["T_cam_obj"].double().cpu().numpy())
        ids.append(batch["obj_id"].cpu().numpy())
    model.train()
    metrics = {f"val/{k}": v / max(n, 1) for k, v in sums.items()}
    metrics["val/add_s_0.1d"] = pose_accuracy(
        np.concatenate(T_est), np.concatenate(T_gt), np.concatenate(ids), geoms
    )
    return metrics


class _Logs:
    """Rank-0 metrics: JSON lines and TensorBoard (created lazily so other ranks write nothing)."""

    def __init__(self, run_dir: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.jsonl = open(run_dir / "metrics.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self.tb = SummaryWriter(str(run_dir / "tb"))

    def write(self, step: int, values: dict[str, float]) -> None:
        clean = {k: (v if math.isfinite(v) else None) for k, v in values.items()}
        self.jsonl.write(json.dumps({"step": step, "time": time.time(), **clean}) + "\n")
        self.jsonl.flush()
        for k, v in values.items():
            if math.isfinite(v):
                self.tb.add_scalar(k, v, step)
        self.tb.flush()

    def close(self) -> None:
        self.jsonl.close()
        self.tb.close()


def _check_run_dir(run_dir: Path, resume: bool) -> None:
    if resume:
        if not (run_dir / "last.pt").is_file():
            raise InputError("--resume: no last.pt checkpoint in this run folder", path=run_dir)
    elif run_dir.exists() and any(run_dir.iterdir()):
        raise InputError(
            "run folder exists and is not empty: pass --resume to continue it, or choose a new folder",
            path=run_dir,
        )


def train(
    config: TrainConfig,
    dataset_dir: str | Path,
    phase: int,
    run_dir: str | Path,
    *,
    init: str | Path | None = None,
    resume: bool = False,
    on_log: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train one phase; ``on_log(step, max_steps, values)`` is called on rank 0 at every log step."""
    if phase not in (1, 2):
        raise InputError(f"expected phase 1 or 2, got {phase!r}", field="phase")
    run_dir = Path(run_dir)
    info = init_distributed()
    try:
        return _train(config, Path(dataset_dir), phase, run_dir, init, resume, on_log, info)
    finally:
        shutdown(info)


def _train(config, dataset_dir, phase, run_dir, init, resume, on_log, info: DistInfo) -> TrainResult:
    if config.threads:
        torch.set_num_threads(config.threads)
    _check_run_dir(run_dir, resume)
    ckpt = load_checkpoint(run_dir / "last.pt") if resume else None
    if ckpt is not None:
        config = config_from_mapping(ckpt["config"])
        if ckpt["phase"] != phase:
            raise InputError(
                f"--resume: last.pt is a phase-{ckpt['phase']} run, not phase {phase}",
                path=run_dir / "last.pt",
            )
    pcfg = config.phase(phase)
    init_ckpt = None
    if phase == 2 and ckpt is None:
        if init is None:
            raise InputError("phase 2 starts from a phase-1 checkpoint: pass --init", field="init")
        init_ckpt = load_checkpoint(init)
    elif init is not None and ckpt is None:
        init_ckpt = load_checkpoint(init)

    ds = BopDataset(dataset_dir)
    models = ds.models()
    obj_ids = tuple(config.object_ids) if config.object_ids else tuple(sorted(models))
    if init_ckpt is not None and tuple(init_ckpt["obj_ids"]) != obj_ids:
        raise InputError(
            f"checkpoint is for objects {list(init_ckpt['obj_ids'])}, the run for {list(obj_ids)}", path=init
        )
    scenes = ds.scene_ids(config.split)
    if len(scenes) <= config.val_scenes:
        raise InputError(
            f"split {config.split!r} has {len(scenes)} scene(s); {config.val_scenes} are held "
            "out for validation and at least one must remain",
            path=ds.split_dir(config.split),
        )
    train_scenes = scenes[: len(scenes) - config.val_scenes]
    val_scenes = scenes[len(scenes) - config.val_scenes :]
    geoms = object_geometries(
        {o: models[o] for o in obj_ids}, num_model_points=config.num_model_points, seed=config.seed
    )
    net = config.network

    def rois(scene_ids, train: bool) -> RoiDataset:
        return RoiDataset(
            ds,
            config.split,
            obj_ids,
            models,
            geoms,
            config.data,
            net.input_res,
            net.output_res,
            scene_ids=scene_ids,
            train=train,
            seed=config.seed,
        )

    train_set, val_set = rois(train_scenes, True), rois(val_scenes, False)
    keep = np.linspace(0, len(val_set) - 1, min(config.val_max_rois, len(val_set))).round().astype(int)
    val_subset = torch.utils.data.Subset(val_set, sorted(set(keep.tolist())))

    device = info.device
    torch.manual_seed(config.seed + info.rank)
    model = EProGDR(
        net, np.stack([geoms[o].bbox_min for o in obj_ids]), np.stack([geoms[o].bbox_size for o in obj_ids])
    ).to(device)
    if init_ckpt is not None:
        model.load_state_dict(init_ckpt["model"])
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    set_trainable(model, phase)
    epro = EProPnP(EProPnPOptions()).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    # Ranger as in GDRNPP (RAdam + Lookahead α 0.5, k 6, betas (0.95, 0.999), eps 1e-5) with *decoupled*
    # weight decay, and none on norms, biases and ConvNeXt's layer scales (timm's 1-D parameter groups):
    # coupled L2 at 0.01 drove every layer scale of a from-scratch ConvNeXt to 0, turning its blocks off.
    optimizer = timm.optim.create_optimizer_v2(
        model,
        "lookahead_radamw",
        lr=pcfg.optim.lr,
        weight_decay=pcfg.optim.weight_decay,
        betas=(0.95, 0.999),
        eps=1e-5,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, pcfg.max_steps, pcfg.optim)
    )
    gen = torch.Generator(device=device).manual_seed(config.seed * 7919 + info.rank)
    step, best, bad_vals, seconds_before = 0, -1.0, 0, 0.0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        epro.load_state_dict(ckpt["epropnp"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step, best, bad_vals = int(ckpt["step"]), float(ckpt["best"]), int(ckpt["bad_validations"])
        seconds_before = float(ckpt["train_seconds"])
        _set_rng_state(ckpt["rng"][info.rank] if info.rank < len(ckpt["rng"]) else ckpt["rng"][0], gen)
    ddp = DistributedDataParallel(model) if info.world_size > 1 else model
    objects = object_tensors(geoms, obj_ids, device)
    n_points = net.output_res**2

    logs = None
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            run_dir / "config.yaml",
            yaml.safe_dump(
                {
                    **config_to_dict(config),
                    "resolved_for": {
                        "phase": phase,
                        "dataset": str(dataset_dir),
                        "init": None if init is None else str(init),
                        "world_size": info.world_size,
                    },
                },
                sort_keys=False,
            ),
        )
        logs = _Logs(run_dir)

    def payload(finished: bool = False) -> dict[str, Any]:
        states = [_rng_state(gen)]
        if info.world_size > 1:
            gathered: list[Any] = [None] * info.world_size
            torch.distributed.all_gather_object(gathered, states[0])
            states = gathered
        return {
            "config": config_to_dict(config),
            "phase": phase,
            "obj_ids": list(obj_ids),
            "model": model.state_dict(),
            "epropnp": epro.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "step": step,
            "best": best,
            "bad_validations": bad_vals,
            "rng": states,
            "n_train_points": n_points,
            "train_seconds": seconds_before + time.time() - t_start,
            "train_images_per_s": images_per_s(),
            "finished": finished,
        }

    batches = GlobalBatchSampler(
        len(train_set),
        pcfg.batch_size,
        info.rank,
        info.world_size,
        config.seed,
        start_step=step,
        max_steps=pcfg.max_steps,
    )
    loader = DataLoader(
        train_set,
        batch_sampler=batches,
        num_workers=config.num_workers,
        persistent_workers=False,
        pin_memory=device.type == "cuda",
    )
    val_loader = DataLoader(val_subset, batch_size=max(pcfg.batch_size // info.world_size, 1), num_workers=0)
    compute_time, wait_time, n_imgs = 0.0, 0.0, 0

    def images_per_s() -> float:
        return n_imgs * info.world_size / max(compute_time + wait_time, 1e-9)

    stopped = "max_steps"
    t_start = time.time()
    t_wait = time.perf_counter()
    model.train()
    for keys_batch in loader:
        t0 = time.perf_counter()
        wait_time += t0 - t_wait
        batch = _to(keys_batch, device)
        out = _forward(ddp, batch, config)
        pnp_out = None
        if phase == 2:
            y_gt = matrix_to_yvec(batch["T_cam_obj"])
            scale_mean = all_reduce_mean(out.head.scale.detach().mean(0, keepdim=True), info)
            pnp_out = epro(
                out.x3d,
                out.x2d,
                out.w2d,
                batch["K"],
                y_gt,
                scale=scale_mean.expand_as(out.head.scale),
                bounds=crop_bounds(batch),
                generator=gen,
            )
        loss, terms = total_loss(pcfg.losses, out, batch, objects, pnp_out)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, pcfg.optim.grad_clip)
        if torch.isfinite(grad_norm):
            optimizer.step()
        scheduler.step()
        step += 1
        b = batch["roi_img"].shape[0]
        n_imgs += b
        t_wait = time.perf_counter()
        compute_time += t_wait - t0
        if info.is_main and (step % pcfg.log_every == 0 or step == pcfg.max_steps):
            values = {
                "loss": float(loss.detach()),
                **{f"loss/{k}": v for k, v in terms.items()},
                "lr": scheduler.get_last_lr()[0],
                "grad_norm": float(grad_norm),
                "images_per_s": images_per_s(),
                "data_wait_fraction": wait_time / max(wait_time + compute_time, 1e-9),
            }
            if phase == 2:
                values["eta"] = float(epro.mc_loss.normalizer)
            logs.write(step, values)
            if on_log is not None:
                on_log(step, pcfg.max_steps, values)
        if step % pcfg.val_every == 0 or step == pcfg.max_steps:
            improved = False
            if info.is_main:
                metrics = validate(model, val_loader, phase, pcfg, objects, geoms, device, config)
                metric = metrics["val/add_s_0.1d"]
                improved = metric > best
                if improved:
                    best, bad_vals = metric, 0
                else:
                    bad_vals += 1
                metrics["val/best_add_s_0.1d"] = best
                logs.write(step, metrics)
                if on_log is not None:
                    on_log(step, pcfg.max_steps, metrics)
            flags = torch.tensor([best, float(bad_vals), float(improved)], device=device)
            if info.world_size > 1:
                torch.distributed.broadcast(flags, 0)
            best, bad_vals, improved = float(flags[0]), int(flags[1]), bool(flags[2])
            state = payload()
            if info.is_main:
                if improved:
                    save_checkpoint(run_dir / "best.pt", state)
                save_checkpoint(run_dir / "last.pt", state)
            if pcfg.patience and bad_vals >= pcfg.patience:
                stopped = "early_stop"
        elif step % pcfg.checkpoint_every == 0:
            state = payload()
            if info.is_main:
                save_checkpoint(run_dir / "last.pt", state)
        if (
            stopped == "max_steps"
            and config.time_limit_min
            and time.time() - t_start > 60 * config.time_limit_min
        ):
            stopped = "time_limit"
        if stopped != "max_steps":
            break
    state = payload(finished=stopped != "time_limit")
    if info.is_main:
        save_checkpoint(run_dir / "last.pt", state)
        if not (run_dir / "best.pt").exists():
            save_checkpoint(run_dir / "best.pt", state)
        summary = {
            "phase": phase,
            "step": step,
            "stopped": stopped,
            "best_val_add_s_0.1d": best,
            "train_images_per_s": images_per_s(),
            "data_wait_fraction": wait_time / max(wait_time + compute_time, 1e-9),
            "train_seconds": seconds_before + time.time() - t_start,
            "world_size": info.world_size,
        }
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        logs.close()
    barrier(info)
    return TrainResult(
        run_dir, step, stopped, best, images_per_s(), wait_time / max(wait_time + compute_time, 1e-9)
    )
