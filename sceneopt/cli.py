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

from eprogdr.cli_support import cli_errors, version_option
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output
from sceneopt import __version__
from sceneopt.methods import METHODS, check_method

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="sceneopt: multi-view scene optimization over pose distributions.",
)
_err = Console(stderr=True)
_out = Console()


@app.callback()
def main(version: bool = version_option("sceneopt", __version__)) -> None:
    """sceneopt: multi-view scene optimization over pose distributions."""


def _scene_ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InputError(f"expected comma-separated integers, got {text!r}", field="--scene-ids") from None


def _open_dataset(path: Path):
    from eprogdr.bop.dataset import BopDataset

    return BopDataset(path)


@app.command()
def optimize(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder."),
    distributions: Path = typer.Option(..., "--distributions", help="Distribution file (.npz)."),
    out: Path = typer.Option(..., "--out", help="Output folder (scene.json, results.csv, scene.rrd)."),
    split: str = typer.Option("test", "--split"),
    cameras: str = typer.Option(
        "auto", "--cameras", help="known | unknown | auto (known when every image has a camera pose)"
    ),
    method: str = typer.Option("max-sum", "--method", help=" | ".join(METHODS)),
    scene_ids: str | None = typer.Option(None, "--scene-ids", help="Only these scenes, e.g. 1,2."),
    camera_prior_deg: float | None = typer.Option(
        None, "--camera-prior-deg", help="Known cameras as priors with this rotation std (degrees)."
    ),
    camera_prior_m: float | None = typer.Option(
        None, "--camera-prior-m", help="... and this translation std (metres)."
    ),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Write the rerun recording scene.rrd.", metavar=""),
    min_views: int = typer.Option(
        2,
        "--min-views",
        help="Support policy: fuse an object where at least this many views support it (elsewhere "
        "each view keeps its own estimate); 1 fuses every object.",
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Replace the outputs (or unfinished scenes) of another run in --out.",
        metavar="",
    ),
    verbose: bool = typer.Option(False, "--verbose", help="List each object not fused.", metavar=""),
) -> None:
    """Fuse the distributions of every scene into a scene estimate (resumes an interrupted run)."""
    with cli_errors(out):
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
            verbose,
        )


def _resolve_cameras(ds, split: str, scene_ids: list[int], cameras: str) -> str:
    """``auto`` → known when every image of the scenes has a camera pose; ``known`` needs them all."""
    from sceneopt.pipeline import CAMERA_MODES

    if cameras not in (*CAMERA_MODES, "auto"):
        raise InputError(f"expected one of {[*CAMERA_MODES, 'auto']}, got {cameras!r}", field="--cameras")
    if cameras != "auto":
        return cameras
    posed = all(
        rec.camera.T_world_cam is not None
        for sid in scene_ids
        for rec in ds.scene(split, sid).images.values()
    )
    return "known" if posed else "unknown"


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
    verbose: bool = False,
) -> None:
    from eprogdr.bop.results import write_results_csv
    from eprogdr.distribution import load_distributions
    from eprogdr.hashing import fingerprint
    from sceneopt.cli_run import StageProgress, stage_progress
    from sceneopt.job.fuse import optimize
    from sceneopt.job.outputs import fused_estimates, write_recording, write_run_folder
    from sceneopt.outputs.export import save_scene_json
    from sceneopt.outputs.report import print_summary
    from sceneopt.outputs.run_folder import RunFolder
    from sceneopt.pipeline import PipelineOptions, SupportPolicy

    method = check_method(method, field="--method")
    if (prior_deg is None) != (prior_m is None):
        raise InputError(
            "give both --camera-prior-deg and --camera-prior-m, or neither", field="--camera-prior"
        )
    if prior_deg is not None and cameras == "unknown":
        raise InputError("camera priors from the dataset need known cameras", field="--camera-prior-deg")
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
    cameras = _resolve_cameras(ds, split, wanted, cameras)
    if prior_deg is not None and cameras != "known":
        raise InputError("camera priors from the dataset need known cameras", field="--camera-prior-deg")
    settings = {
        "dataset": str(dataset_dir.resolve()),
        "split": split,
        "cameras": cameras,
        "method": method,
        "scene_ids": scene_ids,
        "camera_prior": [prior_deg, prior_m],
        "min_views": min_views,
    }
    with RunFolder(out, fingerprint([dist_path], settings), overwrite=overwrite) as run:
        options = PipelineOptions(
            camera_prior_sigma_rot=None if prior_deg is None else math.radians(prior_deg),
            camera_prior_sigma_trans=prior_m,
            support=SupportPolicy(min_views=min_views),
        )
        with stage_progress() as progress:
            solved = optimize(
                ds,
                dets,
                split=split,
                cameras=cameras,
                method=method,
                options=options,
                scene_ids=wanted,
                source=dist_path,
                run_folder=run,
                progress=StageProgress(progress, {"optimize": f"{method} ({cameras} cameras)"}),
            )
        viz_notes: list[str] = []

        def recording(path: Path) -> None:
            viz_notes.extend(write_recording(path, solved, dataset=ds, split=split, models=ds.models())[1])

        writers = {
            "scene.json": lambda p: save_scene_json(p, [s.estimate for s in solved]),
            "results.csv": lambda p: write_results_csv(p, fused_estimates(solved)),
        }
        if rrd:
            writers["scene.rrd"] = recording
        write_run_folder(run, writers)
    print_summary(_out, solved, out, rrd, viz_notes, verbose=verbose)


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
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file.", metavar=""),
) -> None:
    """Write simulated pose distributions for every image of a split."""
    with cli_errors(out):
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
    _out.print(f"wrote {len(dets)} distributions to {out}", highlight=False)


@app.command()
def view(
    recording: Path = typer.Argument(..., help="A .rrd file written by `sceneopt optimize`."),
    web: bool = typer.Option(
        False, "--web", help="Serve the web viewer on 127.0.0.1 instead of a window.", metavar=""
    ),
    port: int = typer.Option(9090, "--port", "--web-port", help="HTTP port of the web viewer (with --web)."),
    grpc_port: int = typer.Option(9876, "--grpc-port", help="Port the web viewer streams from (with --web)."),
) -> None:
    """Open a scene recording in the rerun viewer (native window, or the web viewer on 127.0.0.1).

    Exits 1 with a one-line reason when the viewer cannot start (no display, a port in use).
    """
    from sceneopt.outputs.viewer import ViewerError, open_viewer, serve_web_viewer, web_viewer_url

    with cli_errors():
        if not recording.is_file():
            raise InputError("recording not found", path=recording)
    try:
        if web:
            serve_web_viewer(
                recording,
                web_port=port,
                grpc_port=grpc_port,
                on_ready=lambda: _out.print(
                    f"serving the recording in the web viewer: open {web_viewer_url(port, grpc_port)}\n"
                    f"(from another machine, forward both ports: ssh -L {port}:127.0.0.1:{port} "
                    f"-L {grpc_port}:127.0.0.1:{grpc_port} HOST; Ctrl-C to stop)",
                    highlight=False,
                    markup=False,
                    soft_wrap=True,
                ),
            )
        else:
            open_viewer(recording)
    except ViewerError as exc:
        _err.print(f"error: {exc}", style="bold red", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(code=1) from None


# `sceneopt run` and `sceneopt demo` live in sceneopt.cli_run (the whole job from images),
# `sceneopt live` in sceneopt.cli_live, `sceneopt next-view` in sceneopt.cli_next_view.
from sceneopt.cli_live import live_command  # noqa: E402
from sceneopt.cli_next_view import next_view_command  # noqa: E402
from sceneopt.cli_run import demo_command, run_command  # noqa: E402

app.command("run")(run_command)
app.command("demo")(demo_command)
app.command("live")(live_command)
app.command("next-view")(next_view_command)


if __name__ == "__main__":
    app()
