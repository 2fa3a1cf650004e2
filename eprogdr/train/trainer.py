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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from eprogdr.bop.dataset import BopDataset
from eprogdr.checkpoints import DETECTOR, ESTIMATOR
from eprogdr.checkpoints.contents import obj_ids_of
from eprogdr.checkpoints.io import check_state_dict, checkpoint_kind, load_checkpoint, load_weights
from eprogdr.data.object_geometry import (
    NUM_REGIONS,
    ObjectGeometry,
    farthest_point_sampling,
    object_geometries,
)
from eprogdr.data.roi_dataset import RoiDataset
from eprogdr.errors import InputError
from eprogdr.metrics.pose_errors import add, adi
from eprogdr.net.model import EProGDR, NetworkOutput
from eprogdr.pnp.config import layer_options, solver_options
from eprogdr.pnp.layer import EProPnP
from eprogdr.pnp.pose_vector import matrix_to_yvec
from eprogdr.pnp.solve import solve_pnp
from eprogdr.train.config import PhaseConfig, TrainConfig, config_from_mapping, config_to_dict
from eprogdr.train.distributed import DistInfo, all_reduce_mean, init_distributed, shutdown
from eprogdr.train.holdout import evenly_spaced, held_out_scenes
from eprogdr.train.losses import ObjectTensors, total_loss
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


def with_regions(geoms: dict[int, ObjectGeometry], models: dict, num_regions: int, seed: int) -> dict:
    """``geoms`` with ``num_regions`` farthest-point surface regions each (``NetworkConfig.num_regions``):
    the first ``num_regions`` of the 64 (greedy farthest-point sampling is a prefix of itself), or, for
    more, a farthest-point sampling of a denser surface sample."""
    if num_regions == NUM_REGIONS:
        return geoms
    import trimesh

    out = {}
    for o, g in geoms.items():
        if num_regions < NUM_REGIONS:
            fps = g.fps_points[:num_regions]
        else:
            rng = np.random.default_rng(seed)
            surface, _ = trimesh.sample.sample_surface(models[o].mesh, 20 * num_regions, seed=rng)
            fps = farthest_point_sampling(np.asarray(surface, dtype=np.float64), num_regions)
        out[o] = dataclasses.replace(g, fps_points=fps)
    return out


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


def _forward(model, batch: dict[str, torch.Tensor], config: TrainConfig) -> NetworkOutput:
    inputs = {k: batch[k] for k in NET_INPUTS}
    if config.channels_last:
        inputs["roi_img"] = inputs["roi_img"].contiguous(memory_format=torch.channels_last)
    device = inputs["roi_img"].device.type
    with torch.autocast(device, dtype=torch.bfloat16, enabled=config.precision == "bfloat16"):
        return model(**inputs)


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
    solver = solver_options(config.pnp)
    sums: dict[str, float] = {}
    n = 0
    T_est, T_gt, ids = [], [], []
    for batch in loader:
        batch = to_device(batch, device)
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
            T = solve_pnp(out.x3d, out.x2d, out.w2d, batch["K"], candidates=T_net, options=solver).T_cam_obj
        T_est.append(T.double().cpu().numpy())
        T_gt.append(batch["T_cam_obj"].double().cpu().numpy())
        ids.append(batch["obj_id"].cpu().numpy())
    model.train()
    metrics = {f"val/{k}": v / max(n, 1) for k, v in sums.items()}
    metrics["val/add_s_0.1d"] = pose_accuracy(
        np.concatenate(T_est), np.concatenate(T_gt), np.concatenate(ids), geoms
    )
    return metrics


def train(
    config: TrainConfig,
    dataset_dir: str | Path,
    phase: int,
    run_dir: str | Path,
    *,
    init: str | Path | None = None,
    resume: bool = False,
    on_log: OnLog | None = None,
) -> TrainResult:
    """Train one phase; ``on_log(step, max_steps, values)`` is called on rank 0 at every log step."""
    if phase not in (1, 2):
        raise InputError(f"expected phase 1 or 2, got {phase!r}", field="phase")
    if not isinstance(config, TrainConfig):
        raise InputError(f"expected a TrainConfig, got {type(config).__name__}", field="config")
    run_dir = Path(run_dir)
    info = init_distributed()
    try:
        return _train(config, Path(dataset_dir), phase, run_dir, init, resume, on_log, info)
    finally:
        shutdown(info)


def _read_init(init: Path, config: TrainConfig) -> dict[str, Any]:
    """The ``--init`` checkpoint: an estimator checkpoint whose network is the config's."""
    ck = load_checkpoint(init)
    if checkpoint_kind(ck, init) == DETECTOR:
        raise InputError(
            "--init: a detector checkpoint; the estimator starts from an estimator one", path=init
        )
    check_state_dict(ck.get("model"), init)
    check_init_network(ck.get("config"), config.network, init)
    obj_ids_of(ck, init)
    return ck


def _train(config, dataset_dir, phase, run_dir, init, resume, on_log, info: DistInfo) -> TrainResult:
    inputs = {"--dataset": dataset_dir, "--init": None if resume else init}
    ckpt = open_run_dir(run_dir, resume, dataset=dataset_dir, inputs=inputs)
    if ckpt is not None:
        if checkpoint_kind(ckpt, run_dir / "last.pt") != ESTIMATOR:
            raise InputError("--resume: last.pt is not an estimator run", path=run_dir / "last.pt")
        try:
            config = config_from_mapping(ckpt["config"])
        except (KeyError, InputError) as e:
            raise InputError(
                f"--resume: the run's config is invalid ({e})", path=run_dir / "last.pt"
            ) from None
        if ckpt.get("phase") != phase:
            raise InputError(
                f"--resume: last.pt is a phase-{ckpt.get('phase')} run, not phase {phase}",
                path=run_dir / "last.pt",
            )
    pcfg = config.phase(phase)
    if pcfg.batch_size % info.world_size:
        raise InputError(
            f"the global batch {pcfg.batch_size} does not split over {info.world_size} processes",
            field=f"phase{phase}.batch_size",
        )
    init_ckpt = None
    if phase == 2 and ckpt is None:
        if init is None:
            raise InputError("phase 2 starts from a phase-1 checkpoint: pass --init", field="init")
        init_ckpt = _read_init(Path(init), config)
    elif init is not None and ckpt is None:
        init_ckpt = _read_init(Path(init), config)

    ds = BopDataset(dataset_dir)
    models = ds.models()
    obj_ids = tuple(config.object_ids) if config.object_ids else tuple(sorted(models))
    missing = sorted(set(obj_ids) - set(models))
    if missing:
        raise InputError(
            f"objects {missing} have no model in {ds.models_dir} (its objects: {sorted(models)})",
            field="object_ids",
        )
    if init_ckpt is not None and tuple(init_ckpt["obj_ids"]) != obj_ids:
        raise InputError(
            f"checkpoint is for objects {list(init_ckpt['obj_ids'])}, the run for {list(obj_ids)}", path=init
        )
    train_scenes, val_scenes = held_out_scenes(ds, config.split, config.val_scenes)
    if config.threads:
        torch.set_num_threads(config.threads)
    geoms = object_geometries(
        {o: models[o] for o in obj_ids}, num_model_points=config.num_model_points, seed=config.seed
    )
    geoms = with_regions(geoms, models, config.network.num_regions, config.seed)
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
    val_subset = torch.utils.data.Subset(val_set, evenly_spaced(len(val_set), config.val_max_rois))

    device = info.device
    torch.manual_seed(config.seed + info.rank)
    model = EProGDR(
        net,
        np.stack([geoms[o].bbox_min for o in obj_ids]),
        np.stack([geoms[o].bbox_size for o in obj_ids]),
        load_pretrained=ckpt is None and init_ckpt is None,  # a checkpoint's weights replace them
    ).to(device)
    if init_ckpt is not None:
        load_weights(model, init_ckpt["model"], init, "--init: its weights do not fit this run's network")
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    set_trainable(model, phase)
    epro = EProPnP(layer_options(config.pnp)).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    # The module, not its parameters: *decoupled* weight decay, and none on norms, biases and ConvNeXt's
    # layer scales (timm's 1-D parameter groups): coupled L2 at 0.01 drove every layer scale of a
    # from-scratch ConvNeXt to 0, turning its blocks off.
    optimizer = create_optimizer(
        parameter_groups(model, pcfg.optim),
        pcfg.optimizer,
        pcfg.optim.lr,
        pcfg.optim.weight_decay,
        field=f"phase{phase}.optimizer",
    )
    scheduler = create_scheduler(optimizer, pcfg.max_steps, pcfg.optim)
    gen = torch.Generator(device=device).manual_seed(config.seed * 7919 + info.rank)
    run = TrainingRun(run_dir, info, pcfg.max_steps, on_log, ckpt)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        epro.load_state_dict(ckpt["epropnp"])
        load_optimizer_state(optimizer, scheduler, ckpt, run_dir)
        run.restore_rng(ckpt, gen)
    ddp = DistributedDataParallel(model) if info.world_size > 1 else model
    objects = object_tensors(geoms, obj_ids, device)
    n_points = net.output_res**2

    run.write_config(
        config_to_dict(config),
        {
            "phase": phase,
            "dataset": str(dataset_dir),
            "init": None if init is None else str(init),
            "world_size": info.world_size,
        },
    )

    def payload(finished: bool = False) -> dict[str, Any]:
        return {
            "kind": ESTIMATOR,
            "config": config_to_dict(config),
            "phase": phase,
            "obj_ids": list(obj_ids),
            "model": model.state_dict(),
            "epropnp": epro.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "n_train_points": n_points,
            **run.state(gen),
            "finished": finished,
        }

    val_loader = DataLoader(val_subset, batch_size=max(pcfg.batch_size // info.world_size, 1), num_workers=0)
    with run.interrupts():
        stopped = "max_steps"
        model.train()
        for batch in run.batches(train_set, pcfg.batch_size, config.seed, config.num_workers):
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
            grad_norm = optimizer_step(loss, params, optimizer, scheduler, pcfg.optim.grad_clip)
            run.step_done(batch["roi_img"].shape[0])
            if run.is_log_step(pcfg.log_every):
                values = run.train_values(loss, terms, scheduler.get_last_lr()[0], grad_norm)
                if phase == 2:
                    values["eta"] = float(epro.mc_loss.normalizer)
                run.log(values)
            if run.step % pcfg.val_every == 0 or run.step == pcfg.max_steps:
                metrics = None
                if info.is_main:
                    metrics = validate(model, val_loader, phase, pcfg, objects, geoms, device, config)
                run.validated(metrics, "val/add_s_0.1d", "val/best_add_s_0.1d", payload)
                if pcfg.patience and run.bad_validations >= pcfg.patience:
                    stopped = "early_stop"
            elif run.step % pcfg.checkpoint_every == 0:
                run.checkpoint(payload())
            if stopped == "max_steps" and run.over_time(config.time_limit_min):
                stopped = "time_limit"
            if stopped != "max_steps":
                break
        run.finish(payload(finished=stopped != "time_limit"), stopped, "best_val_add_s_0.1d", phase=phase)
    return TrainResult(run_dir, run.step, stopped, run.best, run.images_per_s(), run.wait_fraction())
