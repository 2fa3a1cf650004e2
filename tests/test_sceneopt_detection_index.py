"""One meaning of ``SceneDetection.index``: an id unique in its scene, never a list position.

Detections numbered other than 0..N-1 in list order used to pass validation and then be mixed up
by initialisation (RANSAC's matches are ids, its grouping used positions) and re-association
(``problem.detections[support.detection_index]``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eprogdr.errors import InputError
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.graph.solver import solve_scene
from sceneopt.pipeline import PipelineOptions, build_problems, optimize_scenes
from tests.sceneopt_fixtures import make_dataset


def _renumber(problem, new_id):
    """The same problem with every detection id mapped through ``new_id``, listed in reverse."""
    dets = tuple(dataclasses.replace(d, index=new_id(d.index)) for d in reversed(problem.detections))
    objs = tuple(
        dataclasses.replace(o, detections=tuple(new_id(i) for i in o.detections)) for o in problem.objects
    )
    return dataclasses.replace(problem, detections=dets, objects=objs)


@pytest.mark.parametrize("cameras", ["known", "unknown"])
def test_renumbered_detections_give_the_same_scene(cameras):
    ds = make_dataset({1: [1, 3, 5, 6]}, n_views=3, known_cameras=True, seed=2)
    cfg = SimulatorConfig.preset("ambiguous")
    dets = simulate_distributions(ds, "test", cfg, seed=4)
    problems, reports = build_problems(ds, "test", dets, cameras, PipelineOptions())
    new_id = lambda i: 1000 - 7 * i  # noqa: E731
    (a,) = optimize_scenes(problems, reports)
    (b,) = optimize_scenes([_renumber(problems[0], new_id)], reports)
    assert len(a.estimate.objects) == len(b.estimate.objects)
    key = lambda o: tuple(sorted(s.detection_index for s in o.support))  # noqa: E731
    by_support = {tuple(sorted(new_id(i) for i in key(o))): o for o in a.estimate.objects}
    for o in b.estimate.objects:
        match = by_support[key(o)]
        np.testing.assert_allclose(o.T_world_obj, match.T_world_obj, atol=1e-6)


def test_duplicate_detection_ids_are_refused():
    ds = make_dataset({1: [1, 5]}, n_views=2)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    (problem,), _ = build_problems(ds, "test", dets)
    d0, d1 = problem.detections[:2]
    twin = dataclasses.replace(d1, index=d0.index)
    bad = dataclasses.replace(problem, detections=(d0, twin, *problem.detections[2:]))
    with pytest.raises(InputError, match="duplicate detection index"):
        solve_scene(bad)
