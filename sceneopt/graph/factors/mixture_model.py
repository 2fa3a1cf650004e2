"""A detection's mixture in the form the factors evaluate: component means, square-root
information matrices and log scales, validated, and padded into batches.

Component k (the outlier component last) has mean ``Z_k = T_cam_obj``, covariance Σ_k = L_k L_kᵀ,
square-root information R_k = L_k⁻¹ (Λ_k = R_kᵀ R_k) and scale ``log c_k = log w_k + log det R_k``
(the common (2π)^{-3} is dropped, as in libRSF: Pfeifer et al., RA-L 2021).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import check_pose, is_rotation
from sceneopt.problem import SceneDetection


@dataclass(frozen=True, eq=False)
class DetectionMixture:
    """Z: (K, 4, 4) component means T_cam_obj; sqrt_info: (K, 6, 6); log_c: (K,);
    weights: (K,). The last component is the outlier component."""

    detection_index: int
    Z: np.ndarray
    covariance: np.ndarray
    sqrt_info: np.ndarray
    log_c: np.ndarray
    weights: np.ndarray

    @property
    def num_components(self) -> int:
        return int(self.Z.shape[0])


def sqrt_information(cov: np.ndarray, where: str) -> tuple[np.ndarray, float]:
    """Validate a (6, 6) covariance (InputError naming ``where``) -> (R = L⁻¹, log det R)."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise InputError(f"expected a finite (6, 6) covariance, got shape {cov.shape}", field=where)
    if not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
        raise InputError("covariance must be symmetric", field=where)
    try:
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        raise InputError("covariance must be symmetric positive definite", field=where) from None
    R = np.linalg.solve(L, np.eye(6))
    if not np.all(np.isfinite(R)):
        raise InputError("covariance is numerically singular", field=where)
    return R, float(-np.sum(np.log(np.diag(L))))


def detection_mixture(det: SceneDetection) -> DetectionMixture:
    """Validate a detection's components (+ outlier) and precompute R_k, log c_k."""
    where = f"detections[{det.index}]"
    if len(det.components) == 0:
        raise InputError("a detection needs at least one component", field=f"{where}.components")
    Z, covs, Rs, logc, ws = [], [], [], [], []
    for k, comp in enumerate(det.components):
        cw = f"{where}.components[{k}]"
        w = float(comp.weight)
        if not (np.isfinite(w) and w > 0.0):
            raise InputError(f"weight must be finite and > 0, got {w}", field=f"{cw}.weight")
        R, logdet = sqrt_information(comp.covariance, f"{cw}.covariance")
        Z.append(check_pose(comp.T_cam_obj, field=f"{cw}.T_cam_obj"))
        covs.append(np.asarray(comp.covariance, dtype=np.float64))
        Rs.append(R)
        logc.append(np.log(w) + logdet)
        ws.append(w)
    wo = float(det.outlier_weight)
    if not (np.isfinite(wo) and 0.0 <= wo < 1.0):
        raise InputError(f"must be in [0, 1), got {wo}", field=f"{where}.outlier_weight")
    if wo > 0.0:
        R, logdet = sqrt_information(det.outlier_covariance, f"{where}.outlier_covariance")
        Z.append(Z[0])
        covs.append(np.asarray(det.outlier_covariance, dtype=np.float64))
        Rs.append(R)
        logc.append(np.log(wo) + logdet)
        ws.append(wo)
    total = sum(ws)
    if abs(total - 1.0) > 1e-6:
        raise InputError(f"component and outlier weights must sum to 1, got {total:.6g}", field=where)
    return DetectionMixture(
        det.index, np.stack(Z), np.stack(covs), np.stack(Rs), np.asarray(logc), np.asarray(ws)
    )


@dataclass(frozen=True, eq=False)
class MixtureBatch:
    """N detections padded to K components. Z: (N, K, 4, 4); sqrt_info: (N, K, 6, 6);
    log_c: (N, K) with -inf on padding; valid: (N, K) bool."""

    Z: np.ndarray
    sqrt_info: np.ndarray
    log_c: np.ndarray
    valid: np.ndarray


def stack_mixtures(mixtures: Sequence[DetectionMixture]) -> MixtureBatch:
    """Pad mixtures to a common K (padding: identity pose, identity R, log c = -inf)."""
    n = len(mixtures)
    k = max((m.num_components for m in mixtures), default=1)
    Z = np.broadcast_to(np.eye(4), (n, k, 4, 4)).copy()
    R = np.broadcast_to(np.eye(6), (n, k, 6, 6)).copy()
    logc = np.full((n, k), -np.inf)
    valid = np.zeros((n, k), dtype=bool)
    for i, m in enumerate(mixtures):
        kk = m.num_components
        Z[i, :kk], R[i, :kk], logc[i, :kk], valid[i, :kk] = m.Z, m.sqrt_info, m.log_c, True
    return MixtureBatch(Z, R, logc, valid)


def detection_mixtures(dets: Sequence[SceneDetection]) -> list[DetectionMixture]:
    """``detection_mixture`` for many detections, validated in one batch (the per-detection path
    runs only to name the culprit when a check fails)."""
    comps = [(det, c) for det in dets for c in det.components]
    outl = [det for det in dets if float(det.outlier_weight) > 0.0]
    ok = len(comps) > 0 and all(len(det.components) > 0 for det in dets)
    if ok:
        try:
            cov = np.array(
                [c.covariance for _, c in comps] + [d.outlier_covariance for d in outl], dtype=np.float64
            )
            T = np.array([c.T_cam_obj for _, c in comps], dtype=np.float64)
            w = np.array([float(c.weight) for _, c in comps] + [float(d.outlier_weight) for d in outl])
        except (ValueError, TypeError):
            ok = False
    if ok:
        ok = (
            cov.shape[1:] == (6, 6)
            and T.shape[1:] == (4, 4)
            and np.all(np.isfinite(cov))
            and np.all(np.isfinite(T))
            and np.all(np.isfinite(w))
            and np.all(w > 0)
            and bool(np.all(is_rotation(T[:, :3, :3], 1e-5)))
        )
    if ok:
        asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(1, 2))
        ok = bool(np.all(asym <= 1e-6 * np.abs(cov).max(axis=(1, 2)) + 1e-12))
    if ok:
        try:
            L = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, -1, -2)))
            R = np.linalg.inv(L)
            ok = bool(np.all(np.isfinite(R)))
        except np.linalg.LinAlgError:
            ok = False
    if not ok:
        return [detection_mixture(det) for det in dets]
    logdet = -np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
    logc = np.log(w) + logdet
    n_comp = len(comps)
    T_all = np.concatenate([T, np.zeros((len(outl), 4, 4))])
    out, i, j = [], 0, n_comp
    for det in dets:
        k = len(det.components)
        if float(det.outlier_weight) > 0.0:
            sl = np.append(np.arange(i, i + k), j)
            T_all[j] = T[i]
            j += 1
        else:
            sl = np.arange(i, i + k)
        i += k
        ws = w[sl]
        if not 0.0 <= float(det.outlier_weight) < 1.0 or abs(float(ws.sum()) - 1.0) > 1e-6:
            detection_mixture(det)  # raises with the detection's name
        out.append(DetectionMixture(det.index, T_all[sl], cov[sl], R[sl], logc[sl], ws))
    return out
