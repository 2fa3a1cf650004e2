"""sceneopt: multi-view scene optimization over pose distributions with GTSAM mixture factors.

The layers, one sub-package each:

- ``sceneopt.frontend``: mixture components, association, RANSAC, initialisation, re-association,
  problem building (numpy/scipy only);
- ``sceneopt.graph``: mixture factors, the graph layout, Levenberg-Marquardt, iSAM2, the solvers
  (gtsam);
- ``sceneopt.outputs``: scene.json / results.csv export, the rerun recording, the summary report;
- ``sceneopt.pipeline`` runs them in order; ``sceneopt.runner`` is the whole job from images
  (``sceneopt.run``: detect, estimate, optimize, score, write); ``sceneopt.cli`` is the command line.

The main entry points (see ``docs/sceneopt.md`` and ``docs/sceneopt_solver.md``) are importable from
here; each is loaded on first use, so ``import sceneopt`` loads neither gtsam nor rerun.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS = {
    "load_scene_json": "sceneopt.outputs.export",
    "save_scene_json": "sceneopt.outputs.export",
    "scene_to_pose_estimates": "sceneopt.outputs.export",
    "IncrementalScene": "sceneopt.graph.incremental",
    "PipelineOptions": "sceneopt.pipeline",
    "build_problems": "sceneopt.pipeline",
    "optimize_scenes": "sceneopt.pipeline",
    "distributions_from_source": "sceneopt.pipeline",
    "SceneProblem": "sceneopt.problem",
    "SceneEstimate": "sceneopt.scene",
    "SceneSolverOptions": "sceneopt.graph.solver",
    "solve_scene": "sceneopt.graph.solver",
    "save_scenes_rrd": "sceneopt.outputs.viz",
    "run": "sceneopt.runner",
    "optimize": "sceneopt.runner",
    "visualize": "sceneopt.runner",
    "RunOptions": "sceneopt.runner",
    "RunResult": "sceneopt.runner",
    "load_image_set": "sceneopt.inputs.images",
}

__all__ = [
    "IncrementalScene",
    "PipelineOptions",
    "SceneEstimate",
    "SceneProblem",
    "RunOptions",
    "RunResult",
    "SceneSolverOptions",
    "build_problems",
    "distributions_from_source",
    "load_image_set",
    "load_scene_json",
    "optimize",
    "optimize_scenes",
    "run",
    "save_scene_json",
    "save_scenes_rrd",
    "scene_to_pose_estimates",
    "solve_scene",
    "visualize",
]

if TYPE_CHECKING:
    from sceneopt.graph.incremental import IncrementalScene
    from sceneopt.graph.solver import SceneSolverOptions, solve_scene
    from sceneopt.inputs.images import load_image_set
    from sceneopt.outputs.export import load_scene_json, save_scene_json, scene_to_pose_estimates
    from sceneopt.outputs.viz import save_scenes_rrd
    from sceneopt.pipeline import PipelineOptions, build_problems, distributions_from_source, optimize_scenes
    from sceneopt.problem import SceneProblem
    from sceneopt.runner import RunOptions, RunResult, optimize, run, visualize
    from sceneopt.scene import SceneEstimate


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sceneopt' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
