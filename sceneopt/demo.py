"""``sceneopt demo``: render a fresh multi-view scene of the built-in objects and run the whole job.

The scene (``eprogdr.synth``, test split: one static scene seen by ``views`` cameras) holds every object
the estimator knows (the built-in six with the demo checkpoint: the asymmetric drill, the mug whose
handle some views cannot see, the box with its flips, the bottle with its continuous symmetry, ...),
plus distractors. Then :func:`sceneopt.runner.run` detects, estimates each view, optimizes the scene
with known (or unknown) cameras, scores the single-view and the fused estimates against the ground
truth, and writes ``<out>/run/`` with ``scene.rrd``.

``<out>`` belongs to the demo: a folder it wrote before (marked by ``.sceneopt-demo``) is replaced,
any other non-empty folder is refused.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from eprogdr.errors import InputError
from sceneopt.runner import Progress, RunOptions, RunResult, run

MARKER = ".sceneopt-demo"
DEFAULT_SEED = 14
"""The demo scene's seed: neither the training data's (100) nor the benchmark's held-out scenes' (9001).
With the six built-in objects it lays out every one of them, two mugs among them, each with its handle
turned away from (hidden in) one view and seen in the others."""


def prepare_demo_folder(out: Path) -> None:
    """Make ``out`` the demo's folder: refuse a non-empty folder the demo did not write."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", path=out, field="--out")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise InputError(
            f"is a folder that is not empty and not a demo's ({MARKER} missing): choose another --out",
            path=out,
            field="--out",
        )
    for name in ("dataset", "run"):
        if (out / name).exists():
            shutil.rmtree(out / name)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by `sceneopt demo`; replaced by the next one\n", encoding="utf-8")


def render_demo_scene(
    root: Path, obj_ids: tuple[int, ...], *, seed: int, views: int, width: int, height: int
) -> Path:
    """A one-scene multi-view BOP dataset of ``obj_ids`` under ``root``; returns the scene folder."""
    from eprogdr.synth import SynthConfig, generate_dataset

    n = len(obj_ids)
    cfg = SynthConfig(
        split="test",
        n_scenes=1,
        views=views,
        width=width,
        height=height,
        seed=seed,
        object_ids=obj_ids,
        objects_per_scene=(n, n + 1),
        distractors_per_scene=(2, 3),
    )
    ds = generate_dataset(root, cfg, show_progress=False)
    return Path(ds) / "test" / "000000"


def run_demo(
    out: Path,
    *,
    seed: int = DEFAULT_SEED,
    views: int = 5,
    width: int = 640,
    height: int = 480,
    estimator: str = "demo",
    detector: str | None = "demo",
    gt_boxes: bool = False,
    cameras: str = "known",
    num_samples: int | None = None,
    progress: Progress | None = None,
    say: Callable[[str], None] = print,
) -> RunResult:
    """Render the scene and run the job on it (``gt_boxes``: the ground-truth boxes instead of the
    detector)."""
    from eprogdr.synth.objects import demo_object

    out = Path(out)
    options = RunOptions(cameras=cameras, num_samples=num_samples)
    # The estimator first: the scene holds the objects it was trained for (all six for the demo's).
    from eprogdr.estimator import Estimator, EstimatorOptions
    from sceneopt.runner import estimator_path

    path = estimator_path(estimator)
    builtin = {o: demo_object(o) for o in range(1, 7)}
    est = Estimator.from_checkpoint(
        estimator if estimator == "demo" else path,
        options=EstimatorOptions() if num_samples is None else EstimatorOptions(num_samples=num_samples),
        models=builtin,
    )
    obj_ids = tuple(sorted(est.obj_ids))
    unknown = [o for o in obj_ids if o not in builtin]
    if unknown:
        raise InputError(
            f"the demo renders the built-in objects 1-6; the estimator knows {list(obj_ids)}",
            path=path,
            field="--estimator",
        )
    est.check_models({o: builtin[o] for o in obj_ids}, path)
    prepare_demo_folder(out)
    say(f"rendering a scene of objects {list(obj_ids)}: {views} views at {width}x{height} (seed {seed})")
    scene = render_demo_scene(out / "dataset", obj_ids, seed=seed, views=views, width=width, height=height)
    return run(
        scene,
        models=out / "dataset" / "models",
        estimator=est,
        detector=None if gt_boxes else detector,
        gt_boxes=gt_boxes,
        out=out / "run",
        overwrite=True,
        options=options,
        progress=progress,
    )
