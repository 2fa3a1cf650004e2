"""All detection factors of a scene as one batch: evaluated (residuals, Jacobians, posteriors)
in a single NumPy pass per iteration instead of one Python callback per factor.

Row n is the factor between camera slot ``cam_slot[n]`` (−1: the fixed camera
``T_world_cam_fixed[n]``) and object slot ``obj_slot[n]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sceneopt.graph.factors.mixture_math import MixtureResidual, between_errors, mixture_residual, whiten
from sceneopt.graph.factors.mixture_model import DetectionMixture, MixtureBatch, stack_mixtures
from sceneopt.graph.factors.symmetry_alignment import align_to_symmetry
from sceneopt.methods import MixtureMethod


@dataclass(frozen=True, eq=False)
class MixtureTerms:
    """detection_index, view_id, cam_slot, obj_slot: (N,); T_world_cam_fixed: (N, 4, 4);
    batch: the padded mixtures; symmetric: (rows, symmetries (S, 4, 4), corners (P, 3)) per label
    with S > 1."""

    detection_index: np.ndarray
    view_id: np.ndarray
    cam_slot: np.ndarray
    obj_slot: np.ndarray
    T_world_cam_fixed: np.ndarray
    batch: MixtureBatch
    symmetric: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]

    @property
    def size(self) -> int:
        return int(self.detection_index.shape[0])


def build_terms(
    mixtures: Sequence[DetectionMixture],
    view_ids: Sequence[int],
    obj_ids: Sequence[int],
    cam_slots: Sequence[int],
    obj_slots: Sequence[int],
    T_world_cam_fixed: Sequence[np.ndarray | None],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
) -> MixtureTerms:
    n = len(mixtures)
    fixed = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i, T in enumerate(T_world_cam_fixed):
        if T is not None:
            fixed[i] = T
    labels = np.asarray(obj_ids, dtype=np.int64)
    sym_groups = []
    for label in np.unique(labels):
        sym = symmetries.get(int(label))
        if sym is not None and np.asarray(sym).shape[0] > 1 and int(label) in corners:
            sym_groups.append(
                (
                    np.flatnonzero(labels == label),
                    np.asarray(sym, dtype=np.float64),
                    np.asarray(corners[int(label)], dtype=np.float64),
                )
            )
    return MixtureTerms(
        detection_index=np.array([m.detection_index for m in mixtures], dtype=np.int64),
        view_id=np.asarray(view_ids, dtype=np.int64),
        cam_slot=np.asarray(cam_slots, dtype=np.int64),
        obj_slot=np.asarray(obj_slots, dtype=np.int64),
        T_world_cam_fixed=fixed,
        batch=stack_mixtures(mixtures),
        symmetric=tuple(sym_groups),
    )


def evaluate_terms(
    terms: MixtureTerms, cams: np.ndarray, objs: np.ndarray, method: MixtureMethod, jacobians: bool
) -> MixtureResidual:
    """cams: (Vc, 4, 4) camera variables; objs: (O, 4, 4). Jacobian columns: [camera 6 | object 6]
    (camera columns are zero for fixed cameras)."""
    var = terms.cam_slot >= 0
    T_wc = terms.T_world_cam_fixed.copy()
    if np.any(var):
        T_wc[var] = cams[terms.cam_slot[var]]
    T_wo = objs[terms.obj_slot]
    Z, R = terms.batch.Z, terms.batch.sqrt_info
    if terms.symmetric:
        Z, R = Z.copy(), R.copy()
        for rows, sym, pts in terms.symmetric:
            Z[rows], R[rows] = align_to_symmetry(T_wc[rows], T_wo[rows], Z[rows], R[rows], sym, pts)
    e, H_cam, H_obj = between_errors(T_wc, T_wo, Z, jacobians)
    r = whiten(e, R)
    J = None
    if jacobians:
        H_cam = np.where(var[:, None, None, None], H_cam, 0.0)
        J = R @ np.concatenate([H_cam, H_obj], axis=-1)
    return mixture_residual(r, terms.batch.log_c, terms.batch.valid, method, J)
