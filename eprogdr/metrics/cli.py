"""Command functions ``eprogdr eval`` and ``eprogdr gt-results`` (registered in ``eprogdr.cli``).

Bad input (a missing file, an unknown object, an image outside the split) is reported in red
with exit code 2 and no traceback.
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.results import read_results_csv, write_results_csv
from eprogdr.cli_support import cli_errors, write_error
from eprogdr.metrics.evaluate import evaluate, ground_truth_estimates, scores_table, write_scores_json
from eprogdr.output_paths import check_output


def eval_command(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (with models/, <split>/)."),
    split: str = typer.Option("test", "--split", help="Split folder to evaluate on."),
    results: Path = typer.Option(..., "--results", help="BOP19 results CSV."),
    out: Path | None = typer.Option(None, "--out", help="Write the scores as JSON here."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file.", metavar=""),
) -> None:
    """Score a BOP19 results CSV: AR (VSD, MSSD, MSPD) and ADD(-S) 0.1d, per object and overall."""
    console = Console()
    with cli_errors():
        if out is not None:
            check_output(out, inputs={"--results": results}, dataset=dataset, overwrite=overwrite)
        ds = BopDataset(dataset)
        estimates = read_results_csv(results)
        scores = evaluate(ds, split, estimates, progress=console.is_terminal, results_path=results)
        console.print(scores_table(scores))
        if out is not None:
            try:
                write_scores_json(out, scores)
            except OSError as err:
                raise write_error(err, out) from None
            console.print(f"scores written to {out}", markup=False, highlight=False)


def gt_results_command(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder."),
    split: str = typer.Option("test", "--split", help="Split folder whose ground truth to write."),
    out: Path = typer.Option(..., "--out", help="Results CSV to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file.", metavar=""),
) -> None:
    """Write the ground truth of a split's targets as a BOP19 results CSV (score 1, time -1)."""
    with cli_errors():
        check_output(out, dataset=dataset, overwrite=overwrite)
        estimates = ground_truth_estimates(BopDataset(dataset), split)
        try:
            write_results_csv(out, estimates)
        except OSError as err:
            raise write_error(err, out) from None
    Console().print(f"{len(estimates)} ground-truth poses written to {out}", markup=False, highlight=False)
