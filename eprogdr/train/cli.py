"""``eprogdr train``: one training phase with a progress bar and a live loss table (rank 0 only)."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from eprogdr.errors import InputError
from eprogdr.train.config import TrainConfig, load_config

_SHOWN = (
    "loss",
    "loss/coord",
    "loss/mask_visib",
    "loss/region",
    "loss/point_matching",
    "loss/kl",
    "loss/rotation",
    "loss/translation",
    "images_per_s",
    "val/add_s_0.1d",
    "val/best_add_s_0.1d",
)


def _fail(err: InputError) -> typer.Exit:
    Console(stderr=True).print(
        f"error: {err}", style="bold red", markup=False, highlight=False, soft_wrap=True
    )
    return typer.Exit(code=2)


def train_command(
    config: Path | None = typer.Option(
        None, "--config", help="YAML/JSON training config (default: published)."
    ),
    dataset: Path = typer.Option(
        ..., "--dataset", help="BOP dataset folder with models/ and the train split."
    ),
    phase: int = typer.Option(
        ..., "--phase", help="1: GDRNPP with Patch-PnP; 2: EPro-PnP from a phase-1 --init."
    ),
    out: Path = typer.Option(..., "--out", help="Run folder (config, metrics, TensorBoard, checkpoints)."),
    init: Path | None = typer.Option(
        None, "--init", help="Checkpoint to start from (phase 2: the phase-1 run's best.pt)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt."),
) -> None:
    """Train EPRO-GDR on a BOP training split (single process, or under torchrun)."""
    from eprogdr.train.trainer import train  # torch and timm: only when the command runs

    main = int(os.environ.get("RANK", "0")) == 0
    console = Console()
    try:
        if phase not in (1, 2):
            raise InputError(f"expected 1 or 2, got {phase}", field="--phase")
        cfg = load_config(config) if config is not None else TrainConfig()
        progress = Progress(
            TextColumn(f"phase {phase}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
        )
        task = progress.add_task("train", total=cfg.phase(phase).max_steps)
        latest: dict[str, float] = {}

        def table() -> Table:
            t = Table(show_header=True, header_style="bold")
            t.add_column("metric")
            t.add_column("value", justify="right")
            for k in _SHOWN:
                if k in latest:
                    t.add_row(k, f"{latest[k]:.4g}")
            return t

        live = (
            Live(Group(progress, table()), console=console, refresh_per_second=2, transient=False)
            if main and console.is_terminal
            else None
        )

        def on_log(step: int, total: int, values: dict[str, float]) -> None:
            latest.update(values)
            progress.update(task, completed=step)
            if live is not None:
                live.update(Group(progress, table()))
            elif main and "val/add_s_0.1d" in values:
                console.print(
                    f"step {step}/{total}: val ADD(-S) 0.1d {values['val/add_s_0.1d']:.3f}", highlight=False
                )
            elif main:
                console.print(
                    f"step {step}/{total}: loss {values['loss']:.4f} ({values['images_per_s']:.1f} img/s)",
                    highlight=False,
                )

        if live is not None:
            with live:
                result = train(cfg, dataset, phase, out, init=init, resume=resume, on_log=on_log)
        else:
            result = train(cfg, dataset, phase, out, init=init, resume=resume, on_log=on_log)
    except InputError as err:
        raise _fail(err) from None
    if main:
        console.print(
            f"phase {phase}: stopped at step {result.step} ({result.stopped}); best validation "
            f"ADD(-S) 0.1d {result.best_metric:.3f}; {result.train_images_per_s:.1f} images/s; "
            f"run in {result.run_dir}",
            highlight=False,
            markup=False,
        )
