"""Turn solved poses into the typed :class:`SceneEstimate`: per-detection component posteriors,
object scores and supports, cameras, and covariances from a marginals object (``gtsam.Marginals``,
iSAM2, or ``levenberg_marquardt.SchurMarginals``: anything with ``marginalCovariance(key)``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from sceneopt.graph.factors.mixture_math import MixtureResidual
from sceneopt.methods import Method
from sceneopt.scene import CameraEstimate, DetectionSupport, ObjectEstimate, SceneEstimate, SolverStep


def object_score(scores: Sequence[float], outlier_posteriors: Sequence[float]) -> float:
    """Noisy-OR of the supporting detections: P(at least one is a correct detection), each counted
    with its detector score times its posterior of not being an outlier. In [0, 1] (BOP scores)."""
    p = np.clip(np.asarray(scores, dtype=np.float64) * (1.0 - np.asarray(outlier_posteriors)), 0.0, 1.0)
    return float(1.0 - np.prod(1.0 - p))


def marginal_covariances(
    make_marginals: Callable[[], gtsam.Marginals], keys: Sequence[int]
) -> tuple[dict[int, np.ndarray | None], list[str]]:
    """Covariance per key, None (with a note) where the marginals cannot be computed."""
    notes: list[str] = []
    out: dict[int, np.ndarray | None] = dict.fromkeys(keys)
    if not keys:
        return out, notes
    try:
        marginals = make_marginals()
    except RuntimeError as exc:
        return out, [f"covariances unavailable: the marginals failed ({exc})"]
    for key in keys:
        try:
            cov = np.asarray(marginals.marginalCovariance(key))
            out[key] = 0.5 * (cov + cov.T) if np.all(np.isfinite(cov)) else None
            if out[key] is None:
                notes.append(f"covariance of {gtsam.DefaultKeyFormatter(key)} is not finite")
        except RuntimeError as exc:
            notes.append(f"covariance of {gtsam.DefaultKeyFormatter(key)} unavailable ({exc})")
    return out, notes


@dataclass
class NonFiniteTally:
    """How many of a solve's mixture evaluations set a non-finite term to 0, and the most rows one
    such evaluation had (``MixtureResidual.nonfinite``)."""

    evaluations: int = 0
    with_nonfinite: int = 0
    most_rows: int = 0

    def add(self, res: MixtureResidual) -> None:
        self.evaluations += 1
        n = int(np.count_nonzero(res.nonfinite))
        if n:
            self.with_nonfinite += 1
            self.most_rows = max(self.most_rows, n)


def nonfinite_notes(
    at_solution: MixtureResidual, det_indices: Sequence[int], tally: NonFiniteTally | None = None
) -> list[str]:
    """Notes for the mixture terms that were set to 0 because they were not finite: during the
    solve (``tally``) and at the solution (naming the detections)."""
    notes = []
    if tally is not None and tally.with_nonfinite:
        notes.append(
            f"non-finite mixture terms set to 0 in {tally.with_nonfinite} of {tally.evaluations} "
            f"evaluations (at most {tally.most_rows} detections at once)"
        )
    bad = [int(det_indices[n]) for n in np.flatnonzero(at_solution.nonfinite)]
    if bad:
        notes.append(f"non-finite mixture term set to 0 at the solution for detections {bad}")
    return notes


def snapshot(
    iteration: int, error: float, objs: Mapping[int, np.ndarray], cams: Mapping[int, np.ndarray]
) -> SolverStep:
    """objs: object index -> (4, 4); cams: view id -> (4, 4)."""
    return SolverStep(
        iteration=int(iteration),
        error=float(error),
        T_world_obj=tuple(np.array(objs[o]) for o in sorted(objs)),
        T_world_cam=tuple((int(v), np.array(cams[v])) for v in sorted(cams)),
    )


@dataclass(frozen=True, eq=False)
class SceneStructure:
    """What the solve was about: its scene, method, objects (index -> obj_id) and view groups."""

    scene_id: int
    method: Method
    object_ids: Mapping[int, int]
    group_of_view: Mapping[int, int]
    view_groups: tuple[tuple[int, ...], ...]
    skipped_views: tuple[int, ...] = ()


@dataclass(frozen=True, eq=False)
class SolvedPoses:
    """Poses at the solution (object index / view id -> (4, 4)) and their marginal covariances
    (None where unavailable); ``fixed_cams`` get no covariance."""

    objs: Mapping[int, np.ndarray]
    cams: Mapping[int, np.ndarray]
    fixed_cams: frozenset[int] = frozenset()
    obj_covs: Mapping[int, np.ndarray | None] = field(default_factory=dict)
    cam_covs: Mapping[int, np.ndarray | None] = field(default_factory=dict)


@dataclass(frozen=True)
class DetectionRow:
    """One evaluated detection: its id, view, object index, detector score, number of
    components and whether the last one is the outlier component."""

    det_index: int
    view_id: int
    object_index: int
    score: float
    num_components: int
    has_outlier: bool


@dataclass(frozen=True, eq=False)
class DetectionPosteriors:
    """rows in the order of ``mixture`` (posteriors at the solution); ``selected``: the chosen
    component per row (default: the active one, k*)."""

    rows: Sequence[DetectionRow] = ()
    mixture: MixtureResidual | None = None
    selected: Sequence[int] | None = None


@dataclass(frozen=True, eq=False)
class SolveTrace:
    history: Sequence[SolverStep]
    final_error: float
    notes: Sequence[str] = ()


def build_estimate(
    structure: SceneStructure, poses: SolvedPoses, detections: DetectionPosteriors, trace: SolveTrace
) -> SceneEstimate:
    """The typed :class:`SceneEstimate` of one solve."""
    objs, cams = poses.objs, poses.cams
    support: dict[int, list[DetectionSupport]] = {o: [] for o in objs}
    det_scores: dict[int, list[tuple[float, float]]] = {o: [] for o in objs}
    mixture, selected = detections.mixture, detections.selected
    for n, row in enumerate(detections.rows):
        post = mixture.responsibilities[n, : row.num_components]
        k = int(selected[n]) if selected is not None else int(mixture.active[n])
        support[row.object_index].append(
            DetectionSupport(row.det_index, row.view_id, tuple(float(p) for p in post), selected_component=k)
        )
        det_scores[row.object_index].append((row.score, float(post[-1]) if row.has_outlier else 0.0))
    group_of_view = structure.group_of_view
    objects = []
    for o in sorted(objs):
        views = [s.view_id for s in support[o]]
        sc, out = zip(*det_scores[o], strict=True) if det_scores[o] else ((), ())
        objects.append(
            ObjectEstimate(
                object_index=o,
                obj_id=int(structure.object_ids[o]),
                T_world_obj=np.array(objs[o]),
                covariance=poses.obj_covs.get(o),
                score=object_score(sc, out),
                support=tuple(support[o]),
                view_group=group_of_view.get(views[0], 0) if views else 0,
            )
        )
    cameras = tuple(
        CameraEstimate(
            view_id=v,
            T_world_cam=np.array(cams[v]),
            covariance=None if v in poses.fixed_cams else poses.cam_covs.get(v),
            view_group=group_of_view.get(v, 0),
        )
        for v in sorted(cams)
    )
    return SceneEstimate(
        scene_id=structure.scene_id,
        method=structure.method,
        objects=tuple(objects),
        cameras=cameras,
        view_groups=structure.view_groups,
        skipped_views=structure.skipped_views,
        history=tuple(trace.history),
        final_error=float(trace.final_error),
        notes=tuple(trace.notes),
    )
