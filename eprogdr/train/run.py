"""The run of a training loop, shared by ``eprogdr train`` and ``eprogdr train-detector``.

A run folder (rank 0 writes it) holds ``config.yaml`` (resolved), ``metrics.jsonl`` (one JSON object per
log and validation step), ``tb/`` (TensorBoard), ``last.pt`` (resumable), ``best.pt`` and
``summary.json``. :class:`TrainingRun` keeps what both loops count the same way — step, best validation
metric and validations without improvement, train seconds, images per second and the data-wait fraction —
feeds the batch stream from the run's step, and writes the logs and checkpoints; each trainer keeps its
own model, losses and validation.
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import yaml
from torch.utils.data import DataLoader, Dataset

from eprogdr.atomic_io import atomic_write_text
from eprogdr.errors import InputError
from eprogdr.train.checkpoint import load_checkpoint, save_checkpoint
from eprogdr.train.distributed import DistInfo, barrier
from eprogdr.train.sampler import GlobalBatchSampler

OnLog = Callable[[int, int, dict[str, float]], None]
"""``on_log(step, max_steps, values)``: called on rank 0 at every log and validation step."""


def open_run_dir(run_dir: Path, resume: bool) -> dict[str, Any] | None:
    """``last.pt`` of the run to resume (None for a new run); InputError for a folder that does not fit."""
    if resume:
        if not (run_dir / "last.pt").is_file():
            raise InputError("--resume: no last.pt checkpoint in this run folder", path=run_dir)
        return load_checkpoint(run_dir / "last.pt")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise InputError(
            "run folder exists and is not empty: pass --resume to continue it, or choose a new folder",
            path=run_dir,
        )
    return None


def to_device(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def rng_state(gen: torch.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "generator": gen.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any], gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["generator"])
    random.setstate(_tuples(state["python"]))


def _tuples(x):
    # the weights-only unpickler gives Python's RNG state back with lists where random.setstate wants tuples
    return tuple(_tuples(v) for v in x) if isinstance(x, list | tuple) else x


class RunLogs:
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


RANGER = "lookahead_radamw"
"""GDRNPP's optimizer, Ranger (timm: RAdam with decoupled weight decay + Lookahead)."""


def create_optimizer(
    params, name: str, lr: float, weight_decay: float, field: str = "optimizer"
) -> torch.optim.Optimizer:
    """``timm.optim.create_optimizer_v2`` of ``params`` (a module: timm keeps weight decay off its norms,
    biases and layer scales), with GDRNPP's betas (0.95, 0.999) and eps 1e-5 for Ranger and timm's
    defaults otherwise; InputError naming ``field`` for a name timm does not know."""
    import timm.optim

    extra = {"betas": (0.95, 0.999), "eps": 1e-5} if name == RANGER else {}
    try:
        return timm.optim.create_optimizer_v2(params, name, lr=lr, weight_decay=weight_decay, **extra)
    except (AssertionError, ValueError, KeyError) as e:
        raise InputError(f"timm has no optimizer {name!r} ({e})", field=field) from None


def optimizer_step(
    loss: torch.Tensor,
    params: list[torch.nn.Parameter],
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    grad_clip: float,
) -> torch.Tensor:
    """Backward, gradient clipping and one step; the gradient norm (before clipping)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    # a non-finite gradient (a bad batch) skips the update; the schedule still advances with the step
    if torch.isfinite(grad_norm):
        optimizer.step()
    scheduler.step()
    return grad_norm


class TrainingRun:
    """One invocation of a training loop: its counters, its run folder (rank 0) and its checkpoints.

    A resumed run (``ckpt``: its ``last.pt``) continues the step, the best metric, the validations without
    improvement and the train seconds. The loop takes its batches from :meth:`batches` and calls
    :meth:`step_done` after the optimizer step: the time in between is compute, the rest (loading,
    logging, validation, checkpoints) data wait.
    """

    def __init__(
        self,
        run_dir: Path,
        info: DistInfo,
        max_steps: int,
        on_log: OnLog | None,
        ckpt: dict[str, Any] | None = None,
    ):
        self.run_dir, self.info, self.max_steps, self.on_log = run_dir, info, max_steps, on_log
        self.step, self.best, self.bad_validations, self.seconds_before = 0, -1.0, 0, 0.0
        if ckpt is not None:
            self.step, self.best = int(ckpt["step"]), float(ckpt["best"])
            self.bad_validations = int(ckpt["bad_validations"])
            self.seconds_before = float(ckpt["train_seconds"])
        self.logs: RunLogs | None = None
        self.compute_time, self.wait_time, self.n_images = 0.0, 0.0, 0
        self.t_start = self._t_wait = self._t0 = 0.0

    def write_config(self, config: dict[str, Any], resolved_for: dict[str, Any]) -> None:
        """Rank 0: create the run folder, write the resolved ``config.yaml`` and open the logs."""
        if not self.info.is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            self.run_dir / "config.yaml",
            yaml.safe_dump({**config, "resolved_for": resolved_for}, sort_keys=False),
        )
        self.logs = RunLogs(self.run_dir)

    # ----------------------------------------------------------------------------------- batches, timing

    def batches(
        self, dataset: Dataset, batch_size: int, seed: int, num_workers: int
    ) -> Iterator[dict[str, torch.Tensor]]:
        """This rank's share of the global batches (``batch_size`` in all) from the run's step to
        ``max_steps``, on the device: one process with batch B and W processes with B / W see the same
        batches. The loop's clock starts with the first and stops at :meth:`step_done`."""
        sampler = GlobalBatchSampler(
            len(dataset),
            batch_size,
            self.info.rank,
            self.info.world_size,
            seed,
            start_step=self.step,
            max_steps=self.max_steps,
        )
        loader = DataLoader(
            dataset,
            batch_sampler=sampler,
            num_workers=num_workers,
            pin_memory=self.info.device.type == "cuda",
        )
        self.t_start = time.time()
        self._t_wait = time.perf_counter()
        for batch in loader:
            self._t0 = time.perf_counter()
            self.wait_time += self._t0 - self._t_wait
            yield to_device(batch, self.info.device)

    def step_done(self, images: int) -> None:
        self.step += 1
        self.n_images += images
        self._t_wait = time.perf_counter()
        self.compute_time += self._t_wait - self._t0

    def images_per_s(self) -> float:
        return self.n_images * self.info.world_size / max(self.compute_time + self.wait_time, 1e-9)

    def wait_fraction(self) -> float:
        return self.wait_time / max(self.wait_time + self.compute_time, 1e-9)

    def train_seconds(self) -> float:
        """Over every invocation of the run (a resumed one adds to its checkpoint's)."""
        return self.seconds_before + time.time() - self.t_start

    def over_time(self, limit_min: float) -> bool:
        """This invocation has trained longer than ``limit_min`` minutes (0: no limit)."""
        return bool(limit_min) and time.time() - self.t_start > 60 * limit_min

    # ------------------------------------------------------------------------------------------ steps

    def is_log_step(self, log_every: int) -> bool:
        return self.info.is_main and (self.step % log_every == 0 or self.step == self.max_steps)

    def train_values(
        self, loss: torch.Tensor, terms: dict[str, float], lr: float, grad_norm: torch.Tensor
    ) -> dict[str, float]:
        """The metrics of a log step."""
        return {
            "loss": float(loss.detach()),
            **{f"loss/{k}": v for k, v in terms.items()},
            "lr": lr,
            "grad_norm": float(grad_norm),
            "images_per_s": self.images_per_s(),
            "data_wait_fraction": self.wait_fraction(),
        }

    def log(self, values: dict[str, float]) -> None:
        """Rank 0: ``values`` at this step into the logs and to ``on_log``."""
        self.logs.write(self.step, values)
        if self.on_log is not None:
            self.on_log(self.step, self.max_steps, values)

    def validated(
        self,
        metrics: dict[str, float] | None,
        key: str,
        best_key: str,
        payload: Callable[[], dict[str, Any]],
    ) -> None:
        """Every rank, after a validation (``metrics``: rank 0's, None elsewhere): the best ``metrics[key]``
        and the validations without improvement, logged with ``best_key``; ``last.pt``, and ``best.pt``
        when it improved."""
        improved = False
        if self.info.is_main:
            metric = metrics[key]
            improved = metric > self.best
            if improved:
                self.best, self.bad_validations = metric, 0
            else:
                self.bad_validations += 1
            metrics[best_key] = self.best
            self.log(metrics)
        # only rank 0 validated: the others take its counters, so that every process stops at the same step
        flags = torch.tensor(
            [self.best, float(self.bad_validations), float(improved)], device=self.info.device
        )
        if self.info.world_size > 1:
            torch.distributed.broadcast(flags, 0)
        self.best, self.bad_validations, improved = float(flags[0]), int(flags[1]), bool(flags[2])
        state = payload()  # on every rank: it gathers the RNG states
        if self.info.is_main:
            if improved:
                save_checkpoint(self.run_dir / "best.pt", state)
            save_checkpoint(self.run_dir / "last.pt", state)

    def checkpoint(self, state: dict[str, Any]) -> None:
        """Rank 0: ``last.pt``."""
        if self.info.is_main:
            save_checkpoint(self.run_dir / "last.pt", state)

    def state(self, gen: torch.Generator) -> dict[str, Any]:
        """The checkpoint fields of the loop's counters, with every rank's RNG state (a collective)."""
        states = [rng_state(gen)]
        if self.info.world_size > 1:
            gathered: list[Any] = [None] * self.info.world_size
            torch.distributed.all_gather_object(gathered, states[0])
            states = gathered
        return {
            "step": self.step,
            "best": self.best,
            "bad_validations": self.bad_validations,
            "rng": states,
            "train_seconds": self.train_seconds(),
            "train_images_per_s": self.images_per_s(),
        }

    def restore_rng(self, ckpt: dict[str, Any], gen: torch.Generator) -> None:
        """This rank's RNG state from a checkpoint (rank 0's when it was saved by fewer processes)."""
        states = ckpt["rng"]
        set_rng_state(states[self.info.rank] if self.info.rank < len(states) else states[0], gen)

    def finish(self, state: dict[str, Any], stopped: str, best_name: str, **first: Any) -> None:
        """Rank 0: the last ``last.pt`` (and ``best.pt`` if no validation wrote one) and ``summary.json``
        (``first``, then the step, how it stopped, the best metric as ``best_name`` and the timing); then
        every rank waits for it."""
        if self.info.is_main:
            save_checkpoint(self.run_dir / "last.pt", state)
            if not (self.run_dir / "best.pt").exists():
                save_checkpoint(self.run_dir / "best.pt", state)
            summary = {
                **first,
                "step": self.step,
                "stopped": stopped,
                best_name: self.best,
                "train_images_per_s": self.images_per_s(),
                "data_wait_fraction": self.wait_fraction(),
                "train_seconds": self.train_seconds(),
                "world_size": self.info.world_size,
            }
            atomic_write_text(self.run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
            self.logs.close()
        barrier(self.info)
