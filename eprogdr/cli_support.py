"""What the ``eprogdr`` commands share: bad input in one red line, progress bars, the live training table.

Bad input (a missing file, a wrong option, an output that cannot be written) ends a command with exit
code 2 and ``error: <message>`` on stderr, not a traceback. The training commands show, on rank 0, a
progress bar and the latest metrics in a live table (in a terminal) or one line per log step.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from eprogdr.errors import InputError

EXIT_INPUT_ERROR = 2
R = TypeVar("R")


@contextmanager
def cli_errors(out: Path | None = None) -> Iterator[None]:
    """A command's body: an InputError it raises (and with ``out``, any OSError, as :func:`write_error`)
    is printed in red on stderr and ends the command with exit code 2."""
    try:
        yield
    except InputError as err:
        raise _exit(err) from None
    except OSError as err:
        if out is None:
            raise
        raise _exit(write_error(err, out)) from None


def _exit(err: InputError) -> typer.Exit:
    Console(stderr=True).print(
        f"error: {err}", style="bold red", markup=False, highlight=False, soft_wrap=True
    )
    return typer.Exit(code=EXIT_INPUT_ERROR)


def write_error(err: OSError, out: Path) -> InputError:
    """``err`` of writing ``out`` as bad input."""
    # An output path that cannot be written (parent is a file, no permission, disk full) is a bad
    # argument: report it like bad input instead of a traceback. Name the final path, not
    # err.filename, which is the atomic writer's temporary file.
    return InputError(f"cannot write the output ({err.strerror or err})", path=out)


def progress_bar(label: str, console: Console, *, disable: bool = False) -> Progress:
    """``label``, a bar, done/total and the elapsed time."""
    return Progress(
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=disable,
    )


def is_rank0() -> bool:
    # torchrun sets RANK in every process; only rank 0 shows progress and the result
    return int(os.environ.get("RANK", "0")) == 0


def train_with_live_table(
    train: Callable[[Callable[[int, int, dict[str, float]], None]], R],
    *,
    label: str,
    max_steps: int,
    shown: Sequence[str],
    val_key: str,
    describe_val: Callable[[dict[str, float]], str],
    console: Console,
    main: bool,
) -> R:
    """``train(on_log)`` with a progress bar and a live table of the metrics ``shown`` (rank 0, terminal).

    Outside a terminal, rank 0 prints a line per log step instead: ``describe_val(values)`` for a
    validation (values with ``val_key``), the loss and images per second otherwise.
    """
    progress = progress_bar(label, console)
    task = progress.add_task("train", total=max_steps)
    latest: dict[str, float] = {}

    def table() -> Table:
        t = Table(show_header=True, header_style="bold")
        t.add_column("metric")
        t.add_column("value", justify="right")
        for k in shown:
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
        elif main and val_key in values:
            console.print(f"step {step}/{total}: {describe_val(values)}", highlight=False)
        elif main:
            console.print(
                f"step {step}/{total}: loss {values['loss']:.4f} ({values['images_per_s']:.1f} img/s)",
                highlight=False,
            )

    if live is None:
        return train(on_log)
    with live:
        return train(on_log)
