"""The centre screening of the all-pairs comparisons of one label (unknown cameras must scale).

``screened_distances`` computes the symmetric distance only for component pairs whose box centres allow
it to come within the pair's reach (d ≥ ‖c1 − c2‖ − how far a symmetry moves the centre). It must never
drop a pair the full comparison would accept, and association, the starting poses and the world-frame
agreement must give the same results, bit for bit, as comparing every pair.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import sceneopt.frontend.association as association
import sceneopt.frontend.initialization as initialization
from eprogdr.geometry import make_pose, se3_exp, so3_exp
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.frontend.association import (
    centre_radius,
    pairwise_component_distances,
    screened_distances,
)
from sceneopt.pipeline import PipelineOptions, build_problems, object_geometry, optimize_scenes
from tests.sceneopt_fixtures import make_dataset, models


def _offset_axis_symmetries(n: int = 16) -> np.ndarray:
    """Turns about a z axis 2 cm off the box centre (so a symmetry moves the centre) x a flip."""
    offset = np.array([0.02, 0.0, 0.0])
    out = []
    for flip in (np.eye(3), so3_exp(np.array([math.pi, 0.0, 0.0]))):
        for k in range(n):
            R = so3_exp(np.array([0.0, 0.0, 2 * math.pi * k / n])) @ flip
            out.append(make_pose(R, offset - R @ offset))
    return np.stack(out)


def _geometry(kind):
    if kind == "offset-axis":
        corners = np.array([[x, y, z] for x in (-0.03, 0.04) for y in (-0.02, 0.03) for z in (-0.05, 0.06)])
        return corners, _offset_axis_symmetries()
    syms, corners = object_geometry({kind: models()[kind]})
    return corners[kind], syms[kind]


def _poses(rng: np.random.Generator, symmetries: np.ndarray) -> np.ndarray:
    """Clusters of poses (one object seen from many views, some as a symmetric copy, some as a wrong
    mode nearby) plus scattered ones: pairs at every distance around the gates."""
    out = []
    spread = np.r_[0.05, 0.05, 0.05, 0.02, 0.02, 0.02]  # rad, m
    for _ in range(4):
        centre = se3_exp(np.r_[rng.normal(size=3), 0.15 * rng.normal(size=3)])
        for _ in range(12):
            copy = symmetries[rng.integers(len(symmetries))]
            out.append(centre @ copy @ se3_exp(spread * rng.normal(size=6)))
    out.extend(se3_exp(np.r_[rng.normal(size=3), 0.1 * rng.normal(size=3)]) for _ in range(12))
    return np.stack(out)


@pytest.mark.parametrize("kind", [1, 5, 6, "offset-axis"])
def test_screening_never_drops_a_pair_within_reach(kind):
    corners, symmetries = _geometry(kind)
    rng = np.random.default_rng(7)
    poses = _poses(rng, symmetries)
    m = len(poses)
    full = pairwise_component_distances(poses, corners, symmetries)
    # The bound the screening rests on, for every pair.
    c = corners.mean(0)
    centres = poses[:, :3, :3] @ c + poses[:, :3, 3]
    gap = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    assert np.all(full >= gap - centre_radius(corners, symmetries) - 1e-12)
    # Per-pair reaches (symmetric, as a gate is) around the distances themselves, some pairs never
    # used (-inf).
    reach_table = rng.uniform(0.01, 0.08, size=(m, m))
    reach_table[rng.random((m, m)) < 0.1] = -np.inf
    reach_table = np.minimum(reach_table, reach_table.T)

    def reach(i, j):
        return reach_table[i, j]

    for directed in (False, True):
        d = screened_distances(poses, corners, symmetries, reach, 0.08, directed=directed)
        upper = np.triu(np.ones((m, m), bool), 1)
        wanted = (full <= reach_table) & (upper | directed)
        assert wanted.sum() > m  # the test compares pairs within reach, not only the diagonal
        # Every pair within its reach is computed, and every computed entry is the full comparison's.
        np.testing.assert_array_equal(d[wanted], full[wanted])
        done = np.isfinite(d)
        np.testing.assert_array_equal(d[done], full[done])
        assert done.sum() < m * m / 2  # and most pairs are never compared
        if directed:
            np.testing.assert_array_equal(np.diag(d), np.diag(full))
        else:
            assert not np.isfinite(d[~upper]).any()


def _all_pairs(poses, corners, symmetries, reach, reach_max, directed=False):
    """The reference: every pair compared, as before the screening."""
    return pairwise_component_distances(poses, corners, symmetries)


def _run(ds, dists, cameras):
    opts = PipelineOptions()
    problems, reports = build_problems(ds, "test", dists, cameras=cameras, options=opts)
    return problems, optimize_scenes(problems, reports, options=opts)


@pytest.mark.parametrize("cameras", ["known", "unknown"])
def test_results_match_comparing_every_pair(monkeypatch, cameras):
    # Two mugs, two bottles and two boxes 16 cm apart, 6 views, ambiguous distributions with outliers
    # and about 7x the pixel noise: component pairs at distances around their gates, where a screening
    # that dropped too much would change the groups or the starts.
    ds = make_dataset({1: [6, 6, 5, 5, 3, 3, 1]}, n_views=6)
    config = SimulatorConfig.from_mapping({"preset": "ambiguous", "sigma_px": 10.0, "depth_sigma_rel": 0.05})
    dists = simulate_distributions(ds, "test", config, seed=3)
    (p,), (s,) = _run(ds, dists, cameras)
    monkeypatch.setattr(association, "screened_distances", _all_pairs)
    monkeypatch.setattr(initialization, "screened_distances", _all_pairs)
    (p_all,), (s_all,) = _run(ds, dists, cameras)
    assert len(p.objects) > 7  # instances plus outliers
    assert [(o.obj_id, o.detections) for o in p.objects] == [(o.obj_id, o.detections) for o in p_all.objects]
    for o, o_all in zip(p.objects, p_all.objects, strict=True):
        np.testing.assert_array_equal(o.T_world_obj_init, o_all.T_world_obj_init)
    for v in p_all.T_world_cam_init:
        np.testing.assert_array_equal(p.T_world_cam_init[v], p_all.T_world_cam_init[v])
    assert len(s.estimate.objects) == len(s_all.estimate.objects)
    for o, o_all in zip(s.estimate.objects, s_all.estimate.objects, strict=True):
        assert [x.detection_index for x in o.support] == [x.detection_index for x in o_all.support]
        np.testing.assert_array_equal(o.T_world_obj, o_all.T_world_obj)
