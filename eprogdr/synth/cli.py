"""``eprogdr synth``: write a synthetic BOP dataset (registered in ``eprogdr.cli``)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape

from eprogdr.cli_support import parse_ids
from eprogdr.errors import InputError
from eprogdr.synth.config import SynthConfig, load_config
from eprogdr.synth.generator import generate_dataset_stats


def build_config(
    *,
    split: str | None,
    scenes: int | None,
    images_per_scene: int | None,
    views: int | None,
    seed: int | None,
    width: int | None,
    height: int | None,
    objects: str | None,
    models: Path | None,
    workers: int | None,
    config: Path | None,
) -> SynthConfig:
    """The configuration of a command line: the file (if any), overridden by the options given."""
    base = load_config(config) if config is not None else SynthConfig()
    changes: dict = {}
    for name, value in (
        ("split", split),
        ("n_scenes", scenes),
        ("images_per_scene", images_per_scene),
        ("views", views),
        ("seed", seed),
        ("width", width),
        ("height", height),
        ("workers", workers),
    ):
        if value is not None:
            changes[name] = value
    if objects is not None:
        changes["object_ids"] = parse_ids(objects, "--objects")
        changes["models_path"] = None
    if models is not None:
        changes["models_path"] = models
        changes["object_ids"] = None
    return base.replace(**changes)


def _mesh_settings(
    cfg: SynthConfig, mesh_units: str | None, symmetries: Path | None, config: Path | None, console: Console
) -> SynthConfig:
    """--mesh-units and --symmetries applied to a mesh file; without units, a stated guess; without
    symmetries, the ones its shape has (a note: they are used only when declared)."""
    from eprogdr.bop.models import read_model_source
    from eprogdr.text_files import load_mapping

    mesh = cfg.models_path if cfg.models_path is not None and not Path(cfg.models_path).is_dir() else None
    if mesh is None:
        if mesh_units not in (None, "mm") or symmetries is not None:
            # A BOP models folder is in millimetres and lists its own symmetries.
            raise InputError(
                "--mesh-units and --symmetries apply to a --models mesh file (a BOP models folder is "
                "in mm with its own models_info.json)",
                field="--mesh-units" if symmetries is None else "--symmetries",
            )
        return cfg
    if mesh_units is not None and mesh_units not in ("mm", "m"):
        raise InputError(f"expected mm or m, got {mesh_units!r}", field="--mesh-units")
    in_file = config is not None and "mesh_units" in load_mapping(config, "synth config file")
    if mesh_units is None and in_file:
        mesh_units = cfg.mesh_units
    # The same reading as sceneopt run --models: units guessed and said, symmetries checked.
    source = read_model_source(
        mesh, mesh_units=mesh_units, symmetries=symmetries if symmetries is not None else cfg.symmetries_path
    )
    for note in source.notes:
        console.print(note, markup=False, highlight=False, soft_wrap=True)
    changes: dict = {"mesh_units": source.units}
    if symmetries is not None:
        changes["symmetries_path"] = symmetries
    return cfg.replace(**changes)


def synth_command(
    out: Path = typer.Argument(
        ..., help="Dataset folder to write (or to complete: finished scenes are kept)."
    ),
    split: str | None = typer.Option(
        None, "--split", help="test (multi-view, the default) or train_pbr (a random camera per image)."
    ),
    scenes: int | None = typer.Option(None, "--scenes", help="Number of scenes (default 2)."),
    images_per_scene: int | None = typer.Option(
        None, "--images-per-scene", help="Images per train_pbr scene (default 10)."
    ),
    views: int | None = typer.Option(None, "--views", help="Cameras per static test scene (default 6)."),
    seed: int | None = typer.Option(
        None, "--seed", help="Random seed; the same seed gives identical files (default 0)."
    ),
    width: int | None = typer.Option(None, "--width", help="Image width in pixels (default 640)."),
    height: int | None = typer.Option(None, "--height", help="Image height in pixels (default 480)."),
    objects: str | None = typer.Option(None, "--objects", help="Comma-separated demo object ids (1-6)."),
    models: Path | None = typer.Option(
        None, "--models", help="A BOP models/ folder or a mesh file (PLY/OBJ/GLB) to use instead."
    ),
    mesh_units: str | None = typer.Option(
        None,
        "--mesh-units",
        help="Units of a --models mesh file: mm or m (default: guessed from its size, and said).",
    ),
    symmetries: Path | None = typer.Option(
        None,
        "--symmetries",
        help="BOP models_info.json-style file with the --models mesh's symmetries (default: a "
        "models_info.json beside the mesh, if any).",
    ),
    workers: int | None = typer.Option(
        None, "--workers", help="Processes rendering scenes in parallel (default 1)."
    ),
    config: Path | None = typer.Option(None, "--config", help="YAML/JSON file of SynthConfig settings."),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Replace the dataset's models/camera when they differ, and scenes of another configuration.",
        metavar="",
    ),
) -> None:
    """Render a synthetic BOP dataset: objects on a table, clutter, occlusion, random light, backgrounds."""
    console = Console(stderr=True)
    try:
        cfg = build_config(
            split=split,
            scenes=scenes,
            images_per_scene=images_per_scene,
            views=views,
            seed=seed,
            width=width,
            height=height,
            objects=objects,
            models=models,
            workers=workers,
            config=config,
        )
        cfg = _mesh_settings(cfg, mesh_units, symmetries, config, console)
        stats = generate_dataset_stats(out, cfg, show_progress=True, overwrite=overwrite)
    except InputError as e:
        console.print(f"[red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        raise typer.Exit(code=2) from None
    except OSError as e:
        # The output folder cannot be written (a file in the way, no permission, disk full): a bad
        # argument, reported like bad input rather than as a traceback.
        where = e.filename if e.filename is not None else out
        console.print(
            f"[red]error:[/] {escape(str(where))}: cannot write the output ({escape(str(e.strerror or e))})",
            highlight=False,
            soft_wrap=True,
        )
        raise typer.Exit(code=2) from None
    rate = stats.images_written / stats.seconds if stats.seconds > 0 else 0.0
    kept = f", kept {stats.scenes_skipped} complete one(s)" if stats.scenes_skipped else ""
    console.print(
        f"wrote {stats.scenes_written} scene(s){kept} "
        f"({stats.images_written} images, {rate:.2f} images/s) -> {out}",
        highlight=False,
    )
