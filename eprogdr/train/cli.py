"""``eprogdr train``: one training phase with a progress bar and a live loss table (rank 0 only)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from eprogdr.cli_support import cli_errors, interrupted_exit, is_rank0, train_with_live_table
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
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out from its last.pt.", metavar=""
    ),
) -> None:
    """Train EPRO-GDR on a BOP training split (single process, or under torchrun)."""
    from eprogdr.train.trainer import train  # torch and timm: only when the command runs

    main = is_rank0()
    console = Console()
    try:
        with cli_errors(out):
            if phase not in (1, 2):
                raise InputError(f"expected 1 or 2, got {phase}", field="--phase")
            cfg = load_config(config) if config is not None else TrainConfig()
            result = train_with_live_table(
                lambda on_log: train(cfg, dataset, phase, out, init=init, resume=resume, on_log=on_log),
                label=f"phase {phase}",
                max_steps=cfg.phase(phase).max_steps,
                shown=_SHOWN,
                val_key="val/add_s_0.1d",
                describe_val=lambda v: f"val ADD(-S) 0.1d {v['val/add_s_0.1d']:.3f}",
                console=console,
                main=main,
            )
    except KeyboardInterrupt as e:  # SIGINT, and SIGTERM during the loop
        raise interrupted_exit(e) from None
    if main:
        console.print(
            f"phase {phase}: stopped at step {result.step} ({result.stopped}); best validation "
            f"ADD(-S) 0.1d {result.best_metric:.3f}; {result.train_images_per_s:.1f} images/s; "
            f"run in {result.run_dir}",
            highlight=False,
            markup=False,
        )
