"""Training: both phases learn on a fixed batch, runs resume exactly, checkpoints are weights-only,
the batch stream shards like one process, and torchrun runs 2 CPU processes."""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import timm.optim
import torch
import yaml
from torch.utils.data import default_collate

from eprogdr.bop.dataset import BopDataset
from eprogdr.checkpoints.io import FORMAT, load_checkpoint, save_checkpoint
from eprogdr.data.object_geometry import object_geometries
from eprogdr.data.roi_dataset import RoiDataset
from eprogdr.errors import InputError
from eprogdr.estimator import Estimator
from eprogdr.net.model import EProGDR
from eprogdr.pnp.config import PnPConfig
from eprogdr.pnp.layer import EProPnP
from eprogdr.pnp.pose_vector import matrix_to_yvec
from eprogdr.pnp.solve import solve_pnp
from eprogdr.train.config import PHASE1_LOSSES, PHASE2_LOSSES, load_config
from eprogdr.train.losses import total_loss
from eprogdr.train.run import (
    BACKBONE_GROUP,
    RANGER,
    create_optimizer,
    create_scheduler,
    optimizer_step,
    parameter_groups,
)
from eprogdr.train.sampler import GlobalBatchSampler
from eprogdr.train.schedule import lr_factor
from eprogdr.train.trainer import NET_INPUTS, crop_bounds, object_tensors, set_trainable, train
from tests.network_fixtures import TINY_CONFIG


@pytest.fixture(scope="module")
def fixed_batch(tiny_train_dataset):
    cfg = load_config(TINY_CONFIG)
    ds = BopDataset(tiny_train_dataset)
    models = ds.models()
    obj_ids = tuple(sorted(models))
    geoms = object_geometries(models, num_model_points=100)
    rois = RoiDataset(
        ds,
        "train_pbr",
        obj_ids,
        models,
        geoms,
        cfg.data,
        cfg.network.input_res,
        cfg.network.output_res,
        train=False,
    )
    batch = default_collate([rois[i] for i in range(4)])
    return cfg, geoms, obj_ids, batch


def _overfit(fixed_batch, phase: int, steps: int = 12) -> list[float]:
    cfg, geoms, obj_ids, batch = fixed_batch
    torch.manual_seed(0)
    model = EProGDR(
        cfg.network,
        np.stack([geoms[o].bbox_min for o in obj_ids]),
        np.stack([geoms[o].bbox_size for o in obj_ids]),
    )
    set_trainable(model, phase)
    objects = object_tensors(geoms, obj_ids, torch.device("cpu"))
    epro = EProPnP()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        out = model(**{k: batch[k] for k in NET_INPUTS})
        pnp = None
        if phase == 2:
            pnp = epro(
                out.x3d,
                out.x2d,
                out.w2d,
                batch["K"],
                matrix_to_yvec(batch["T_cam_obj"]),
                scale=out.head.scale,
                bounds=crop_bounds(batch),
                generator=gen,
            )
        loss, _ = total_loss(PHASE1_LOSSES if phase == 1 else PHASE2_LOSSES, out, batch, objects, pnp)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.mark.parametrize("phase", [1, 2])
def test_a_few_steps_reduce_the_loss_on_a_fixed_batch(fixed_batch, phase):
    losses = _overfit(fixed_batch, phase)
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3]), losses


def _region_ce_after(fixed_batch, optimizer: str, head_init: str, steps: int) -> float:
    """Region cross-entropy on the fixed batch after ``steps`` phase-1 steps of ``optimizer`` (a timm name,
    built as the trainer builds it) from a head initialised ``head_init``."""
    cfg, geoms, obj_ids, batch = fixed_batch
    torch.manual_seed(0)
    net = dataclasses.replace(cfg.network, head_init=head_init)
    model = EProGDR(
        net, np.stack([geoms[o].bbox_min for o in obj_ids]), np.stack([geoms[o].bbox_size for o in obj_ids])
    )
    set_trainable(model, 1)
    objects = object_tensors(geoms, obj_ids, torch.device("cpu"))
    opt = create_optimizer(model, optimizer, lr=1e-3, weight_decay=0.01)
    for _ in range(steps):
        out = model(**{k: batch[k] for k in NET_INPUTS})
        loss, terms = total_loss(PHASE1_LOSSES, out, batch, objects)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
    return terms["region"]


def test_the_cpu_recipe_learns_where_gdrnpps_initialisation_and_ranger_stand_still(fixed_batch):
    # docs/training.md: RAdam's rectification and Lookahead keep the first steps' updates small, and
    # weights of std 0.001 in front of GroupNorm turn over at every Adam step; the region head (65-way
    # cross-entropy, ln 65 = 4.17 knowing nothing) shows it first.
    steps = 30
    gdrnpp = _region_ce_after(fixed_batch, RANGER, "gdrnpp", steps)
    recipe = _region_ce_after(fixed_batch, "adamw", "torch", steps)
    assert gdrnpp > 3.8, gdrnpp
    assert recipe < gdrnpp - 0.4, (recipe, gdrnpp)


def _state(path):
    ck = load_checkpoint(path)
    return ck["step"], ck["model"], ck["optimizer"]["state"]


def _four_steps():
    """The tiny config for 4 phase-1 steps with a checkpoint every 2 and no validation."""
    cfg = load_config(TINY_CONFIG)
    return dataclasses.replace(
        cfg, phase1=dataclasses.replace(cfg.phase1, max_steps=4, checkpoint_every=2, val_every=100)
    )


class _Killed(Exception):
    """Raised from ``on_log`` at step 3: the run dies with its ``last.pt`` at step 2."""


def _train_killed_at_step_3(cfg, dataset, run_dir) -> None:
    def kill_at_3(step, total, values):
        if step == 3:
            raise _Killed

    with pytest.raises(_Killed):
        train(cfg, dataset, 1, run_dir, on_log=kill_at_3)


def test_resume_after_a_kill_continues_at_the_same_step_with_the_same_state(tiny_train_dataset, tmp_path):
    cfg = _four_steps()
    train(cfg, tiny_train_dataset, 1, tmp_path / "straight")
    _train_killed_at_step_3(cfg, tiny_train_dataset, tmp_path / "killed")
    assert load_checkpoint(tmp_path / "killed" / "last.pt")["step"] == 2
    result = train(cfg, tiny_train_dataset, 1, tmp_path / "killed", resume=True)
    assert result.step == 4
    s_a, m_a, o_a = _state(tmp_path / "straight" / "last.pt")
    s_b, m_b, o_b = _state(tmp_path / "killed" / "last.pt")
    assert s_a == s_b == 4
    for k in m_a:
        assert torch.allclose(m_a[k].float(), m_b[k].float(), atol=1e-6), k
    assert o_a.keys() == o_b.keys()
    lines = (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()
    assert [yaml.safe_load(x)["step"] for x in lines if "loss" in x][-1] == 4


def test_resume_from_an_optimizer_state_of_other_parameter_groups_is_one_line(tiny_train_dataset, tmp_path):
    cfg = _four_steps()
    _train_killed_at_step_3(cfg, tiny_train_dataset, tmp_path / "run")
    last = tmp_path / "run" / "last.pt"
    ck = load_checkpoint(last)
    # one group where this version makes two: an optimizer state of an earlier grouping
    ck["optimizer"]["param_groups"] = ck["optimizer"]["param_groups"][:1]
    save_checkpoint(last, ck)
    with pytest.raises(InputError) as e:
        train(cfg, tiny_train_dataset, 1, tmp_path / "run", resume=True)
    msg = str(e.value)
    assert msg.startswith(f"{last}: --resume: the optimizer state does not fit") and "\n" not in msg, msg


def test_phase_2_trains_and_validates_under_the_configs_huber_threshold_and_ships_it(
    tiny_train_dataset, tiny_checkpoints, tmp_path, monkeypatch
):
    import eprogdr.train.trainer as trainer

    cfg = load_config(TINY_CONFIG)
    cfg = dataclasses.replace(
        cfg,
        pnp=PnPConfig(relative_delta=0.4),
        phase2=dataclasses.replace(cfg.phase2, max_steps=2, val_every=2, checkpoint_every=2),
    )
    layers, solves = [], []

    class SpyEProPnP(EProPnP):
        def __init__(self, options):
            layers.append(options)
            super().__init__(options)

    def spy_solve_pnp(*args, options=None, **kwargs):
        solves.append(options)
        return solve_pnp(*args, options=options, **kwargs)

    monkeypatch.setattr(trainer, "EProPnP", SpyEProPnP)
    monkeypatch.setattr(trainer, "solve_pnp", spy_solve_pnp)
    train(cfg, tiny_train_dataset, 2, tmp_path / "run", init=tiny_checkpoints["phase1"])
    # the training forward (its LM, RSLM and AMIS share o.lm's threshold) and its inference settings
    assert [(o.lm.relative_delta, o.inference.solver.lm.relative_delta) for o in layers] == [(0.4, 0.4)]
    assert solves and {o.lm.relative_delta for o in solves} == {0.4}  # the validation's EPro-PnP mode
    est = Estimator.from_checkpoint(tmp_path / "run" / "last.pt", device="cpu")
    assert est.pnp == PnPConfig(relative_delta=0.4) and est.solver.lm.relative_delta == 0.4
    assert load_config(TINY_CONFIG).pnp == PnPConfig()  # EPro-PnP's 0.1 unless a config says otherwise


def test_run_folders_are_not_overwritten_and_resume_needs_a_checkpoint(tiny_train_dataset, tmp_path):
    cfg = load_config(TINY_CONFIG)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty: pass --resume"):
        train(cfg, tiny_train_dataset, 1, tmp_path / "busy")
    with pytest.raises(InputError, match="no last.pt"):
        train(cfg, tiny_train_dataset, 1, tmp_path / "fresh", resume=True)
    with pytest.raises(InputError, match="pass --init"):
        train(cfg, tiny_train_dataset, 2, tmp_path / "p2")


def test_a_checkpoint_holding_a_pickled_object_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "version": 1, "payload": argparse.Namespace(cmd="rm -rf ~")}, path)
    with pytest.raises(
        InputError, match=r"evil.pt: refused: the file holds a pickled Python object \(argparse.Namespace\)"
    ):
        load_checkpoint(path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pt: not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    save_checkpoint(tmp_path / "ok.pt", {"w": torch.ones(2)})
    assert torch.equal(load_checkpoint(tmp_path / "ok.pt")["w"], torch.ones(2))


def test_config_files_name_the_bad_option(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("phase2:\n  optim: {lrr: 1}\n")
    with pytest.raises(InputError, match=r"c.yaml: phase2.optim: unknown option\(s\) \['lrr'\]"):
        load_config(p)
    p.write_text("network: {input_res: 100}\n")
    with pytest.raises(InputError, match="network.input_res: expected a multiple of 32"):
        load_config(p)
    p.write_text("precision: float16\n")
    with pytest.raises(InputError, match=r"c.yaml: precision: expected one of \['float32', 'bfloat16'\]"):
        load_config(p)


def test_two_processes_see_the_global_batches_of_one():
    one = list(GlobalBatchSampler(10, 4, 0, 1, seed=3, max_steps=6))
    r0 = list(GlobalBatchSampler(10, 4, 0, 2, seed=3, max_steps=6))
    r1 = list(GlobalBatchSampler(10, 4, 1, 2, seed=3, max_steps=6))
    for full, a, b in zip(one, r0, r1, strict=True):
        assert sorted(a + b) == sorted(full) and not set(a) & set(b)
    resumed = list(GlobalBatchSampler(10, 4, 0, 1, seed=3, start_step=4, max_steps=6))
    assert resumed == one[4:]


def test_schedule_warms_up_stays_flat_then_anneals():
    from eprogdr.train.config import OptimConfig

    o = OptimConfig(warmup_steps=10, warmup_factor=0.001, anneal_point=0.5)
    assert lr_factor(0, 100, o) == pytest.approx(0.001)
    assert lr_factor(10, 100, o) == lr_factor(49, 100, o) == 1.0
    assert lr_factor(75, 100, o) == pytest.approx(0.5)
    assert lr_factor(100, 100, o) == pytest.approx(0.0)


def test_the_backbone_trains_at_its_own_rate_and_can_wait_for_the_head(fixed_batch):
    from eprogdr.train.config import OptimConfig

    cfg, geoms, obj_ids, batch = fixed_batch
    torch.manual_seed(0)
    model = EProGDR(
        cfg.network,
        np.stack([geoms[o].bbox_min for o in obj_ids]),
        np.stack([geoms[o].bbox_size for o in obj_ids]),
    )
    set_trainable(model, 1)
    assert parameter_groups(model, OptimConfig()) is model  # timm's own grouping of the module
    o = OptimConfig(lr=1e-3, warmup_steps=0, backbone_lr_scale=0.1, backbone_freeze_steps=2)
    groups = parameter_groups(model, o)
    # every trainable parameter once, with the weight decay timm gives it in the whole module
    timm_groups = timm.optim.param_groups_weight_decay(model, 0.01)
    timm_wd = {id(p): g["weight_decay"] for g in timm_groups for p in g["params"]}
    ours = {id(p): g for g in groups for p in g["params"]}
    assert sum(len(g["params"]) for g in groups) == len(ours) == len(timm_wd)
    assert all(ours[i]["weight_decay"] == wd for i, wd in timm_wd.items())
    backbone = {id(p) for p in model.backbone.parameters()}
    assert {i for i, g in ours.items() if g.get(BACKBONE_GROUP)} == backbone
    assert not groups[0].get(BACKBONE_GROUP)  # group 0, the one the logs show, is the head's

    opt = create_optimizer(groups, "adamw", o.lr, o.weight_decay)
    sched = create_scheduler(opt, 10, o)
    objects = object_tensors(geoms, obj_ids, torch.device("cpu"))
    before = [p.detach().clone() for p in model.backbone.parameters()]
    changed = []
    for _ in range(3):
        loss, _ = total_loss(PHASE1_LOSSES, model(**{k: batch[k] for k in NET_INPUTS}), batch, objects)
        optimizer_step(loss, [p for p in model.parameters() if p.requires_grad], opt, sched, 10.0)
        moved = any(not torch.equal(a, b) for a, b in zip(before, model.backbone.parameters(), strict=True))
        changed.append(moved)
    assert changed == [False, False, True]  # frozen for the first two steps only
    lrs = {bool(g.get(BACKBONE_GROUP)): g["lr"] for g in opt.param_groups}
    assert lrs[True] == pytest.approx(0.1 * lrs[False]) and lrs[False] > 0


@pytest.mark.slow
def test_torchrun_trains_with_two_cpu_processes(tiny_train_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "eprogdr.cli",
        "train",
        "--config",
        str(TINY_CONFIG),
        "--dataset",
        str(tiny_train_dataset),
        "--phase",
        "1",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ck = load_checkpoint(out / "last.pt")
    assert ck["step"] == 4 and len(ck["rng"]) == 2
    summary = yaml.safe_load((out / "summary.json").read_text())
    assert summary["world_size"] == 2
    assert len((out / "metrics.jsonl").read_text().splitlines()) >= 4  # rank 0 alone writes the log


@pytest.mark.slow
def test_the_documented_training_script_runs_on_the_tiny_config(tiny_train_dataset, tmp_path):
    from eprogdr.estimator import Estimator

    script = TINY_CONFIG.parents[1] / "examples" / "train_estimator.sh"
    out = tmp_path / "model.pt"
    # the demo model's recipe: a second phase-1 cycle (FINETUNE_CONFIG) from the first, then phase 2
    args = [str(TINY_CONFIG), str(tiny_train_dataset), str(tmp_path / "run"), str(out), str(TINY_CONFIG)]
    proc = subprocess.run(["bash", str(script), *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    lineage = [yaml.safe_load((tmp_path / "run" / p / "config.yaml").read_text())["resolved_for"]["init"]
               for p in ("phase1", "phase1b", "phase2")]
    assert lineage == [None, str(tmp_path / "run" / "phase1" / "last.pt"),
                       str(tmp_path / "run" / "phase1b" / "last.pt")]
    est = Estimator.from_checkpoint(out, device="cpu")
    assert est.obj_ids == (1, 3, 5, 6)
    ck = load_checkpoint(out)
    assert "optimizer" not in ck and all(v.dtype == torch.float16 for v in ck["model"].values()
                                         if v.is_floating_point())
