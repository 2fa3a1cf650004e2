"""``eprogdr predict``: pose distributions for every image of a BOP split (and the modes as BOP19 results)."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.detections import read_detections_json
from eprogdr.bop.results import write_results_csv
from eprogdr.cli_support import cli_errors, progress_bar
from eprogdr.distribution import save_distributions
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output


def predict_command(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (models/ and the split)."),
    split: str = typer.Option("test", "--split", help="Split folder to estimate."),
    checkpoint: str = typer.Option(..., "--checkpoint", help="Estimator checkpoint file, or 'demo'."),
    detections: str = typer.Option(
        "gt", "--detections", help="'gt' (ground-truth boxes) or a detections JSON."
    ),
    out: Path = typer.Option(..., "--out", help="Distribution file to write (.npz)."),
    results: Path | None = typer.Option(
        None, "--results", help="Also write the modes as a BOP19 results CSV."
    ),
    depth: bool = typer.Option(
        False, "--depth/--no-depth", help="Refine translations with the depth images."
    ),
    num_samples: int = typer.Option(512, "--num-samples", help="AMIS samples per detection."),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if available)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing output files."),
) -> None:
    """Estimate a pose distribution for every detection of a BOP split."""
    # torch and timm: only when the command runs
    from eprogdr.estimator.dataset_predict import mean_ms_per_roi, predict_split
    from eprogdr.estimator.estimator import Estimator, EstimatorOptions

    console = Console()
    with cli_errors(out):
        det_path = None if detections == "gt" else Path(detections)
        inputs = {"--detections": det_path}
        check_output(out, inputs=inputs, dataset=dataset, overwrite=overwrite)
        if results is not None:
            check_output(results, inputs=inputs, dataset=dataset, overwrite=overwrite, arg="--results")
            if Path(results).absolute() == Path(out).absolute():
                raise InputError("is the same file as --out", path=results, field="--results")
        ds = BopDataset(dataset)
        dets = read_detections_json(det_path) if det_path is not None else None
        models = ds.models()
        est = Estimator.from_checkpoint(
            checkpoint, device=device, models=models, options=EstimatorOptions(num_samples=num_samples)
        )
        est.check_models(models, ds.models_dir)
        t0 = time.perf_counter()
        with progress_bar("predict", console, disable=not console.is_terminal) as progress:
            task = progress.add_task("images", total=None)
            pred = predict_split(
                est,
                ds,
                split,
                dets,
                use_depth=depth,
                on_image=lambda k, n: progress.update(task, completed=k, total=n),
            )
        save_distributions(out, pred.distributions)
        if results is not None:
            write_results_csv(results, pred.estimates)
    console.print(
        f"{len(pred.distributions)} distribution(s) from {len(pred.image_seconds)} image(s) in "
        f"{time.perf_counter() - t0:.1f} s ({mean_ms_per_roi(pred):.1f} ms per RoI) -> {out}"
        + (f"; results -> {results}" if results is not None else ""),
        markup=False,
        highlight=False,
    )
    if pred.invalid:
        console.print(
            f"{len(pred.invalid)} detection(s) gave no valid pose and were left out",
            style="yellow",
            markup=False,
            highlight=False,
        )


def export_command(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Training checkpoint (a run's best.pt)."),
    out: Path = typer.Option(..., "--out", help="Inference checkpoint to write (.pt)."),
    full_precision: bool = typer.Option(False, "--float32", help="Keep float32 weights (default float16)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
) -> None:
    """Write a weights-only inference checkpoint (no optimizer state; float16 weights by default)."""
    from eprogdr.estimator.estimator import export_checkpoint

    with cli_errors():
        check_output(out, inputs={"--checkpoint": checkpoint}, overwrite=overwrite)
        export_checkpoint(checkpoint, out, half=not full_precision)
    Console().print(f"{out} ({out.stat().st_size / 2**20:.1f} MiB)", markup=False, highlight=False)
