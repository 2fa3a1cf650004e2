"""Turn solved poses into the typed :class:`SceneEstimate`: per-detection component posteriors,
object scores and supports, cameras, and covariances from a marginals object (``gtsam.Marginals``,
iSAM2, or ``levenberg_marquardt.SchurMarginals``: anything with ``marginalCovariance(key)``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import gtsam
import numpy as np

from sceneopt.graph.factors.mixture_math import MixtureResidual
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


def build_estimate(
    *,
    scene_id: int,
    method: str,
    object_ids: Mapping[int, int],
    objs: Mapping[int, np.ndarray],
    cams: Mapping[int, np.ndarray],
    fixed_cams: set[int],
    rows: Sequence[tuple[int, int, int, float, int, bool]],
    mixture: MixtureResidual | None,
    selected: Sequence[int] | None,
    obj_covs: Mapping[int, np.ndarray | None],
    cam_covs: Mapping[int, np.ndarray | None],
    group_of_view: Mapping[int, int],
    view_groups: tuple[tuple[int, ...], ...],
    skipped_views: tuple[int, ...],
    history: Sequence[SolverStep],
    final_error: float,
    notes: Sequence[str] = (),
) -> SceneEstimate:
    """rows: (detection index, view id, object index, score, number of components, has an outlier
    component) per evaluated detection, in the order of
    ``mixture`` (posteriors at the solution); ``selected``: chosen component per row (default k*)."""
    support: dict[int, list[DetectionSupport]] = {o: [] for o in objs}
    det_scores: dict[int, list[tuple[float, float]]] = {o: [] for o in objs}
    for n, (det_index, view_id, o, score, n_comp, has_outlier) in enumerate(rows):
        post = mixture.responsibilities[n, :n_comp]
        k = int(selected[n]) if selected is not None else int(mixture.active[n])
        support[o].append(
            DetectionSupport(det_index, view_id, tuple(float(p) for p in post), selected_component=k)
        )
        det_scores[o].append((score, float(post[-1]) if has_outlier else 0.0))
    objects = []
    for o in sorted(objs):
        views = [s.view_id for s in support[o]]
        sc, out = zip(*det_scores[o], strict=True) if det_scores[o] else ((), ())
        objects.append(
            ObjectEstimate(
                object_index=o,
                obj_id=int(object_ids[o]),
                T_world_obj=np.array(objs[o]),
                covariance=obj_covs.get(o),
                score=object_score(sc, out),
                support=tuple(support[o]),
                view_group=group_of_view.get(views[0], 0) if views else 0,
            )
        )
    cameras = tuple(
        CameraEstimate(
            view_id=v,
            T_world_cam=np.array(cams[v]),
            covariance=None if v in fixed_cams else cam_covs.get(v),
            view_group=group_of_view.get(v, 0),
        )
        for v in sorted(cams)
    )
    return SceneEstimate(
        scene_id=scene_id,
        method=method,
        objects=tuple(objects),
        cameras=cameras,
        view_groups=view_groups,
        skipped_views=skipped_views,
        history=tuple(history),
        final_error=float(final_error),
        notes=tuple(notes),
    )
