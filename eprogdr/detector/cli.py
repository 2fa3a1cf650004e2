"""``eprogdr train-detector`` (progress bar and live metrics, rank 0 only) and ``eprogdr detect``."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console

from eprogdr.cli_support import (
    cli_errors,
    deprecated,
    interrupted_exit,
    is_rank0,
    progress_bar,
    train_with_live_table,
)
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output

_SHOWN = (
    "loss",
    "loss/heatmap",
    "loss/size",
    "loss/offset",
    "images_per_s",
    "val/recall",
    "val/precision",
    "val/best_recall",
)
DETECT_BATCH = 4


def train_detector_command(
    dataset: Path = typer.Option(
        ..., "--dataset", help="BOP dataset folder with models/ and the train split."
    ),
    out: Path = typer.Option(..., "--out", help="Run folder (config, metrics, TensorBoard, checkpoints)."),
    config: Path | None = typer.Option(
        None, "--config", help="YAML/JSON detector config (default: DetectorTrainConfig's)."
    ),
    init: Path | None = typer.Option(
        None, "--init", help="Start from this detector checkpoint's weights (new optimizer and schedule)."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out from its last.pt.", metavar=""
    ),
) -> None:
    """Train the 2D detector on a BOP training split (single process, or under torchrun)."""
    from eprogdr.detector.config import DetectorTrainConfig, load_detector_config
    from eprogdr.detector.trainer import train_detector  # torch and timm: only when the command runs

    main = is_rank0()
    console = Console()
    try:
        with cli_errors(out):
            cfg = load_detector_config(config) if config is not None else DetectorTrainConfig()
            result = train_with_live_table(
                lambda on_log: train_detector(cfg, dataset, out, init=init, resume=resume, on_log=on_log),
                label="detector",
                max_steps=cfg.max_steps,
                shown=_SHOWN,
                val_key="val/recall",
                describe_val=lambda v: (
                    f"val recall@IoU{cfg.val_iou:g} {v['val/recall']:.3f}, precision {v['val/precision']:.3f}"
                ),
                console=console,
                main=main,
            )
    except KeyboardInterrupt as e:  # SIGINT, and SIGTERM during the loop
        raise interrupted_exit(e) from None
    if main:
        console.print(
            f"detector: stopped at step {result.step} ({result.stopped}); best validation recall "
            f"{result.best_recall:.3f}; {result.train_images_per_s:.1f} images/s; run in {result.run_dir}",
            highlight=False,
            markup=False,
        )


def detect_command(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (models/ and the split)."),
    split: str = typer.Option("test", "--split", help="Split folder to detect in."),
    detector: str | None = typer.Option(None, "--detector", help="Detector checkpoint file, or 'demo'."),
    out: Path = typer.Option(..., "--out", help="Detections JSON to write (BOP/GDRNPP format)."),
    score_threshold: float | None = typer.Option(
        None, "--score-threshold", help="Drop detections below this score (default: DetectorOptions')."
    ),
    max_detections: int | None = typer.Option(None, "--max-detections", help="Per image."),
    flip_test: bool = typer.Option(
        True,
        "--flip-test/--no-flip-test",
        help="Average with the mirrored image's maps (twice the time).",
        metavar="",
    ),
    device: str | None = typer.Option(None, "--device", help="torch device (default: cuda if available)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file.", metavar=""),
    checkpoint: str | None = typer.Option(
        None, "--checkpoint", hidden=True, help="Old spelling of --detector."
    ),
) -> None:
    """Detect the checkpoint's objects in every image of a BOP split; write the detections JSON.

    When the split has ground truth (scene_gt_info.json), also print recall and precision at IoU 0.5
    per object.
    """
    import dataclasses

    from eprogdr.bop.dataset import BopDataset, load_rgb
    from eprogdr.bop.detections import write_detections_json
    from eprogdr.detector.detector import Detector, DetectorOptions, resolve_checkpoint
    from eprogdr.detector.recall import detection_recall

    console = Console()
    with cli_errors(out):
        if checkpoint is not None:
            deprecated("--checkpoint", "--detector")
            if detector is not None:
                raise InputError(
                    "give --detector only (--checkpoint is its old spelling)", field="--checkpoint"
                )
            detector = checkpoint
        if detector is None:
            raise InputError("give the detector checkpoint (a file, or 'demo')", field="--detector")
        ckpt_path = resolve_checkpoint(detector)
        check_output(out, inputs={"--detector": ckpt_path}, dataset=dataset, overwrite=overwrite)
        changes = {
            k: v
            for k, v in (("score_threshold", score_threshold), ("max_detections", max_detections))
            if v is not None
        }
        try:
            options = dataclasses.replace(DetectorOptions(), flip_test=flip_test, **changes)
        except InputError as e:
            raise InputError(e.detail, field=f"--{e.field.replace('_', '-')}") from None
        ds = BopDataset(dataset)
        scene_ids = ds.scene_ids(split)
        known = ds.model_ids()
        if known is None:
            raise InputError(
                "no models/models_info.json: the dataset's objects are unknown", path=ds.models_dir
            )
        det = Detector.from_checkpoint(detector, device=device, options=options)
        det.check_objects(known, ds.models_dir)
        records = [r for sid in scene_ids for _, r in sorted(ds.scene(split, sid).images.items())]
        if not records:
            raise InputError(f"split {split!r} has no image", path=ds.split_dir(split))
        dets = []
        t0 = time.perf_counter()
        with progress_bar("detect", console, disable=not console.is_terminal) as progress:
            task = progress.add_task("images", total=len(records))
            for start in range(0, len(records), DETECT_BATCH):
                chunk = records[start : start + DETECT_BATCH]
                for d in det.detect_many(
                    [load_rgb(r) for r in chunk], [(r.scene_id, r.im_id) for r in chunk]
                ):
                    dets += d
                progress.update(task, completed=start + len(chunk))
        seconds = time.perf_counter() - t0
        write_detections_json(out, dets)
    console.print(
        f"{len(dets)} detection(s) in {len(records)} image(s), {1000 * seconds / len(records):.0f} ms per "
        f"image -> {out}",
        markup=False,
        highlight=False,
    )
    has_gt = any(g.info is not None for r in records for g in r.gt)
    if has_gt:
        report = detection_recall(dets, ds, split, iou=0.5, obj_ids=det.obj_ids)
        console.print(
            f"ground truth found: recall and precision at IoU 0.5 (instances with visib_fract >= "
            f"{report.min_visib_fract:g}, boxes bbox_visib, score >= {options.score_threshold:g})",
            markup=False,
            highlight=False,
        )
        console.print(report.table(), markup=False, highlight=False)
