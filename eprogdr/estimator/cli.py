"""``eprogdr predict``: pose distributions for every image of a BOP split (and the modes as BOP19 results)."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.detections import read_detections_json
from eprogdr.bop.results import write_results_csv
from eprogdr.cli_support import cli_errors, deprecated, parse_ids, parse_numbers, progress_bar
from eprogdr.distribution import save_distributions
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output


def predict_command(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (models/ and the split)."),
    split: str = typer.Option("test", "--split", help="Split folder to estimate."),
    estimator: str | None = typer.Option(None, "--estimator", help="Estimator checkpoint file, or 'demo'."),
    detections: str | None = typer.Option(
        None, "--detections", help="A BOP/GDRNPP detections JSON (default: the ground-truth boxes)."
    ),
    gt_boxes: bool = typer.Option(
        False, "--gt-boxes", help="Ground-truth boxes (the default without --detections).", metavar=""
    ),
    out: Path = typer.Option(..., "--out", help="Distribution file to write (.npz)."),
    results: Path | None = typer.Option(
        None, "--results", help="Also write the modes as a BOP19 results CSV."
    ),
    depth: bool = typer.Option(
        True, "--depth/--no-depth", help="Refine with depth where the images have it.", metavar=""
    ),
    samples: int = typer.Option(512, "--samples", help="Pose samples per detection (AMIS)."),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if available)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing output files.", metavar=""),
    checkpoint: str | None = typer.Option(
        None, "--checkpoint", hidden=True, help="Old spelling of --estimator."
    ),
    num_samples: int | None = typer.Option(
        None, "--num-samples", hidden=True, help="Old spelling of --samples."
    ),
) -> None:
    """Estimate a pose distribution for every detection of a BOP split."""
    # torch and timm: only when the command runs
    from eprogdr.estimator.dataset_predict import mean_ms_per_roi, predict_split
    from eprogdr.estimator.estimator import Estimator, EstimatorOptions

    console = Console()
    with cli_errors(out):
        estimator, detections, gt_boxes, samples = _predict_vocabulary(
            estimator, checkpoint, detections, gt_boxes, samples, num_samples
        )
        det_path = None if gt_boxes else Path(detections)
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
            estimator, device=device, models=models, options=EstimatorOptions(num_samples=samples)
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
                source=det_path,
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


def _predict_vocabulary(
    estimator: str | None,
    checkpoint: str | None,
    detections: str | None,
    gt_boxes: bool,
    samples: int,
    num_samples: int | None,
) -> tuple[str, str | None, bool, int]:
    """(estimator, detections, gt_boxes, samples) of ``predict``'s options, the old spellings
    (``--checkpoint``, ``--detections gt``, ``--num-samples``) taken with a deprecation note."""
    if checkpoint is not None:
        deprecated("--checkpoint", "--estimator")
        if estimator is not None:
            raise InputError("give --estimator only (--checkpoint is its old spelling)", field="--checkpoint")
        estimator = checkpoint
    if estimator is None:
        raise InputError("give the estimator checkpoint (a file, or 'demo')", field="--estimator")
    if detections == "gt":
        deprecated("--detections gt", "--gt-boxes")
        detections, gt_boxes = None, True
    if detections is not None and gt_boxes:
        raise InputError("give one of --detections and --gt-boxes", field="--gt-boxes")
    if num_samples is not None:
        deprecated("--num-samples", "--samples")
        samples = num_samples
    return estimator, detections, detections is None, samples


def export_command(
    checkpoint: Path = typer.Option(
        ..., "--checkpoint", help="Training checkpoint of the estimator or the detector (a run's best.pt)."
    ),
    out: Path = typer.Option(..., "--out", help="Inference checkpoint to write (.pt)."),
    full_precision: bool = typer.Option(
        False, "--float32", help="Keep float32 weights (default float16).", metavar=""
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file.", metavar=""),
) -> None:
    """Write a weights-only inference checkpoint (no optimizer state; float16 weights by default) of an
    estimator or a detector checkpoint; it keeps the checkpoint's kind."""
    from eprogdr.checkpoints.io import export_checkpoint

    with cli_errors(out):
        check_output(out, inputs={"--checkpoint": checkpoint}, overwrite=overwrite)
        kind = export_checkpoint(checkpoint, out, half=not full_precision)
    Console().print(f"{out} ({kind}, {out.stat().st_size / 2**20:.1f} MiB)", markup=False, highlight=False)


def calibrate_command(
    estimator: str = typer.Option(
        ..., "--estimator", help="Estimator checkpoint (a run's best.pt or an exported copy), or 'demo'."
    ),
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder holding the validation scenes."),
    split: str | None = typer.Option(
        None,
        "--split",
        help="Split folder of the validation scenes (default: the checkpoint's training split).",
    ),
    scenes: str | None = typer.Option(
        None,
        "--scenes",
        help="Validation scenes that training did not use, comma-separated (default: the ones its training "
        "validated on, the last val_scenes of the split).",
    ),
    temperatures: str | None = typer.Option(
        None, "--temperatures", help="The temperature grid, comma-separated (default 0.15 ... 1)."
    ),
    depth_sigma_scales: str | None = typer.Option(
        None,
        "--depth-sigma-scales",
        help="A grid of factors on the depth measurement's sigma to fit with the RGB-D temperature, "
        "comma-separated, e.g. 0.35,0.5,0.7,1 (default 1: the refinement's own sigma).",
    ),
    depth: bool = typer.Option(
        True,
        "--depth/--no-depth",
        help="Also fit the RGB-D temperature and depth sigma scale on the depth images (without: RGB-D keeps "
        "the checkpoint's).",
        metavar="",
    ),
    coordinate_scale: bool = typer.Option(
        True,
        "--coordinate-scale/--no-coordinate-scale",
        help="Fit the scale of the object coordinates first, from the RGB-only modes' distance against the "
        "truth's (without, or where the fit lies outside 0.5-2: the checkpoint's is kept).",
        metavar="",
    ),
    samples: int = typer.Option(512, "--samples", help="Pose samples per detection (AMIS)."),
    out: Path = typer.Option(..., "--out", help="Calibrated checkpoint to write (.pt)."),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if available)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file.", metavar=""),
) -> None:
    """Fit the estimator's coordinate scale, its temperatures (RGB-only and RGB-D) and its depth sigma scale
    on validation scenes and write a copy of the checkpoint that carries them."""
    from dataclasses import replace

    from rich.table import Table

    from eprogdr.estimator.calibrate import (
        DEFAULT_DEPTH_SIGMA_SCALES,
        DEFAULT_TEMPERATURES,
        ELLIPSOID_CEILING,
        ELLIPSOID_FLOOR,
        check_depth_sigma_scales,
        check_scenes,
        check_temperatures,
        checkpoint_validation_scenes,
        fit_coordinate_scale,
        score_temperatures,
        write_calibrated,
    )
    from eprogdr.estimator.estimator import Estimator, EstimatorOptions, resolve_checkpoint

    console = Console()
    with cli_errors(out):
        src = resolve_checkpoint(estimator)
        check_output(out, inputs={"--estimator": src}, dataset=dataset, overwrite=overwrite)
        grid = DEFAULT_TEMPERATURES if temperatures is None else parse_numbers(temperatures, "--temperatures")
        grid = check_temperatures(grid, "--temperatures")
        scales = (
            DEFAULT_DEPTH_SIGMA_SCALES
            if depth_sigma_scales is None
            else parse_numbers(depth_sigma_scales, "--depth-sigma-scales")
        )
        scales = check_depth_sigma_scales(scales, "--depth-sigma-scales")
        ds = BopDataset(dataset)
        if scenes is None:
            split, scene_ids = checkpoint_validation_scenes(src, ds, split)
        else:
            split, scene_ids = split or "train_pbr", list(parse_ids(scenes, "--scenes"))
        check_scenes(ds, split, scene_ids, "--scenes")
        models = ds.models()
        est = Estimator.from_checkpoint(
            src, device=device, models=models, options=EstimatorOptions(num_samples=samples)
        )
        est.check_models(models, ds.models_dir)
        fits = {}
        with progress_bar("calibrate", console, disable=not console.is_terminal) as progress:
            scale_fit = None
            if coordinate_scale:
                task = progress.add_task("coordinates", total=None)
                scale_fit = fit_coordinate_scale(
                    est,
                    ds,
                    split,
                    scene_ids,
                    on_image=lambda k, n, task=task: progress.update(task, completed=k, total=n),
                )
                if scale_fit.in_range:
                    est.calibration = replace(est.calibration, coordinate_scale=scale_fit.scale)
            for with_depth in (False, True) if depth else (False,):
                task = progress.add_task("RGB-D" if with_depth else "RGB", total=None)
                fits[with_depth] = score_temperatures(
                    est,
                    ds,
                    split,
                    scene_ids,
                    grid,
                    with_depth=with_depth,
                    depth_sigma_scales=scales,
                    on_image=lambda k, n, task=task: progress.update(task, completed=k, total=n),
                )
        calibration = replace(est.calibration, temperature_rgb=fits[False].best.temperature)
        if depth:
            best = fits[True].best
            calibration = replace(
                calibration, temperature_rgbd=best.temperature, depth_sigma_scale=best.depth_sigma_scale
            )
        write_calibrated(src, out, calibration)
    if scale_fit is not None:
        console.print(
            f"coordinate scale {scale_fit.scale:.4f}: the median RGB-only mode lay at "
            f"{scale_fit.median_ratio:.4f} times the truth's distance ({scale_fit.n} detections)"
            + (
                ""
                if scale_fit.in_range
                else "; outside [0.5, 2], so not applied: coordinates that far off need training, not a "
                f"scale (the checkpoint's {calibration.coordinate_scale:g} is kept)"
            ),
            style=None if scale_fit.in_range else "yellow",
            markup=False,
            highlight=False,
        )
    for fit in fits.values():
        name = "RGB-D" if fit.with_depth else "RGB"
        table = Table(title=f"{name}: temperature fit on scenes {list(scene_ids)} of {split!r}")
        scaled = fit.with_depth and len(scales) > 1  # a one-value scale grid is not a column
        cols = ("T", "depth sigma x") if scaled else ("T",)
        for col in (*cols, "log-loss", "ECE", "mean confidence", "accuracy", "ADD(-S)-right", "MSSD-right"):
            table.add_column(col, justify="right")
        for s in fit.scores:
            best = " *" if s == fit.best else ""
            table.add_row(
                f"{s.temperature:g}",
                *((f"{s.depth_sigma_scale:g}",) if scaled else ()),
                f"{s.log_loss:.3f}{best}",
                f"{s.ece:.3f}",
                f"{s.mean_confidence:.3f}",
                f"{s.accuracy:.3f}",
                f"{s.ellipsoid_90:.3f}",
                f"{s.ellipsoid_90_mssd:.3f}"
                + ("" if s.honest else " <" if s.ellipsoid_90_mssd < ELLIPSOID_FLOOR else " >"),
            )
        table.caption = (
            "* the fit: least log-loss among the grid points whose 90% ellipsoid holds "
            f"{ELLIPSOID_FLOOR:g}-{ELLIPSOID_CEILING:g} of the modes right by MSSD < 0.1 d (MSSD-right; < "
            "below, > above the range); "
            "ADD(-S)-right: the same share over the modes right by ADD(-S) < 0.1 d (printed, not used)"
        )
        console.print(table)
    for fit in fits.values():
        if fit.at_edge:
            console.print(
                f"{'RGB-D' if fit.with_depth else 'RGB'}: the best temperature or depth sigma scale is at "
                "the grid's end; widen --temperatures or --depth-sigma-scales",
                style="yellow",
                markup=False,
                highlight=False,
            )
    console.print(
        f"temperature RGB {calibration.temperature_rgb:g}, RGB-D {calibration.temperature_rgbd:g}, "
        f"depth sigma x {calibration.depth_sigma_scale:g}, coordinate scale "
        f"{calibration.coordinate_scale:.4f} ({fits[False].scores[0].n} detections) -> {out}",
        markup=False,
        highlight=False,
    )
