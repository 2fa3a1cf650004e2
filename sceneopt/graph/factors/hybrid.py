"""Exact discrete–continuous inference over one object's detection modes with gtsam's hybrid factors.

With the cameras fixed, each detection d of object o becomes a ``gtsam.HybridNonlinearFactor``
over a discrete mode m_d ∈ {0..K_d−1} whose components are the Gaussian priors
(C_v Z_k, Σ_k) on the object, each with the scalar −log w_k (gtsam already adds the Gaussian
normaliser; ``docs/sceneopt_solver.md``). Eliminating the object first leaves a discrete factor over all
Π_d K_d joint modes, so the cost is exponential in the views per object: objects above
``max_modes`` are refused. The joint MAP (modes, pose) is found by relinearising until the modes
and the pose stop changing.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from eprogdr.errors import InputError
from sceneopt.graph.factors.mixture_model import DetectionMixture
from sceneopt.graph.factors.robust_gaussian import component_factor


def joint_mode_count(mixtures: Sequence[DetectionMixture]) -> int:
    """Π_d K_d: the number of leaves of the discrete factor left after eliminating the object."""
    return int(np.prod([m.num_components for m in mixtures], dtype=object))


def hybrid_object_modes(
    mixtures: Sequence[DetectionMixture],
    T_world_cams: Sequence[np.ndarray],
    T_world_obj_init: np.ndarray,
    object_name: str,
    max_modes: int = 20000,
    max_iterations: int = 10,
) -> tuple[tuple[int, ...], np.ndarray]:
    """Joint MAP modes of one object's detections, cameras fixed.

    mixtures: one per detection (symmetry-aligned to the initial estimate); T_world_cams: (4, 4)
    each; T_world_obj_init: (4, 4). Returns (mode index per detection, T_world_obj (4, 4)).
    """
    count = joint_mode_count(mixtures)
    if count > max_modes:
        sizes = "x".join(str(m.num_components) for m in mixtures)
        raise InputError(
            f"{object_name}: the exact hybrid solver would enumerate {count} joint modes "
            f"({len(mixtures)} detections with {sizes} components, limit {max_modes}); use "
            "--method max-sum, fewer components (k_max) or a larger max_hybrid_modes",
            field="method",
        )
    okey = gtsam.symbol("o", 0)
    graph = gtsam.HybridNonlinearFactorGraph()
    for j, (mix, T_wc) in enumerate(zip(mixtures, T_world_cams, strict=True)):
        comps = [
            (component_factor(mix, k, okey, T_world_cam=T_wc), float(-np.log(mix.weights[k])))
            for k in range(mix.num_components)
        ]
        graph.push_back(gtsam.HybridNonlinearFactor((gtsam.symbol("m", j), mix.num_components), comps))
    values = gtsam.Values()
    values.insert(okey, gtsam.Pose3(np.asarray(T_world_obj_init, dtype=np.float64)))
    modes: tuple[int, ...] = ()
    for _ in range(max_iterations):
        hv = graph.linearize(values).eliminateSequential().optimize()
        new_modes = tuple(int(hv.atDiscrete(gtsam.symbol("m", j))) for j in range(len(mixtures)))
        step = hv.continuous().at(okey)
        values = values.retract(hv.continuous())
        done = new_modes == modes and float(np.max(np.abs(step))) < 1e-10
        modes = new_modes
        if done:
            break
    return modes, values.atPose3(okey).matrix()
