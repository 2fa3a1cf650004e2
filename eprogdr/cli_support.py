"""What the ``eprogdr`` commands share: bad input in one red line, progress bars, the live training table.

Bad input (a missing file, a wrong option, an output that cannot be written) ends a command with exit
code 2 and ``error: <message>`` on stderr, not a traceback. The training commands show, on rank 0, a
progress bar and the latest metrics in a live table (in a terminal) or one line per log step; stopped by
SIGINT or SIGTERM they exit 130 or 143 with one line saying where they stopped and how to go on
(:func:`interrupted_exit`).
"""

from __future__ import annotations

import os
import signal
import time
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
EXIT_SIGNAL_BASE = 128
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


def parse_ids(text: str, field: str) -> tuple[int, ...]:
    """Comma-separated integer ids (``"1,3,6"``); InputError naming the option ``field``."""
    return _parse_list(text, field, int, "integer ids like '1,3,6'", "id")


def parse_numbers(text: str, field: str) -> tuple[float, ...]:
    """Comma-separated numbers (``"0.3,0.5,1"``); InputError naming the option ``field``."""
    return _parse_list(text, field, float, "numbers like '0.3,0.5,1'", "number")


def _parse_list(text: str, field: str, convert: Callable[[str], R], what: str, one: str) -> tuple[R, ...]:
    try:
        values = tuple(convert(p) for p in text.replace(" ", "").split(",") if p)
    except ValueError:
        raise InputError(f"expected comma-separated {what}, got {text!r}", field=field) from None
    if not values:
        raise InputError(f"expected at least one {one}, got {text!r}", field=field)
    return values


def _exit(err: InputError) -> typer.Exit:
    Console(stderr=True).print(
        f"error: {err}", style="bold red", markup=False, highlight=False, soft_wrap=True
    )
    return typer.Exit(code=EXIT_INPUT_ERROR)


def write_error(err: OSError, out: Path) -> InputError:
    """``err`` of writing ``out`` (a file, or a folder of outputs) as bad input."""
    # An output path that cannot be written (parent is a file, no permission, disk full) is a bad
    # argument: report it like bad input instead of a traceback. Name the final path: a file in the
    # output folder (a run's last.pt), never the atomic writer's temporary file.
    path = Path(out)
    if err.filename is not None:
        failed = Path(os.fsdecode(err.filename))
        if ".tmp" not in failed.name and path.absolute() in failed.absolute().parents:
            path = failed
    return InputError(f"cannot write the output ({err.strerror or err})", path=path)


def interrupted_exit(err: KeyboardInterrupt) -> typer.Exit:
    """A command stopped by SIGINT or SIGTERM: its one line (``err.message`` where the error says where it
    stopped) on stderr and exit code 128 + the signal (130, 143)."""
    signum = int(getattr(err, "signum", signal.SIGINT))
    message = getattr(err, "message", None) or f"{signal.Signals(signum).name}: stopped"
    Console(stderr=True).print(message, style="bold yellow", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(code=EXIT_SIGNAL_BASE + signum)


def _duration(seconds: float) -> str:
    """``42 s``, ``12 min``, ``3.5 h``."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def version_option(name: str, version: str):
    """A ``--version`` option for an app's callback: prints ``NAME VERSION`` and exits."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{name} {version}")
            raise typer.Exit()

    return typer.Option(
        False, "--version", callback=show, is_eager=True, help="Print the version and exit.", metavar=""
    )


def deprecated(old: str, new: str) -> None:
    """Say on stderr that option ``old`` is spelled ``new`` now (the old spelling works one more
    release)."""
    Console(stderr=True).print(
        f"note: {old} is deprecated, use {new} ({old} goes in the next release)",
        style="yellow",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )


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

    started: list[tuple[float, int]] = []  # (time, step) of the first log line: the ETA's origin

    def on_log(step: int, total: int, values: dict[str, float]) -> None:
        latest.update(values)
        progress.update(task, completed=step)
        if live is not None:
            live.update(Group(progress, table()))
            return
        if not main:
            return
        # Outside a terminal (a log file, a pipe): one line per log step with its share and an ETA.
        now = time.monotonic()
        if not started:
            started.append((now, step))
        t0, s0 = started[0]
        head = f"step {step}/{total} ({100.0 * step / max(total, 1):.0f} %"
        if step > s0:
            head += f", ETA {_duration((now - t0) / (step - s0) * (total - step))}"
        head += ")"
        if val_key in values:
            console.print(f"{head}: {describe_val(values)}", highlight=False)
        else:
            console.print(
                f"{head}: loss {values['loss']:.4f} ({values['images_per_s']:.1f} img/s)", highlight=False
            )

    if live is None:
        return train(on_log)
    with live:
        return train(on_log)
