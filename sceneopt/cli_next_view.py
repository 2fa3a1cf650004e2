"""``sceneopt next-view SCENE_DIR``: rank candidate cameras by the information a picture from there
is expected to add (``sceneopt.nbv``, ``docs/next_view.md``).

SCENE_DIR is a run folder of ``sceneopt run`` or the output folder of ``sceneopt live`` (``scene.json``,
``distributions.npz``, ``run_inputs.json``). The problem's
views (K, image size) and detections (mixture components) are rebuilt from ``distributions.npz``
and the run's images (``--images``, or ``run_inputs.json`` in SCENE_DIR: ``{"images": ..., "models":
...}``) with ``sceneopt.frontend.problems.build_problems``, as the run built them. Registered by the
lead as ``app.command("next-view")(next_view_command)``.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import typer
from rich.console import Console
from rich.table import Table

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.cli_support import cli_errors
from eprogdr.errors import InputError

RUN_INPUTS = "run_inputs.json"
"""Optional file of a run folder naming the run's images and models (``--images``/``--models``)."""

_out = Console()


def _run_inputs(
    scene_dir: Path, images: Path | None, models: str | None
) -> tuple[Path, str | None, dict[str, int] | None]:
    """The images folder and models of the run: the options, else SCENE_DIR/run_inputs.json; and, for
    a folder ``sceneopt live`` wrote, file name -> view id (None: the folder's own image ids)."""
    if images is not None:
        return images, models, None
    path = scene_dir / RUN_INPUTS
    if not path.is_file():
        raise InputError(
            f"needs the run's images to rebuild its views: pass --images FOLDER (or write {RUN_INPUTS} "
            'with {"images": FOLDER, "models": MODELS} into the run folder)',
            path=scene_dir,
            field="--images",
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read ({err})", path=path) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), str):
        raise InputError("expected an object with a string 'images'", path=path, field="images")
    root = Path(doc["images"])
    root = root if root.is_absolute() else scene_dir / root
    views = doc.get("views")
    view_ids = None
    if views is not None:
        ok = isinstance(views, list) and all(
            isinstance(v, dict) and isinstance(v.get("name"), str) and type(v.get("view_id")) is int
            for v in views
        )
        if not ok:
            raise InputError("expected a list of {view_id: int, name: str}", path=path, field="views")
        view_ids = {v["name"]: v["view_id"] for v in views}
    return root, models if models is not None else doc.get("models"), view_ids


def load_run(
    scene_dir: Path, images: Path | None = None, models: str | None = None, scene_id: int | None = None
):
    """(estimate, problem, models) of one scene of a run folder (see the module docstring)."""
    from eprogdr.distribution import load_distributions
    from sceneopt.cli_live import fused_image_set
    from sceneopt.frontend.problems import build_problems
    from sceneopt.inputs.images import load_image_set
    from sceneopt.job.inputs import resolve_models
    from sceneopt.outputs.export import load_scene_json

    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise InputError("not a folder (expected a run folder of sceneopt run)", path=scene_dir)
    for name in ("scene.json", "distributions.npz"):
        if not (scene_dir / name).is_file():
            raise InputError(
                f"missing {name}: not a finished run folder of sceneopt run or sceneopt live", path=scene_dir
            )
    estimates = load_scene_json(scene_dir / "scene.json")
    if not estimates:
        raise InputError("holds no scene", path=scene_dir / "scene.json")
    by_id = {e.scene_id: e for e in estimates}
    sid = estimates[0].scene_id if scene_id is None else scene_id
    if sid not in by_id:
        raise InputError(
            f"no scene {sid}; the run has {sorted(by_id)}", path=scene_dir / "scene.json", field="--scene"
        )
    estimate = by_id[sid]
    image_root, model_src, view_ids = _run_inputs(scene_dir, images, models)
    if view_ids is not None:  # a sceneopt live folder: its fused images, under its view ids
        image_set = fused_image_set(image_root, view_ids)
    else:
        image_set = load_image_set(image_root, decode=False)
    model_map, _ = resolve_models(model_src, image_set)
    dists = [d for d in load_distributions(scene_dir / "distributions.npz") if d.scene_id == sid]
    if not dists:
        raise InputError(f"no distributions of scene {sid}", path=scene_dir / "distributions.npz")
    cameras = "known" if image_set.all_cameras_posed else "unknown"
    problems, _ = build_problems(
        image_set.as_dataset(model_map),
        image_set.split,
        dists,
        cameras,
        source=scene_dir / "distributions.npz",
        scene_ids=[sid],
    )
    if not problems:
        raise InputError(f"no problem could be built for scene {sid}", path=scene_dir / "distributions.npz")
    known = {d.index for d in problems[0].detections}
    if any(s.detection_index not in known for o in estimate.objects for s in o.support):
        raise InputError(
            "scene.json refers to detections that distributions.npz and the images do not give: "
            "--images is not this run's image folder",
            path=scene_dir / "scene.json",
        )
    return estimate, problems[0], model_map


def _colour(x: float) -> list[int]:
    """0..1 to blue .. yellow .. red (gain colour of a frustum)."""
    x = float(np.clip(x, 0.0, 1.0))
    stops = np.array([[40, 60, 200], [240, 220, 40], [220, 30, 30]], dtype=np.float64)
    i = min(int(x * 2), 1)
    f = x * 2 - i
    return [*np.round(stops[i] * (1 - f) + stops[i + 1] * f).astype(int).tolist(), 255]


def write_next_views_rrd(path: Path, problem, estimate, models, ranking) -> Path:
    """The scene (``sceneopt.outputs.viz.log_scene``) and every candidate as a camera frustum under
    ``{scene}/world/next_views/cand_XXX``, coloured by its own gain (blue low, red high); the k best
    also under ``{scene}/world/next_views/best_N``. Written atomically from memory."""
    from sceneopt.outputs.viz import VizOptions, log_scene, scene_root

    options = VizOptions()
    rec = rr.RecordingStream(options.app_id, recording_id=uuid.uuid4().hex)
    rec.set_log_time_enabled(False)
    memory = rec.memory_recording()
    log_scene(rec, problem, estimate, models=models, options=options)
    base = f"{scene_root(problem.scene_id)}/world/next_views"
    top = max((v.alone for v in ranking.every), default=0.0)
    entries = [(f"cand_{v.index:03d}", v, v.alone) for v in ranking.every]
    entries += [(f"best_{r + 1}", v, top) for r, v in enumerate(ranking.best)]
    for name, v, gain in entries:
        T = v.T_world_cam
        rec.log(f"{base}/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        rec.log(
            f"{base}/{name}/pinhole",
            rr.Pinhole(
                image_from_camera=v.K,
                resolution=list(v.size),
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.05 if name.startswith("cand") else 0.1,
                color=_colour(gain / top if top > 0 else 0.0),
                line_width=0.002 if name.startswith("cand") else 0.004,
            ),
            static=True,
        )
        rec.log(f"{base}/{name}/gain", rr.TextDocument(f"gain {v.alone:.3f} nats: {v.why}"), static=True)
    rec.flush()
    data = memory.drain_as_bytes()
    rec.disconnect()
    atomic_write_bytes(path, data)
    return path


def next_view_command(
    scene_dir: Path = typer.Argument(
        ..., help="A run folder of sceneopt run (scene.json, distributions.npz)."
    ),
    candidates: Path | None = typer.Option(
        None, "--candidates", help="JSON list of T_world_cam 4x4 (metres), optional K/width/height each."
    ),
    k: int = typer.Option(3, "--k", min=1, help="How many views to propose."),
    images: Path | None = typer.Option(
        None, "--images", help="The run's image folder (default: run_inputs.json in SCENE_DIR)."
    ),
    models: str | None = typer.Option(None, "--models", help="The run's models folder or 'demo'."),
    scene: int | None = typer.Option(None, "--scene", help="Scene id (default: the run's first)."),
    n_candidates: int = typer.Option(64, "--n-candidates", min=1, help="Default candidates on the sphere."),
    rrd: Path | None = typer.Option(
        None, "--rrd", help="Recording to write (default SCENE_DIR/next_views.rrd)."
    ),
) -> None:
    """Where to take the next picture: candidates ranked by expected information (pose, gain, why)."""
    from sceneopt.nbv import rank_views, read_candidates
    from sceneopt.nbv.candidates import Candidate

    out = rrd if rrd is not None else scene_dir / "next_views.rrd"
    with cli_errors(out):
        estimate, problem, model_map = load_run(scene_dir, images, models, scene)
        cands = None
        if candidates is not None:
            v0 = problem.views[0]
            cands = read_candidates(candidates, Candidate(np.eye(4), v0.K, v0.width, v0.height))
        ranking = rank_views(estimate, problem, model_map, cands, k, n_candidates=n_candidates)
        table = Table(title=f"next best views, scene {problem.scene_id} ({len(ranking.every)} candidates)")
        for col in ("rank", "position (m)", "looking along", "gain (nats)", "helps", "why"):
            table.add_column(col, justify="right" if col in ("rank", "gain (nats)") else "left")
        names = {o.object_index: f"{o.obj_id}#{o.object_index}" for o in estimate.objects}
        for r, v in enumerate(ranking.best, 1):
            table.add_row(
                str(r),
                " ".join(f"{x:+.2f}" for x in v.position),
                " ".join(f"{x:+.2f}" for x in v.direction),
                f"{v.gain:.3f}",
                ", ".join(names[i] for i in v.helps[:4]) or "-",
                v.why,
            )
        _out.print(table)
        secs = ", ".join(f"{k_} {s:.2f} s" for k_, s in ranking.seconds.items())
        write_next_views_rrd(out, problem, estimate, model_map, ranking)
        _out.print(f"time: {secs}; candidates as frustums coloured by gain in {out}", soft_wrap=True)
