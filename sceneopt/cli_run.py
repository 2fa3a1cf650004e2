"""``sceneopt run`` and ``sceneopt demo``: the whole job on the command line (``sceneopt.runner``).

Registered on ``sceneopt.cli.app``. Bad input prints one red line naming the file/field and exits 2,
before anything is written; Ctrl-C prints how to resume and exits 130, leaving no manifest (so the
folder never looks like a finished run).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from eprogdr.cli_support import cli_errors, deprecated

_err = Console(stderr=True)
_out = Console()

_STAGE_TEXT = {
    "detect": "detecting",
    "estimate": "estimating (pose distributions)",
    "build": "building problems",
    "optimize": "optimizing",
    "score": "scoring (BOP19)",
}


@contextmanager
def _interruptible(out: Path | None) -> Iterator[None]:
    """Ctrl-C: say how to resume and exit 130 (the run folder holds no manifest)."""
    try:
        yield
    except KeyboardInterrupt:
        where = f"{out} holds an unfinished run (no sceneopt_run.json); " if out is not None else ""
        _err.print(
            f"interrupted: {where}run the same command again to go on from the last finished stage",
            style="bold yellow",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        raise typer.Exit(code=130) from None


class StageProgress:
    """rich progress bars, one per stage, fed by ``progress(stage, done, total)`` (``sceneopt.runner``,
    ``sceneopt.job.fuse``); ``labels`` overrides a stage's text."""

    def __init__(self, progress: Progress, labels: dict[str, str] | None = None):
        self.progress = progress
        self.labels = {**_STAGE_TEXT, **(labels or {})}
        self.tasks: dict[str, int] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(self.labels.get(stage, stage), total=max(total, 1))
        self.progress.update(self.tasks[stage], completed=done, total=max(total, 1))


def stage_progress() -> Progress:
    """The bars of a command's stages, on stderr (stdout keeps the summary)."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_err,
        transient=False,
    )


def objects_table(result) -> Table:
    """One row per object of the fused scene: what it is, where, which views see it, how sure."""
    table = Table(title="objects")
    for col in ("#", "obj", "x, y, z (m)", "±xyz (cm)", "views", "score", "state"):
        table.add_column(col, justify="right" if col not in ("views", "state") else "left", no_wrap=True)
    table.caption = (
        "#: index in scene.json; obj: obj_id; x, y, z: position in the world frame; ±xyz: 1σ of the "
        "position (largest axis); views: the views that detected it (* dissents, keeps its own "
        "estimate); state: fused, or own (not fused: every view keeps its own estimate)"
    )
    for s in result.solved:
        for o in s.estimate.objects:
            sigma = "-"
            if o.covariance is not None:
                R = np.asarray(o.T_world_obj)[:3, :3]
                cov = R @ np.asarray(o.covariance)[3:, 3:] @ R.T
                sigma = f"{100.0 * math.sqrt(max(float(np.max(np.linalg.eigvalsh(cov))), 0.0)):.1f}"
            t = np.asarray(o.T_world_obj)[:3, 3]
            dissent = set(o.dissenting_views)
            views = ",".join(
                f"{v}*" if v in dissent else str(v) for v in sorted({x.view_id for x in o.support})
            )
            table.add_row(
                str(o.object_index),
                str(o.obj_id),
                f"{t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}",
                sigma,
                views or "-",
                f"{o.score:.2f}" if math.isfinite(o.score) else "-",
                "fused" if o.fused else "own",
            )
    return table


def print_run_summary(result, console: Console, *, verbose: bool = False) -> None:
    """The run's summary: counts, the objects, the scene table, the seconds per stage, the notes
    (one line each; ``verbose``: every per-object note too), the scores side by side."""
    from sceneopt.outputs.report import print_summary
    from sceneopt.runner import scores_table

    n_img = len(result.images.im_ids)
    console.print(
        f"{n_img} images, {len(result.detections)} detections, {len(result.distributions)} pose "
        f"distributions ({len(result.invalid)} without a valid pose), cameras {result.cameras}",
        markup=False,
        highlight=False,
    )
    if result.solved:
        console.print(objects_table(result))
        print_summary(
            console,
            result.solved,
            result.out or Path("."),
            "scene.rrd" in result.files,
            files=[],
            verbose=verbose,
        )
    times = Table(title="seconds per stage")
    for stage in result.seconds:
        times.add_column(stage, justify="right", no_wrap=True)
    times.add_row(*(f"{v:.1f}" for v in result.seconds.values()))
    console.print(times)
    for note in result.notes:
        console.print(f"note: {note}", style="yellow", markup=False, highlight=False)
    if result.scores is not None:
        console.print(scores_table(result.scores, title="single-view vs multi-view (BOP19)"))
    if result.out is not None:
        console.print(
            f"wrote {', '.join(str(result.out / f) for f in result.files)}", markup=False, highlight=False
        )
        if "scene.rrd" in result.files:
            console.print(
                f"open the scene with: sceneopt view {result.out / 'scene.rrd'}",
                markup=False,
                highlight=False,
            )


def run_command(
    images: Path = typer.Argument(..., help="A BOP scene folder, or a folder of images with cameras.json."),
    models: str | None = typer.Option(
        None,
        "--models",
        help="BOP models folder, a mesh file (PLY/OBJ/GLB), or 'demo' (default: the BOP dataset's models/).",
    ),
    estimator: str = typer.Option("demo", "--estimator", help="Estimator checkpoint, or 'demo'."),
    detector: str | None = typer.Option(None, "--detector", help="Detector checkpoint, or 'demo'."),
    detections: Path | None = typer.Option(
        None, "--detections", help="BOP/GDRNPP detections JSON instead of the detector."
    ),
    gt_boxes: bool = typer.Option(
        False, "--gt-boxes", help="Ground-truth boxes instead of the detector.", metavar=""
    ),
    out: Path = typer.Option(..., "--out", help="Output folder (written as one unit)."),
    cameras: str = typer.Option("auto", "--cameras", help="known | unknown | auto (known when all posed)"),
    method: str = typer.Option("max-sum", "--method", help="max-sum | max | hybrid | robust-gaussian"),
    min_views: int = typer.Option(
        2, "--min-views", help="Fuse objects that at least this many views support."
    ),
    min_score: float = typer.Option(
        0.0, "--min-score", help="Estimate only detections scoring at least this."
    ),
    samples: int | None = typer.Option(None, "--samples", help="Pose samples per detection."),
    depth: bool = typer.Option(
        True, "--depth/--no-depth", help="Refine with depth where images have it.", metavar=""
    ),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Write the rerun recording scene.rrd.", metavar=""),
    device: str | None = typer.Option(None, "--device", help="torch device (default: CUDA if available)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace the outputs of another run in --out.", metavar=""
    ),
    verbose: bool = typer.Option(
        False, "--verbose", help="List every note (e.g. each object not fused).", metavar=""
    ),
) -> None:
    """Detect, estimate every view, optimize the scene; write the run folder (and score it with GT)."""
    from sceneopt.runner import RunOptions, run

    with cli_errors(out), _interruptible(out):
        options = RunOptions(
            cameras=cameras,
            method=method,
            min_views=min_views,
            min_score=min_score,
            num_samples=samples,
            use_depth=depth,
            rrd=rrd,
            device=device,
        )
        with stage_progress() as progress:
            result = run(
                images,
                models=models,
                estimator=estimator,
                detector=detector,
                detections=detections,
                gt_boxes=gt_boxes,
                out=out,
                overwrite=overwrite,
                options=options,
                progress=StageProgress(progress),
            )
    print_run_summary(result, _out, verbose=verbose)


def demo_command(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Output folder (replaced if it holds a demo)."),
    open_viewer: bool = typer.Option(
        False, "--open", help="Open the recording in the rerun viewer.", metavar=""
    ),
    seed: int = typer.Option(14, "--seed", help="Scene seed (sceneopt.demo.DEFAULT_SEED; not 100 or 9001)."),
    views: int = typer.Option(5, "--views"),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    estimator: str = typer.Option("demo", "--estimator", help="Estimator checkpoint, or 'demo'."),
    detector: str = typer.Option("demo", "--detector", help="Detector checkpoint, or 'demo'."),
    gt_boxes: bool = typer.Option(
        False, "--gt-boxes", help="Ground-truth boxes instead of the detector.", metavar=""
    ),
    cameras: str = typer.Option("known", "--cameras", help="known | unknown"),
    samples: int | None = typer.Option(None, "--samples", help="Pose samples per detection."),
) -> None:
    """Render a fresh multi-view scene of the built-in objects and run the whole job on it."""
    from sceneopt.demo import run_demo

    t0 = time.perf_counter()
    if detector == "gt":
        deprecated("--detector gt", "--gt-boxes")
        gt_boxes = True
    with cli_errors(out), _interruptible(out / "run"):
        with stage_progress() as progress:
            result = run_demo(
                out,
                seed=seed,
                views=views,
                width=width,
                height=height,
                estimator=estimator,
                detector=detector,
                gt_boxes=gt_boxes,
                cameras=cameras,
                num_samples=samples,
                progress=StageProgress(progress),
                say=lambda msg: _err.print(msg, markup=False, highlight=False),
            )
    print_run_summary(result, _out)
    _out.print(f"demo: {time.perf_counter() - t0:.1f} s in all", markup=False, highlight=False)
    if open_viewer:
        from sceneopt.outputs.viewer import ViewerError
        from sceneopt.outputs.viewer import open_viewer as _open

        try:
            _open(result.out / "scene.rrd")
        except ViewerError as exc:
            _err.print(f"note: {exc}", style="yellow", markup=False, highlight=False, soft_wrap=True)
