"""The ``sceneopt`` command line: ``sceneopt optimize``, ``sceneopt simulate`` and ``sceneopt view``.

``optimize`` reads a BOP dataset and a distribution file, solves every scene and writes
``scene.json`` (the typed estimates), ``results.csv`` (every object reprojected into every view,
BOP19 format, for ``eprogdr eval``) and ``scene.rrd`` (rerun recording). ``simulate`` writes a
distribution file from the dataset's ground truth. Bad input prints one red line naming the
file/field and exits with status 2.
"""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from eprogdr.errors import InputError
from eprogdr.output_paths import check_output
from sceneopt.methods import METHODS, check_method

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="sceneopt: multi-view scene optimization over pose distributions.",
)
_err = Console(stderr=True)
_out = Console()


def _scene_ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InputError(f"expected comma-separated integers, got {text!r}", field="--scene-ids") from None


def _fail(exc: InputError) -> None:
    # markup=False: a path like "runs/[2024]" must print as it is, not as rich markup.
    _err.print(f"error: {exc}", style="bold red", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(code=2)


def _write_error(exc: OSError, out: Path) -> InputError:
    where = exc.filename if exc.filename is not None else out
    return InputError(f"cannot write the output ({exc.strerror or exc})", path=where)


def _open_dataset(path: Path):
    from eprogdr.bop.dataset import BopDataset

    return BopDataset(path)


@app.command()
def optimize(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder."),
    distributions: Path = typer.Option(..., "--distributions", help="Distribution file (.npz)."),
    out: Path = typer.Option(..., "--out", help="Output folder (scene.json, results.csv, scene.rrd)."),
    split: str = typer.Option("test", "--split"),
    cameras: str = typer.Option("known", "--cameras", help="known | unknown"),
    method: str = typer.Option("max-sum", "--method", help=" | ".join(METHODS)),
    scene_ids: str | None = typer.Option(None, "--scene-ids", help="Only these scenes, e.g. 1,2."),
    camera_prior_deg: float | None = typer.Option(
        None, "--camera-prior-deg", help="Known cameras as priors with this rotation std (degrees)."
    ),
    camera_prior_m: float | None = typer.Option(
        None, "--camera-prior-m", help="... and this translation std (metres)."
    ),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Write the rerun recording scene.rrd."),
    min_views: int = typer.Option(
        2,
        "--min-views",
        help="Support policy: fuse an object where at least this many views support it (elsewhere "
        "each view keeps its own estimate); 1 fuses every object.",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace the outputs (or unfinished scenes) of another run in --out."
    ),
) -> None:
    """Fuse the distributions of every scene into a scene estimate (resumes an interrupted run)."""
    try:
        _optimize(
            dataset,
            distributions,
            out,
            split,
            cameras,
            method,
            _scene_ids(scene_ids),
            camera_prior_deg,
            camera_prior_m,
            rrd,
            min_views,
            overwrite,
        )
    except InputError as exc:
        _fail(exc)
    except OSError as exc:  # a full disk, a folder that went away: one line, not a traceback
        _fail(_write_error(exc, out))


def _optimize(
    dataset_dir: Path,
    dist_path: Path,
    out: Path,
    split: str,
    cameras: str,
    method: str,
    scene_ids: list[int] | None,
    prior_deg: float | None,
    prior_m: float | None,
    rrd: bool,
    min_views: int = 2,
    overwrite: bool = False,
) -> None:
    from eprogdr.bop.results import write_results_csv
    from eprogdr.distribution import load_distributions
    from sceneopt.outputs.export import save_scene_json, scene_to_pose_estimates
    from sceneopt.outputs.report import print_summary
    from sceneopt.outputs.run_folder import RunFolder, run_fingerprint
    from sceneopt.pipeline import (
        CAMERA_MODES,
        PipelineOptions,
        SolvedScene,
        SupportPolicy,
        build_problems,
        optimize_scenes,
    )

    if cameras not in CAMERA_MODES:
        raise InputError(f"expected one of {list(CAMERA_MODES)}, got {cameras!r}", field="--cameras")
    method = check_method(method, field="--method")
    if (prior_deg is None) != (prior_m is None):
        raise InputError(
            "give both --camera-prior-deg and --camera-prior-m, or neither", field="--camera-prior"
        )
    if prior_deg is not None and cameras != "known":
        raise InputError("camera priors from the dataset need --cameras known", field="--camera-prior-deg")
    if min_views < 1:
        raise InputError(f"expected an integer >= 1, got {min_views}", field="--min-views")
    # The output is checked before any work: never an input, never in the dataset's ground truth.
    check_output(
        out,
        kind="folder",
        inputs={"--distributions": dist_path, "--dataset": dataset_dir},
        dataset=dataset_dir,
        existing_folder_ok=True,
    )
    if not dist_path.is_file():
        raise InputError("distribution file not found", path=dist_path)
    settings = {
        "dataset": str(dataset_dir.resolve()),
        "split": split,
        "cameras": cameras,
        "method": method,
        "scene_ids": scene_ids,
        "camera_prior": [prior_deg, prior_m],
        "min_views": min_views,
    }
    run = RunFolder(out, run_fingerprint(dist_path, settings), overwrite=overwrite)
    options = PipelineOptions(
        camera_prior_sigma_rot=None if prior_deg is None else math.radians(prior_deg),
        camera_prior_sigma_trans=prior_m,
        support=SupportPolicy(min_views=min_views),
    )
    ds = _open_dataset(dataset_dir)
    if split not in ds.splits():
        raise InputError(
            f"no split {split!r} in the dataset (has {ds.splits()})", path=dataset_dir, field="--split"
        )
    dets = load_distributions(dist_path)
    if scene_ids is not None:
        unknown = sorted(set(scene_ids) - set(ds.scene_ids(split)))
        if unknown:
            raise InputError(f"scenes {unknown} are not in split {split!r}", field="--scene-ids")
    wanted = sorted(
        {d.scene_id for d in dets} if scene_ids is None else set(scene_ids) & {d.scene_id for d in dets}
    )
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_err,
        transient=False,
    ) as progress:
        # Every problem is built (and the input validated) once, before the first solve, so bad
        # input fails fast; then each scene is solved.
        build = progress.add_task("building problems", total=len(wanted))
        problems, reports = build_problems(
            ds,
            split,
            dets,
            cameras,
            options,
            source=dist_path,
            scene_ids=wanted,
            progress=lambda _r: progress.advance(build),
        )
        task = progress.add_task(f"{method} ({cameras} cameras)", total=len(problems))
        # Scenes solved by an earlier start of this run are kept; each new one is saved at once.
        done = {p.scene_id: run.finished(p.scene_id) for p in problems}
        todo = [(p, r) for p, r in zip(problems, reports, strict=True) if done[p.scene_id] is None]
        progress.advance(task, len(problems) - len(todo))

        def on_solved(s) -> None:
            run.save_scene(s.estimate, s.seconds)
            progress.advance(task)

        fresh = optimize_scenes(
            [p for p, _ in todo], [r for _, r in todo], method=method, options=options, progress=on_solved
        )
        by_id = {s.problem.scene_id: s for s in fresh}
        solved = [
            by_id[p.scene_id]
            if p.scene_id in by_id
            else SolvedScene(
                p,
                done[p.scene_id][0],
                r,
                done[p.scene_id][1],
            )
            for p, r in zip(problems, reports, strict=True)
        ]
    out.mkdir(parents=True, exist_ok=True)
    run.begin_outputs()
    save_scene_json(out / "scene.json", [s.estimate for s in solved])
    rows = []
    for s in solved:
        per_image = s.seconds / max(1, len(s.problem.views))
        rows.extend(scene_to_pose_estimates(s.estimate, s.problem, time=per_image))
    write_results_csv(out / "results.csv", rows)
    viz_notes: list[str] = []
    if rrd:
        from sceneopt.outputs.viz import ground_truth_in_estimate_frame, save_scenes_rrd

        # Ground truth beside the estimate, when the dataset has it (empty lists otherwise).
        gt = {}
        for s in solved:
            scene = ds.scene(split, s.problem.scene_id)
            gt[s.problem.scene_id] = ground_truth_in_estimate_frame(scene, s.estimate)
        save_scenes_rrd(
            out / "scene.rrd",
            [(s.problem, s.estimate) for s in solved],
            models=ds.models(),
            ground_truth=gt,
            notes=viz_notes,
        )
    run.finish(["scene.json", "results.csv"] + (["scene.rrd"] if rrd else []))
    print_summary(_out, solved, out, rrd, viz_notes)


@app.command()
def simulate(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (with ground truth)."),
    out: Path = typer.Option(..., "--out", help="Distribution file to write (.npz)."),
    split: str = typer.Option("test", "--split"),
    preset: str = typer.Option("realistic", "--preset", help="exact | realistic | ambiguous"),
    config: Path | None = typer.Option(
        None, "--config", help="YAML/JSON simulator options (override --preset)."
    ),
    seed: int = typer.Option(0, "--seed"),
    scene_ids: str | None = typer.Option(None, "--scene-ids", help="Only these scenes, e.g. 1,2."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
) -> None:
    """Write simulated pose distributions for every image of a split."""
    try:
        # Before any work: never an input, never in the dataset's ground truth, never a folder.
        check_output(out, inputs={"--config": config}, dataset=dataset, overwrite=overwrite)
        from eprogdr.distribution import save_distributions
        from eprogdr.simulate import Simulator, SimulatorConfig
        from sceneopt.pipeline import distributions_from_source

        cfg = SimulatorConfig.from_file(config) if config is not None else SimulatorConfig.preset(preset)
        ds = _open_dataset(dataset)
        if split not in ds.splits():
            raise InputError(
                f"no split {split!r} in the dataset (has {ds.splits()})", path=dataset, field="--split"
            )
        wanted = _scene_ids(scene_ids)
        unknown = sorted(set(wanted or ()) - set(ds.scene_ids(split)))
        if unknown:
            raise InputError(f"scenes {unknown} are not in split {split!r}", field="--scene-ids")
        source = Simulator(ds.models(), cfg, seed=seed, image_size=ds.image_size)
        dets = distributions_from_source(ds, split, source, scene_ids=wanted)
        save_distributions(out, dets)
    except InputError as exc:
        _fail(exc)
    except OSError as exc:  # a full disk: one line, and the atomic writer left no temporary file
        _fail(_write_error(exc, out))
    _out.print(f"wrote {len(dets)} distributions to {out}", highlight=False)


@app.command()
def view(
    recording: Path = typer.Argument(..., help="A .rrd file written by `sceneopt optimize`."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer on 127.0.0.1 instead of a window."),
    port: int = typer.Option(9090, "--port", "--web-port", help="HTTP port of the web viewer (with --web)."),
    grpc_port: int = typer.Option(9876, "--grpc-port", help="Port the web viewer streams from (with --web)."),
) -> None:
    """Open a scene recording in the rerun viewer (native window, or the web viewer on 127.0.0.1).

    Exits 1 with a one-line reason when the viewer cannot start (no display, a port in use).
    """
    from sceneopt.outputs.viz import ViewerError, open_viewer, serve_web_viewer

    if not recording.is_file():
        _fail(InputError("recording not found", path=recording))
    try:
        if web:
            serve_web_viewer(
                recording,
                web_port=port,
                grpc_port=grpc_port,
                on_ready=lambda: _out.print(
                    f"serving the web viewer on http://127.0.0.1:{port} (Ctrl-C to stop)", highlight=False
                ),
            )
        else:
            open_viewer(recording)
    except ViewerError as exc:
        _err.print(f"error: {exc}", style="bold red", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(code=1) from None


# `sceneopt run` and `sceneopt demo` live in sceneopt.cli_run (the whole job from images).
from sceneopt.cli_run import demo_command, run_command  # noqa: E402

app.command("run")(run_command)
app.command("demo")(demo_command)


if __name__ == "__main__":
    app()
