"""The run of a training loop, shared by ``eprogdr train`` and ``eprogdr train-detector``.

A run folder (rank 0 writes it) holds ``config.yaml`` (resolved), ``metrics.jsonl`` (one JSON object per
log and validation step), ``tb/`` (TensorBoard), ``last.pt`` (resumable), ``best.pt`` and
``summary.json``. :class:`TrainingRun` keeps what both loops count the same way — step, best validation
metric and validations without improvement, train seconds, images per second and the data-wait fraction —
feeds the batch stream from the run's step, and writes the logs and checkpoints; each trainer keeps its
own model, losses and validation.

The run folder follows the rules of every writer (``eprogdr.output_paths.check_output``: never inside a
dataset's ground truth, never a file, never holding an input). A resumed run sweeps the temporary files a
killed save left and keeps ``metrics.jsonl`` (and TensorBoard) up to its checkpoint's step, so no step is
logged twice. SIGTERM stops a run as SIGINT does (:func:`TrainingRun.interrupts`): a save in progress
removes its temporary file, and the caller gets a :class:`TrainingInterrupted` saying where the run
stopped; a run stopped or failed before its first checkpoint removes what it wrote, so the same command
starts it again.
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
import yaml
from torch.utils.data import DataLoader, Dataset

from eprogdr.atomic_io import atomic_write_text
from eprogdr.checkpoints.io import load_checkpoint, save_checkpoint
from eprogdr.config_io import OptimConfig, changed_fields
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output
from eprogdr.train.distributed import DistInfo, barrier
from eprogdr.train.sampler import GlobalBatchSampler
from eprogdr.train.schedule import lr_factor

OnLog = Callable[[int, int, dict[str, float]], None]
"""``on_log(step, max_steps, values)``: called on rank 0 at every log and validation step."""


BEFORE_CHECKPOINT = ("config.yaml", "metrics.jsonl", "tb")
"""What a run writes before its first checkpoint."""
RUN_FILES = (*BEFORE_CHECKPOINT, "last.pt", "best.pt", "summary.json")


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped a training run: ``signum``, the run folder, the step it reached and the
    step of its ``last.pt`` (None: no checkpoint yet, nothing kept). ``message`` says how to go on."""

    def __init__(self, signum: int, run_dir: Path, step: int, saved_step: int | None):
        self.signum, self.run_dir, self.step, self.saved_step = signum, run_dir, step, saved_step
        name = signal.Signals(signum).name
        if saved_step is None:
            self.message = (
                f"{name}: training stopped at step {step}, before its first checkpoint; nothing was kept "
                f"in {run_dir}: run the same command again to start over"
            )
        else:
            self.message = (
                f"{name}: training stopped at step {step}; {run_dir / 'last.pt'} holds step {saved_step}: "
                "run the same command with --resume to continue from there"
            )
        super().__init__(self.message)


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM while a run holds :meth:`TrainingRun.interrupts`."""

    signum = signal.SIGTERM


def is_temporary(path: Path) -> bool:
    """A temporary file of ``eprogdr.atomic_io`` for one of the run's files (``.last.pt.XXXX.tmp.pt``)."""
    return any(path.name.startswith(f".{f}.") and ".tmp" in path.name for f in (*RUN_FILES, "metrics.jsonl"))


def sweep_temporaries(run_dir: Path) -> list[Path]:
    """Remove the temporary files that an interrupted save left in ``run_dir``; the ones removed."""
    gone = []
    for p in sorted(run_dir.iterdir()) if run_dir.is_dir() else []:
        if p.is_file() and is_temporary(p):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            gone.append(p)
    return gone


def _never_checkpointed(run_dir: Path) -> bool:
    """``run_dir`` holds only what a run writes before its first checkpoint (and temporary files)."""
    entries = list(run_dir.iterdir())
    return bool(entries) and all(p.name in BEFORE_CHECKPOINT or is_temporary(p) for p in entries)


def _clear(run_dir: Path, names: tuple[str, ...] = BEFORE_CHECKPOINT) -> None:
    for name in names:
        p = run_dir / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists() or p.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    sweep_temporaries(run_dir)


def open_run_dir(
    run_dir: Path,
    resume: bool,
    *,
    dataset: str | Path | None = None,
    inputs: Mapping[str, str | Path | None] | None = None,
) -> dict[str, Any] | None:
    """``last.pt`` of the run to resume (None for a new run); InputError for a folder that does not fit:
    the ``--out`` rules of every writer (``check_output``: not in ``dataset``'s ground truth, not a file,
    not an input), a folder of another run without ``--resume``, ``--resume`` without ``last.pt``.
    A folder that holds only what a run writes before its first checkpoint (a run stopped before it)
    starts over; a resumed one loses the temporary files of a killed save."""
    check_output(run_dir, inputs=inputs, dataset=dataset, kind="folder", existing_folder_ok=True, arg="--out")
    if resume:
        if not (run_dir / "last.pt").is_file():
            raise InputError("--resume: no last.pt checkpoint in this run folder", path=run_dir)
        sweep_temporaries(run_dir)
        return load_checkpoint(run_dir / "last.pt")
    if run_dir.exists() and any(run_dir.iterdir()):
        if _never_checkpointed(run_dir):
            _clear(run_dir)
            return None
        raise InputError(
            "run folder exists and is not empty: pass --resume to continue it, or choose a new folder",
            path=run_dir,
            field="--out",
        )
    return None


def check_init_network(init_config: Any, network: Any, init: str | Path, section: str = "network") -> None:
    """Refuse an ``--init`` checkpoint whose network config (a mapping) differs from the run's
    ``network`` (a dataclass) in a field that shapes the weights; InputError naming the fields."""
    from eprogdr.config_io import config_to_dict

    theirs = init_config.get(section) if isinstance(init_config, Mapping) else None
    if not isinstance(theirs, Mapping):
        raise InputError(f"the checkpoint's config has no {section} section", path=init, field="--init")
    ours = config_to_dict(network)
    # the starting weights do not shape the network (the checkpoint's replace them)
    differ = [k for k in changed_fields({**ours, **theirs}, ours) if k.split(".")[0] != "pretrained"]
    if differ:
        shown = ", ".join(
            f"{section}.{k} (checkpoint {_get(theirs, k)!r}, config {_get(ours, k)!r})" for k in differ[:6]
        )
        raise InputError(
            f"the checkpoint's network differs from the config's in {shown}: give --config the network the "
            "checkpoint was trained with (its run folder's config.yaml), or start without --init",
            path=init,
            field="--init",
        )


def _get(mapping: Mapping[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        mapping = mapping.get(part) if isinstance(mapping, Mapping) else None
    return mapping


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


def truncate_metrics(path: Path, step: int) -> None:
    """Keep the lines of ``metrics.jsonl`` up to ``step`` (a resumed run logs the later ones again); a
    torn last line (a killed write) goes too."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step:
            keep.append(line)
    atomic_write_text(path, "".join(f"{x}\n" for x in keep))


class RunLogs:
    """Rank-0 metrics: JSON lines and TensorBoard (created lazily so other ranks write nothing).
    ``resumed_step``: a resumed run's checkpoint step; later lines and events of the stopped invocation
    are dropped."""

    def __init__(self, run_dir: Path, resumed_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        if resumed_step is not None:
            truncate_metrics(run_dir / "metrics.jsonl", resumed_step)
        self.jsonl = open(run_dir / "metrics.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        purge = None if resumed_step is None else resumed_step + 1
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=purge)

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


BACKBONE_GROUP = "backbone"
"""The key that marks the backbone's parameter groups (:func:`parameter_groups`)."""


def parameter_groups(model: torch.nn.Module, optim: OptimConfig) -> torch.nn.Module | list[dict[str, Any]]:
    """What :func:`create_optimizer` gets for ``model`` (a network with a ``backbone``).

    The module itself (timm's two weight-decay groups) when the backbone trains as the rest does; else
    timm's groups of the rest (first, so group 0's rate is the base one that the logs show) and of the
    backbone, at ``lr · backbone_lr_scale`` and marked :data:`BACKBONE_GROUP` for :func:`create_scheduler`.
    The module is kept for the plain case so that the runs' checkpoints before these options resume."""
    import timm.optim

    if optim.backbone_lr_scale == 1.0 and optim.backbone_freeze_steps == 0:
        return model
    backbone_ids = {id(p) for p in model.backbone.parameters()}
    head, backbone = [], []
    for g in timm.optim.param_groups_weight_decay(model, optim.weight_decay):
        ours = [p for p in g["params"] if id(p) not in backbone_ids]
        theirs = [p for p in g["params"] if id(p) in backbone_ids]
        if ours:
            head.append({**g, "params": ours})
        if theirs:
            backbone.append(
                {**g, "params": theirs, "lr": optim.lr * optim.backbone_lr_scale, BACKBONE_GROUP: True}
            )
    return head + backbone


def create_scheduler(
    optimizer: torch.optim.Optimizer, max_steps: int, optim: OptimConfig
) -> torch.optim.lr_scheduler.LambdaLR:
    """GDRNPP's flat-and-anneal factor (``eprogdr.train.schedule``) for every parameter group; the
    backbone's groups (:func:`parameter_groups`) stay at 0 for the first ``backbone_freeze_steps``."""

    def factor(backbone: bool) -> Callable[[int], float]:
        if backbone and optim.backbone_freeze_steps:
            return lambda s: 0.0 if s < optim.backbone_freeze_steps else lr_factor(s, max_steps, optim)
        return lambda s: lr_factor(s, max_steps, optim)

    lambdas = [factor(bool(g.get(BACKBONE_GROUP))) for g in optimizer.param_groups]
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambdas)


def load_optimizer_state(
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ckpt: Mapping[str, Any],
    run_dir: Path,
) -> None:
    """A resumed run's optimizer and scheduler state; InputError naming its ``last.pt`` where the state
    does not fit this run's parameter groups (a checkpoint of another version's grouping)."""
    try:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(
            f"--resume: the optimizer state does not fit this run's parameter groups ({e}); an earlier "
            "version wrote it: start a new run with --init from this checkpoint",
            path=run_dir / "last.pt",
        ) from None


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
        self.resumed = ckpt is not None
        if ckpt is not None:
            try:
                self.step, self.best = int(ckpt["step"]), float(ckpt["best"])
                self.bad_validations = int(ckpt["bad_validations"])
                self.seconds_before = float(ckpt["train_seconds"])
            except (KeyError, TypeError, ValueError, OverflowError) as e:
                raise InputError(
                    f"--resume: last.pt lacks the run's counters ({type(e).__name__}: {e})",
                    path=run_dir / "last.pt",
                ) from None
        self.saved_step: int | None = self.step if ckpt is not None else None
        self.created_dir = False
        self.logs: RunLogs | None = None
        self.compute_time, self.wait_time, self.n_images = 0.0, 0.0, 0
        self.t_start = self._t_wait = self._t0 = 0.0

    def write_config(self, config: dict[str, Any], resolved_for: dict[str, Any]) -> None:
        """Rank 0: create the run folder, write the resolved ``config.yaml`` and open the logs."""
        if not self.info.is_main:
            return
        self.created_dir = not self.run_dir.exists()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            self.run_dir / "config.yaml",
            yaml.safe_dump({**config, "resolved_for": resolved_for}, sort_keys=False),
        )
        self.logs = RunLogs(self.run_dir, self.step if self.resumed else None)

    @contextlib.contextmanager
    def interrupts(self) -> Iterator[None]:
        """The loop's body: SIGTERM raises in the main thread as SIGINT does, so that a checkpoint save in
        progress removes its temporary file; either becomes a :class:`TrainingInterrupted` saying where
        the run stopped. A new run stopped or failed before its first checkpoint removes what it wrote."""
        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGTERM) if main_thread else None

        def on_sigterm(signum, frame):
            raise Terminated()

        if main_thread:
            signal.signal(signal.SIGTERM, on_sigterm)
        try:
            yield
        except KeyboardInterrupt as e:
            self._forget_if_unsaved()
            signum = int(getattr(e, "signum", signal.SIGINT))
            raise TrainingInterrupted(signum, self.run_dir, self.step, self.saved_step) from None
        except BaseException:
            self._forget_if_unsaved()
            raise
        finally:
            if main_thread:
                signal.signal(signal.SIGTERM, previous)

    def _forget_if_unsaved(self) -> None:
        if self.logs is not None and self.saved_step is None:
            with contextlib.suppress(OSError):
                self.logs.close()
            self.logs = None
            _clear(self.run_dir)
            if self.created_dir:
                with contextlib.suppress(OSError):
                    self.run_dir.rmdir()

    def _save(self, name: str, state: dict[str, Any]) -> None:
        save_checkpoint(self.run_dir / name, state)
        if name == "last.pt":
            self.saved_step = int(state.get("step", self.step))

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
                self._save("best.pt", state)
            self._save("last.pt", state)

    def checkpoint(self, state: dict[str, Any]) -> None:
        """Rank 0: ``last.pt``."""
        if self.info.is_main:
            self._save("last.pt", state)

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
            self._save("last.pt", state)
            if not (self.run_dir / "best.pt").exists():
                self._save("best.pt", state)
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
