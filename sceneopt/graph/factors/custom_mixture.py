"""One detection's mixture as a ``gtsam.CustomFactor`` between a camera and an object.

The factor returns the 7-vector [r_{k*}; ρ] of ``mixture_math`` with a unit noise model, so
gtsam's error ½‖·‖² is the libRSF mixture cost. A camera with a known, fixed pose is folded into
the measurement (a unary factor on the object), which keeps fixed cameras out of the graph.
"""

from __future__ import annotations

import gtsam
import numpy as np

from sceneopt.graph.factors.mixture_math import between_errors, mixture_residual, whiten
from sceneopt.graph.factors.mixture_model import DetectionMixture
from sceneopt.graph.factors.symmetry_alignment import align_to_symmetry
from sceneopt.methods import MixtureMethod


def mixture_custom_factor(
    method: MixtureMethod,
    mixture: DetectionMixture,
    obj_key: int,
    cam_key: int | None = None,
    T_world_cam: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    corners: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """method: "max-sum" or "max" (checked by the caller). Either ``cam_key`` (camera variable)
    or ``T_world_cam`` (4, 4) (fixed camera) must be given. With ``symmetries`` (S, 4, 4) and
    ``corners`` (P, 3) every evaluation uses the symmetry copy of each component nearest the
    current estimate."""
    if (cam_key is None) == (T_world_cam is None):
        raise ValueError("give exactly one of cam_key (camera variable) or T_world_cam (fixed camera)")
    Z = mixture.Z[None]
    R = mixture.sqrt_info[None]
    log_c = mixture.log_c[None]
    valid = np.ones_like(log_c, dtype=bool)
    fixed = None if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)[None]
    sym = None
    if symmetries is not None and corners is not None and np.asarray(symmetries).shape[0] > 1:
        sym = np.asarray(symmetries, dtype=np.float64)
        pts = np.asarray(corners, dtype=np.float64)

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        if fixed is None:
            T_wc = values.atPose3(keys[0]).matrix()[None]
            T_wo = values.atPose3(keys[1]).matrix()[None]
        else:
            T_wc = fixed
            T_wo = values.atPose3(keys[0]).matrix()[None]
        Zc, Rc = Z, R
        if sym is not None:
            Zc, Rc = align_to_symmetry(T_wc, T_wo, Z, R, sym, pts)
        e, H_cam, H_obj = between_errors(T_wc, T_wo, Zc, jacobians=H is not None)
        r = whiten(e, Rc)
        if H is None:
            return mixture_residual(r, log_c, valid, method).residual[0]
        if fixed is None:
            J = np.einsum("nkij,nkjp->nkip", Rc, np.concatenate([H_cam, H_obj], axis=-1))
        else:
            J = np.einsum("nkij,nkjp->nkip", Rc, H_obj)
        out = mixture_residual(r, log_c, valid, method, J)
        jac = out.jacobian[0]
        if fixed is None:
            H[0] = np.ascontiguousarray(jac[:, :6])
            H[1] = np.ascontiguousarray(jac[:, 6:])
        else:
            H[0] = np.ascontiguousarray(jac)
        return out.residual[0]

    keys = [obj_key] if fixed is not None else [cam_key, obj_key]
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(7), gtsam.KeyVector(keys), error_func)
