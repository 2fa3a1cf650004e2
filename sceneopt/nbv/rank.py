"""Rank candidate views by the information a picture from there is expected to add.

Per candidate c and object i (``docs/next_view.md``):

- v_ci: the visible fraction (:mod:`sceneopt.nbv.visibility`), weighting the two other terms;
- mode term: H_i · v_ci · sep_ci nats, with H_i the entropy of the object's mode posterior and
  sep_ci ∈ [0, 1] how much the modes' silhouettes differ from c
  (:func:`~sceneopt.nbv.information.mode_separation`): the expected entropy removed if a view
  that separates the modes resolves them;
- covariance term: 0.5 [log det(Σ_i + F_i) - log det(Σ_i' + F_i)] nats with Σ_i' = (Σ_i⁻¹ + v_ci J_ci)⁻¹,
  J_ci the Fisher information of the box corners projected into c (σ = ``sigma_px``) and F_i the
  resolution that matters (``RESOLUTION`` of the diameter); F = 0 gives 0.5 log det(I + Σ v J).

The gain of a view is the sum over objects. The k views are chosen greedily: after each pick the
objects' covariances become (Σ⁻¹ + vJ)⁻¹ and their mode entropies H (1 - v·sep), so a second view
that would only repeat the first gains little (the expected information is submodular and greedy
is within 1 - 1/e of the best set).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from eprogdr.bop.records import ObjectModel
from sceneopt.frontend.problems import object_geometry
from sceneopt.nbv.candidates import Candidate, camera_poses, default_candidates
from sceneopt.nbv.information import (
    SIGMA_PX,
    covariance_gain,
    fisher_information,
    mode_separation,
    resolution_covariance,
    silhouettes,
    updated_covariance,
)
from sceneopt.nbv.modes import ObjectModes, scene_modes
from sceneopt.nbv.visibility import visible_fractions
from sceneopt.problem import SceneProblem
from sceneopt.scene import SceneEstimate

DEFAULT_COVARIANCE = np.diag([0.1**2] * 3 + [0.02**2] * 3)
"""Σ of an object whose covariance the solver could not compute (≈ 6° and 2 cm, a single RGB view)."""
RESOLUTION = 0.05
"""The covariance term counts information down to this fraction of the diameter (translation σ;
rotation: the same motion of the rim), BOP's finest MSSD threshold; 0: the plain 0.5 log det(I + ΣJ)."""
MIN_ENTROPY = 1e-3
"""Objects whose mode entropy is below this (nats) are not rendered per mode: nothing to separate."""


@dataclass(frozen=True)
class ObjectTerm:
    """What one candidate offers one object: visible fraction, separation of its modes (∈ [0, 1]),
    and the two gains in nats (mode, covariance)."""

    object_index: int
    obj_id: int
    visibility: float
    separation: float
    mode_gain: float
    covariance_gain: float

    @property
    def gain(self) -> float:
        return self.mode_gain + self.covariance_gain


@dataclass(frozen=True, eq=False)
class RankedView:
    """A candidate with its expected gain (nats). T_world_cam (4, 4), K (3, 3), size (width, height);
    terms: one per object (scene order); why: a short reason. ``gain`` is the gain given the views
    ranked above it (greedy selection), ``alone`` the gain of this view on its own."""

    T_world_cam: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    gain: float
    terms: tuple[ObjectTerm, ...]
    why: str
    alone: float = float("nan")
    index: int = -1

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.T_world_cam[:3, 3])

    @property
    def direction(self) -> np.ndarray:
        return np.asarray(self.T_world_cam[:3, 2])

    @property
    def helps(self) -> tuple[int, ...]:
        """Indices of the objects with a gain above 1 % of the view's best object gain."""
        best = max((t.gain for t in self.terms), default=0.0)
        return tuple(
            t.object_index
            for t in sorted(self.terms, key=lambda t: -t.gain)
            if best > 0 and t.gain > 0.01 * best
        )


@dataclass(frozen=True, eq=False)
class Ranking:
    """best: the k chosen views, greedy order; every: each candidate's own view (input order);
    seconds: wall time by stage (visibility, modes, fisher, select)."""

    best: tuple[RankedView, ...]
    every: tuple[RankedView, ...]
    seconds: Mapping[str, float] = field(default_factory=dict)


def _why(terms: Sequence[ObjectTerm], modes: Sequence[ObjectModes]) -> str:
    parts = []
    for t in sorted(terms, key=lambda t: -t.gain)[:2]:
        if t.gain <= 1e-6:
            break
        m = modes[[x.object_index for x in modes].index(t.object_index)]
        if t.mode_gain >= t.covariance_gain:
            parts.append(
                f"obj {t.obj_id} #{t.object_index}: tells {len(m.posteriors)} modes apart "
                f"(sep {t.separation:.2f})"
            )
        else:
            parts.append(
                f"obj {t.obj_id} #{t.object_index}: shrinks its covariance (seen {t.visibility:.0%})"
            )
    return "; ".join(parts) if parts else "sees nothing new"


def rank_views(
    estimate: SceneEstimate,
    problem: SceneProblem,
    models: Mapping[int, ObjectModel],
    candidates: Sequence[Candidate] | None = None,
    k: int = 3,
    *,
    n_candidates: int = 64,
    scale: float = 0.25,
    mode_scale: float = 0.5,
    sigma_px: float = SIGMA_PX,
    resolution: float = RESOLUTION,
) -> Ranking:
    """Score every candidate (default: :func:`~sceneopt.nbv.candidates.default_candidates`) and
    pick k greedily (module docstring). models: obj_id -> ObjectModel for every object of the scene.
    scale: image scale of the visibility render; mode_scale: of the modes' silhouettes (finer: a
    mode's telling detail, a handle, is a small part of the silhouette); sigma_px: pixel noise of
    the Fisher term; resolution: ``RESOLUTION``."""
    seconds = dict.fromkeys(("visibility", "modes", "fisher", "select"), 0.0)
    cands = (
        list(candidates)
        if candidates is not None
        else default_candidates(estimate, problem.views, n_candidates)
    )
    objs = estimate.objects
    T_wc = camera_poses(estimate, problem.views)
    used = {o.obj_id: models[o.obj_id] for o in objs}
    symmetries, corners = object_geometry(used)
    symmetries = {**symmetries, **{i: s for i, s in problem.symmetries.items() if i in used}}
    t0 = time.perf_counter()
    modes = scene_modes(
        estimate, problem, T_wc, symmetries, corners, {i: m.diameter for i, m in used.items()}
    )
    seconds["modes"] += time.perf_counter() - t0
    meshes = [used[o.obj_id].mesh for o in objs]
    poses = [np.asarray(o.T_world_obj, dtype=np.float64) for o in objs]
    covs = [
        DEFAULT_COVARIANCE if o.covariance is None else np.asarray(o.covariance, dtype=np.float64)
        for o in objs
    ]
    n_c, n_o = len(cands), len(objs)
    vis = np.zeros((n_c, n_o))
    sep = np.zeros((n_c, n_o))
    info = np.zeros((n_c, n_o, 6, 6))
    for c, cand in enumerate(cands):
        t0 = time.perf_counter()
        vis[c], _ = visible_fractions(meshes, poses, cand.T_world_cam, cand.K, cand.width, cand.height, scale)
        t1 = time.perf_counter()
        seconds["visibility"] += t1 - t0
        for i, m in enumerate(modes):
            if vis[c, i] <= 0:
                continue
            if m.entropy > MIN_ENTROPY:
                # modes without posterior weigh nothing in the separation: not rendered (the other
                # views' hypotheses, dozens of them for a broad estimator, would dominate the time)
                held = m.posteriors > 0
                masks = silhouettes(
                    meshes[i], m.poses[held], cand.T_world_cam, cand.K, cand.width, cand.height, mode_scale
                )
                sep[c, i] = mode_separation(masks, m.posteriors[held])
        t2 = time.perf_counter()
        seconds["modes"] += t2 - t1
        for i, o in enumerate(objs):
            if vis[c, i] > 0:
                info[c, i] = vis[c, i] * fisher_information(
                    corners[o.obj_id], poses[i], cand.T_world_cam, cand.K, sigma_px
                )
        seconds["fisher"] += time.perf_counter() - t2
    t0 = time.perf_counter()
    H = np.array([m.entropy for m in modes])
    floors = [
        resolution_covariance(used[o.obj_id].diameter, resolution) if resolution > 0 else None for o in objs
    ]

    def terms_for(c: int, H: np.ndarray, covs: Sequence[np.ndarray]) -> tuple[ObjectTerm, ...]:
        return tuple(
            ObjectTerm(
                o.object_index,
                o.obj_id,
                float(vis[c, i]),
                float(sep[c, i]),
                float(H[i] * vis[c, i] * sep[c, i]),
                covariance_gain(covs[i], info[c, i], floors[i]) if vis[c, i] > 0 else 0.0,
            )
            for i, o in enumerate(objs)
        )

    def view(c: int, terms: tuple[ObjectTerm, ...], alone: float) -> RankedView:
        cand = cands[c]
        return RankedView(
            cand.T_world_cam,
            cand.K,
            (cand.width, cand.height),
            float(sum(t.gain for t in terms)),
            terms,
            _why(terms, modes),
            alone,
            c,
        )

    every = [view(c, t, sum(x.gain for x in t)) for c in range(n_c) for t in [terms_for(c, H, covs)]]
    best: list[RankedView] = []
    H_now, covs_now = H.copy(), list(covs)
    left = set(range(n_c))
    for _ in range(min(max(k, 0), n_c)):
        scored = {c: terms_for(c, H_now, covs_now) for c in sorted(left)}
        c_best = max(scored, key=lambda c: (sum(t.gain for t in scored[c]), -c))
        best.append(view(c_best, scored[c_best], every[c_best].gain))
        left.discard(c_best)
        H_now = H_now * (1.0 - vis[c_best] * sep[c_best])
        covs_now = [updated_covariance(S, info[c_best, i]) for i, S in enumerate(covs_now)]
    seconds["select"] = time.perf_counter() - t0
    return Ranking(tuple(best), tuple(every), seconds)


def next_best_views(
    estimate: SceneEstimate,
    problem: SceneProblem,
    models: Mapping[int, ObjectModel],
    candidates: Sequence[Candidate] | None = None,
    k: int = 3,
    **options,
) -> list[RankedView]:
    """The k candidates (default: a sphere band around the scene, ``default_candidates``) that add
    the most expected information, best first; ``options`` go to :func:`rank_views`."""
    return list(rank_views(estimate, problem, models, candidates, k, **options).best)
