"""Small synthetic :class:`SceneProblem` s with known ground truth, built directly as mixtures.

Used by the solver-core tests; the
image-level simulator of the project is ``eprogdr.simulate``. Cameras sit on a ring looking at
the scene centre (OpenCV axes); objects are scattered near the centre. Each detection gets one
component at the true ``T_cam_obj`` (optionally perturbed) plus ``n_components − 1`` wrong modes
(large rotations / depth errors), and the usual outlier component.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eprogdr.geometry import invert_pose, look_at, se3_exp
from sceneopt.problem import MixtureComponent, ObjectHypothesis, SceneDetection, SceneProblem, View


@dataclass(frozen=True, eq=False)
class ToyScene:
    """problem plus ground truth: T_world_obj (O, 4, 4), T_world_cam (V, 4, 4)."""

    problem: SceneProblem
    T_world_obj: np.ndarray
    T_world_cam: np.ndarray


def toy_scene(
    n_views: int = 4,
    n_objects: int = 3,
    n_components: int = 1,
    cameras: str = "known",
    sigma_rot: float = 0.02,
    sigma_trans: float = 0.01,
    measurement_noise: bool = False,
    init_rot: float = 0.05,
    init_trans: float = 0.03,
    wrong_weight: float = 0.1,
    outlier_weight: float = 0.05,
    seed: int = 0,
) -> ToyScene:
    """cameras: "known" (fixed priors), "unknown" (no priors, one gauge), or "partial" (priors
    with covariance 1 cm / 1°). Initial values: truth perturbed by ``init_rot`` (rad) and
    ``init_trans`` (m) per axis (cameras too when not fixed)."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    ang = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    T_wc = np.stack(
        [
            look_at(np.array([1.2 * np.cos(a), 1.2 * np.sin(a), 0.6 + 0.1 * np.sin(3 * a)]), np.zeros(3))
            for a in ang
        ]
    )
    T_wo = se3_exp(
        np.concatenate(
            [rng.uniform(-np.pi, np.pi, (n_objects, 3)), rng.uniform(-0.25, 0.25, (n_objects, 3))], axis=1
        )
    )
    cov = np.diag([sigma_rot**2] * 3 + [sigma_trans**2] * 3)
    out_cov = np.diag([np.deg2rad(30.0) ** 2] * 3 + [0.2**2] * 3)
    dets, objects = [], []
    for o in range(n_objects):
        idx = []
        for v in range(n_views):
            Z = invert_pose(T_wc[v]) @ T_wo[o]
            if measurement_noise:
                Z = Z @ se3_exp(rng.normal(size=6) * np.array([sigma_rot] * 3 + [sigma_trans] * 3))
            comps = [Z]
            for _ in range(n_components - 1):
                axis = rng.normal(size=3)
                axis *= rng.uniform(0.6, 1.6) / np.linalg.norm(axis)
                comps.append(Z @ se3_exp(np.concatenate([axis, rng.normal(size=3) * 0.05])))
            w_wrong = wrong_weight if n_components > 1 else 0.0
            weights = [1.0 - outlier_weight - w_wrong * (n_components - 1)] + [w_wrong] * (n_components - 1)
            mix = tuple(
                MixtureComponent(T_cam_obj=c, covariance=cov.copy(), weight=w)
                for c, w in zip(comps, weights, strict=True)
            )
            i = len(dets)
            dets.append(
                SceneDetection(
                    index=i,
                    view_id=v,
                    obj_id=1 + o % 3,
                    score=0.9,
                    components=mix,
                    outlier_weight=outlier_weight,
                    outlier_covariance=out_cov,
                )
            )
            idx.append(i)
        init = T_wo[o] @ se3_exp(
            np.concatenate([rng.normal(size=3) * init_rot, rng.normal(size=3) * init_trans])
        )
        objects.append(ObjectHypothesis(obj_id=1 + o % 3, detections=tuple(idx), T_world_obj_init=init))
    views, init_cams = [], {}
    for v in range(n_views):
        if cameras == "known":
            views.append(View(v, K, 640, 480, T_world_cam_prior=T_wc[v]))
            init_cams[v] = T_wc[v]
        else:
            noisy = T_wc[v] @ se3_exp(
                np.concatenate([rng.normal(size=3) * init_rot, rng.normal(size=3) * init_trans])
            )
            init_cams[v] = T_wc[v] if v == 0 and cameras == "unknown" else noisy
            if cameras == "partial":
                views.append(
                    View(
                        v,
                        K,
                        640,
                        480,
                        T_world_cam_prior=T_wc[v],
                        prior_covariance=np.diag([np.deg2rad(1.0) ** 2] * 3 + [0.01**2] * 3),
                    )
                )
            else:
                views.append(View(v, K, 640, 480))
    problem = SceneProblem(
        scene_id=1,
        views=tuple(views),
        detections=tuple(dets),
        objects=tuple(objects),
        T_world_cam_init=init_cams,
        view_groups=(tuple(range(n_views)),),
        cameras_known=cameras == "known",
    )
    return ToyScene(problem, T_wo, T_wc)
