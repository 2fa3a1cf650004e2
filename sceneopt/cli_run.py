"""``sceneopt run`` and ``sceneopt demo``: the whole job on the command line (``sceneopt.runner``).

Registered on ``sceneopt.cli.app``. Bad input prints one red line naming the file/field and exits 2,
before anything is written; Ctrl-C prints how to resume and exits 130, leaving no manifest (so the
folder never looks like a finished run).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from eprogdr.errors import InputError

_err = Console(stderr=True)
_out = Console()

_STAGE_TEXT = {
    "detect": "detecting",
    "estimate": "estimating (pose distributions)",
    "optimize": "optimizing",
    "score": "scoring (BOP19)",
}


def _fail(exc: InputError) -> None:
    _err.print(f"error: {exc}", style="bold red", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(code=2)


def _interrupted(out: Path | None) -> None:
    where = f"{out} holds an unfinished run (no sceneopt_run.json); " if out is not None else ""
    _err.print(
        f"interrupted: {where}run the same command again to go on from the last finished stage",
        style="bold yellow",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    raise typer.Exit(code=130)


class _StageProgress:
    """rich progress bars, one per stage, fed by ``sceneopt.runner``'s ``progress(stage, done, total)``."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self.tasks: dict[str, int] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(_STAGE_TEXT.get(stage, stage), total=max(total, 1))
        self.progress.update(self.tasks[stage], completed=done, total=max(total, 1))


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_err,
        transient=False,
    )


def print_run_summary(result, console: Console) -> None:
    """The run's summary: counts, the scene table, the seconds per stage, the scores side by side."""
    from rich.table import Table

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
        print_summary(console, result.solved, result.out or Path("."), "scene.rrd" in result.files, files=[])
    times = Table(title="seconds per stage")
    for stage in result.seconds:
        times.add_column(stage, justify="right")
    times.add_row(*(f"{v:.2f}" for v in result.seconds.values()))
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
        None, "--models", help="BOP models folder, or 'demo' (default: the BOP dataset's models/)."
    ),
    estimator: str = typer.Option("demo", "--estimator", help="Estimator checkpoint, or 'demo'."),
    detector: str | None = typer.Option(None, "--detector", help="Detector checkpoint, or 'demo'."),
    detections: Path | None = typer.Option(
        None, "--detections", help="BOP/GDRNPP detections JSON instead of the detector."
    ),
    gt_boxes: bool = typer.Option(False, "--gt-boxes", help="Ground-truth boxes instead of the detector."),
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
    depth: bool = typer.Option(True, "--depth/--no-depth", help="Refine with depth where images have it."),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Write the rerun recording scene.rrd."),
    device: str | None = typer.Option(None, "--device", help="torch device (default: CUDA if available)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the outputs of another run in --out."),
) -> None:
    """Detect, estimate every view, optimize the scene; write the run folder (and score it with GT)."""
    from sceneopt.runner import RunOptions, run

    try:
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
        with _progress() as progress:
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
                progress=_StageProgress(progress),
            )
    except InputError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        _interrupted(out)
    except OSError as exc:
        where = exc.filename if exc.filename is not None else out
        _fail(InputError(f"cannot write the output ({exc.strerror or exc})", path=where))
    print_run_summary(result, _out)


def demo_command(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Output folder (replaced if it holds a demo)."),
    open_viewer: bool = typer.Option(False, "--open", help="Open the recording in the rerun viewer."),
    seed: int = typer.Option(14, "--seed", help="Scene seed (sceneopt.demo.DEFAULT_SEED; not 100 or 9001)."),
    views: int = typer.Option(5, "--views"),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    estimator: str = typer.Option("demo", "--estimator", help="Estimator checkpoint, or 'demo'."),
    detector: str = typer.Option(
        "demo", "--detector", help="Detector checkpoint, 'demo', or 'gt' (GT boxes)."
    ),
    cameras: str = typer.Option("known", "--cameras", help="known | unknown"),
    samples: int | None = typer.Option(None, "--samples", help="Pose samples per detection."),
) -> None:
    """Render a fresh multi-view scene of the built-in objects and run the whole job on it."""
    from sceneopt.demo import run_demo

    t0 = time.perf_counter()
    try:
        with _progress() as progress:
            result = run_demo(
                out,
                seed=seed,
                views=views,
                width=width,
                height=height,
                estimator=estimator,
                detector=detector,
                cameras=cameras,
                num_samples=samples,
                progress=_StageProgress(progress),
                say=lambda msg: _err.print(msg, markup=False, highlight=False),
            )
    except InputError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        _interrupted(out / "run")
    print_run_summary(result, _out)
    _out.print(f"demo: {time.perf_counter() - t0:.1f} s in all", markup=False, highlight=False)
    if open_viewer:
        from sceneopt.outputs.viz import ViewerError
        from sceneopt.outputs.viz import open_viewer as _open

        try:
            _open(result.out / "scene.rrd")
        except ViewerError as exc:
            _err.print(f"note: {exc}", style="yellow", markup=False, highlight=False, soft_wrap=True)
