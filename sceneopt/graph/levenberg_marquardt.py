"""Levenberg–Marquardt on SE(3) poses with a caller-supplied batch linearisation.

The caller evaluates every factor in one NumPy pass and returns the Gauss–Newton system in
camera/object block form (``BipartiteSystem``); this loop damps it with λ·diag(H) (Marquardt
scaling, λ updated from the gain ratio as in Nielsen's rule), solves it by a Schur complement,
retracts T ← T·Exp(δ) and accepts or rejects the step. Hand-written because gtsam's own LM can
only call Python factors one by one (≈0.06 ms per detection per linearisation), and building
one gtsam.JacobianFactor per detection per iteration costs more than this whole solve.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from eprogdr.geometry import se3_exp

_DENSE_MAX = 4000
# Coupling matrices up to this many entries (32 MB) are kept dense: cheaper than sparse products.
_DENSE_COUPLING = 4_000_000


@dataclass(frozen=True)
class LMSettings:
    """Stopping and damping rules ("lambda" in this package names gtsam's absolute λ only,
    ``SceneSolverOptions.gtsam_lambda_initial``). damping_initial: damping in units of the initial
    median diagonal entry of H (not gtsam's absolute λ); damping_factor: first growth factor after a
    rejected step (Nielsen's ν, doubled on each further rejection); damping_decrease: the
    largest shrink after a good step (Nielsen's is 1/3; the damped weak gauge mode of a
    many-camera scene converges at μ/(λ_min(H) + μ) per iteration, so λ must fall fast once the
    first, damped steps are in); tolerances as gtsam's
    (relative_tolerance is relative to the total error, so it scales with the number of factors)."""

    max_iterations: int = 100
    damping_initial: float = 1e-2
    damping_factor: float = 2.0
    damping_decrease: float = 0.1
    damping_min: float = 1e-12
    damping_max: float = 1e10
    relative_tolerance: float = 1e-10
    absolute_tolerance: float = 1e-12
    step_tolerance: float = 1e-10


@dataclass(frozen=True, eq=False)
class SceneLMResult:
    """poses: (M, 4, 4) at the solution."""

    poses: np.ndarray
    error: float
    iterations: int


@dataclass(frozen=True, eq=False)
class BipartiteSystem:
    """Gauss–Newton system of a camera–object graph: factors link one camera and one object or
    are unary, so both diagonal parts are block-diagonal. Da: (A, 6, 6), Db: (B, 6, 6),
    ga: (A, 6), gb: (B, 6), W: (6A, 6B) camera–object coupling (dense when small, else sparse)."""

    Da: np.ndarray
    Db: np.ndarray
    ga: np.ndarray
    gb: np.ndarray
    W: np.ndarray | scipy.sparse.csr_matrix


def bipartite_system(
    n_a: int,
    n_b: int,
    slot_a: np.ndarray,
    slot_b: np.ndarray,
    J: np.ndarray,
    r: np.ndarray,
    unary_a: Sequence[tuple[int, np.ndarray, np.ndarray]] = (),
) -> BipartiteSystem:
    """slot_a: (N,) camera slot or −1 (fixed camera: only the object block counts); slot_b: (N,);
    J: (N, m, 12) = [camera | object] columns; r: (N, m); unary_a: (slot, J (m, 6), r (m,))."""
    Ja, Jb = J[:, :, :6], J[:, :, 6:]
    JaT, JbT = np.swapaxes(Ja, 1, 2), np.swapaxes(Jb, 1, 2)
    Da, ga = np.zeros((n_a, 6, 6)), np.zeros((n_a, 6))
    Db, gb = np.zeros((n_b, 6, 6)), np.zeros((n_b, 6))
    np.add.at(Db, slot_b, JbT @ Jb)
    np.add.at(gb, slot_b, (JbT @ r[:, :, None])[..., 0])
    var = slot_a >= 0
    sa, sb = slot_a[var], slot_b[var]
    np.add.at(Da, sa, JaT[var] @ Ja[var])
    np.add.at(ga, sa, (JaT[var] @ r[var][:, :, None])[..., 0])
    for i, Ju, ru in unary_a:
        Da[i] += Ju.T @ Ju
        ga[i] += Ju.T @ ru
    blocks = JaT[var] @ Jb[var]  # (P, 6, 6)
    if 36 * n_a * n_b <= _DENSE_COUPLING:
        W4 = np.zeros((n_a, n_b, 6, 6))
        np.add.at(W4, (sa, sb), blocks)
        return BipartiteSystem(Da, Db, ga, gb, W4.transpose(0, 2, 1, 3).reshape(6 * n_a, 6 * n_b))
    rows = np.broadcast_to((6 * sa[:, None, None] + np.arange(6)[None, :, None]), blocks.shape).ravel()
    cols = np.broadcast_to((6 * sb[:, None, None] + np.arange(6)[None, None, :]), blocks.shape).ravel()
    W = scipy.sparse.coo_matrix((blocks.ravel(), (rows, cols)), shape=(6 * n_a, 6 * n_b)).tocsr()
    return BipartiteSystem(Da, Db, ga, gb, W)


def _block_diag(D: np.ndarray) -> scipy.sparse.csr_matrix:
    n = D.shape[0]
    return scipy.sparse.bsr_matrix((D, np.arange(n), np.arange(n + 1)), shape=(6 * n, 6 * n)).tocsr()


def damping_scale(sys: BipartiteSystem) -> float:
    """Median diagonal entry of H: the unit of λ in the isotropic damping λ·scale·I (Nielsen's
    τ·max diag(H), with the median so that objects seen in many views do not set it)."""
    d = np.concatenate([np.diagonal(sys.Da, axis1=1, axis2=2), np.diagonal(sys.Db, axis1=1, axis2=2)])
    return max(float(np.median(d)), 1e-12) if d.size else 1.0


def _solve(sys: BipartiteSystem, mu: float) -> np.ndarray | None:
    """Step (A + B, 6) of (H + μI) δ = −g: eliminate the larger block-diagonal group (batched
    6x6 inverses), solve the reduced Schur system on the smaller one (dense up to _DENSE_MAX
    unknowns). Every dense matrix stays small: a large multi-threaded OpenBLAS factorisation
    after gtsam has run (its TBB workers hold the cores) was measured 100x slower than
    single-threaded."""
    eye = mu * np.eye(6)
    Da, Db, ga, gb, W = sys.Da + eye, sys.Db + eye, sys.ga, sys.gb, sys.W
    swap = Da.shape[0] < Db.shape[0]
    if swap:
        Da, Db, ga, gb, W = Db, Da, gb, ga, W.T
    dense = isinstance(W, np.ndarray)
    try:
        Da_inv = np.linalg.inv(Da)
        if Db.shape[0] == 0:
            da, db = -(Da_inv @ ga[:, :, None])[..., 0], np.zeros((0, 6))
        else:
            if dense:
                n_a = Da.shape[0]
                Y = (Da_inv @ W.reshape(n_a, 6, -1)).reshape(W.shape)
                S = -(W.T @ Y)
                nb = Db.shape[0]
                S4 = S.reshape(nb, 6, nb, 6)
                S4[np.arange(nb), :, np.arange(nb), :] += Db
            else:
                W = W.tocsr()
                Y = _block_diag(Da_inv) @ W
                S = _block_diag(Db) - W.T @ Y
            rhs = -gb.ravel() + Y.T @ ga.ravel()
            if S.shape[0] <= _DENSE_MAX:
                S = S if dense else S.toarray()
                db = scipy.linalg.cho_solve(
                    scipy.linalg.cho_factor(S, lower=True, check_finite=False), rhs, check_finite=False
                )
            else:
                db = scipy.sparse.linalg.spsolve(scipy.sparse.csc_matrix(S), rhs)
            da = -(Da_inv @ (ga.ravel() + W @ db).reshape(-1, 6, 1))[..., 0]
            db = db.reshape(-1, 6)
    except np.linalg.LinAlgError:
        return None
    out = np.concatenate([db, da]) if swap else np.concatenate([da, db])
    return out if np.all(np.isfinite(out)) else None


class SchurMarginals:
    """Marginal covariances H⁻¹ (6x6 blocks) of a ``BipartiteSystem`` by the same Schur
    complement as the steps: with the larger group a eliminated, S = D_b − Wᵀ D_a⁻¹ W,
    Σ_b = S⁻¹ and Σ_a,i = D_a,i⁻¹ + Y_i S⁻¹ Y_iᵀ (Y = D_a⁻¹ W), linear in the larger group.
    Replaces gtsam.Marginals for the vectorized backend: on a camera–object graph gtsam's
    elimination ends in one dense clique over all variables (6·219 unknowns for 200 views),
    which is superlinear and, multi-threaded after gtsam's TBB workers, slow. Same interface as
    gtsam.Marginals (``marginalCovariance(key)``); raises RuntimeError for a singular system.
    keys: (A + B,) in system order (group a first)."""

    def __init__(self, sys: BipartiteSystem, keys: Sequence[int]):
        Da, Db, W = sys.Da, sys.Db, sys.W
        swap = Da.shape[0] < Db.shape[0]
        if swap:
            Da, Db, W = Db, Da, W.T
        if not isinstance(W, np.ndarray):
            W = W.toarray()
        n_a, n_b = Da.shape[0], Db.shape[0]
        try:
            np.linalg.cholesky(Da)  # positive definite, or the system is singular
            Da_inv = np.linalg.inv(Da)
            if n_b:
                Y = (Da_inv @ W.reshape(n_a, 6, -1)).reshape(W.shape)
                S = -(W.T @ Y)
                S4 = S.reshape(n_b, 6, n_b, 6)
                S4[np.arange(n_b), :, np.arange(n_b), :] += Db
                S_inv = scipy.linalg.cho_solve(
                    scipy.linalg.cho_factor(S, lower=True, check_finite=False), np.eye(6 * n_b)
                )
                Yi = Y.reshape(n_a, 6, 6 * n_b)
                cov_a = Da_inv + Yi @ S_inv @ np.swapaxes(Yi, 1, 2)
                cov_b = S_inv.reshape(n_b, 6, n_b, 6)[np.arange(n_b), :, np.arange(n_b), :]
            else:
                cov_a, cov_b = Da_inv, np.zeros((0, 6, 6))
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise RuntimeError(f"singular Gauss–Newton system ({exc})") from None
        blocks = np.concatenate([cov_b, cov_a]) if swap else np.concatenate([cov_a, cov_b])
        self._cov = dict(zip(keys, blocks, strict=True))

    def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (gtsam's name)
        return self._cov[key]


def levenberg_marquardt(
    poses: np.ndarray,
    linearize: Callable[[np.ndarray], tuple[float, BipartiteSystem]],
    error: Callable[[np.ndarray], float],
    settings: LMSettings,
    on_iteration: Callable[[int, np.ndarray, float], None] | None = None,
) -> SceneLMResult:
    """poses: (M, 4, 4) initial values (cameras then objects, as in the system). ``linearize(X)``
    -> (error, system) with error(X·Exp(δ)) ≈ error + gᵀδ + ½δᵀHδ; ``error(X)`` -> float.

    Damping μ·I with μ = λ·median diag(H) and Nielsen's gain-ratio update. Isotropic (not
    Marquardt's λ·diag(H)) on purpose: a camera whose detections the outlier component explains
    has a tiny, flat curvature, and diagonal scaling would leave its step as unbounded as plain
    Gauss–Newton; the undamped first step (gtsam's absolute λ = 1e-5, negligible next to H's
    ~1e5–1e6 entries) threw such cameras 10–20° into the outliers' basin, where the solve then
    converged slowly to a wrong minimum. A step is accepted when the error does not grow; λ then
    shrinks by max(damping_decrease, 1 − (2ϱ − 1)³) with ϱ = actual / predicted decrease, and
    grows by ν = 2, 4, 8, … after each rejection."""
    X = np.array(poses, dtype=np.float64)
    m = X.shape[0]
    err, system = linearize(X)
    if m == 0:
        return SceneLMResult(X, err, 0)
    # λ is in units of the initial median diagonal of H, held fixed so that the damping stays an
    # isotropic trust region in (radian, metre) tangent units for the whole solve.
    scale = damping_scale(system)
    lam = settings.damping_initial
    it = 0
    while it < settings.max_iterations:
        accepted = False
        first = True
        nu = settings.damping_factor
        g = np.concatenate([system.ga, system.gb]).ravel()
        while lam <= settings.damping_max:
            d = _solve(system, lam * scale)
            if d is not None:
                D = d.reshape(m, 6)
                X_new = X @ se3_exp(D)
                # The first trial of an iteration is usually accepted: linearise there directly
                # (saves one evaluation); after a rejection only the error is computed.
                if first:
                    err_new, system_new = linearize(X_new)
                else:
                    err_new, system_new = error(X_new), None
                first = False
                if np.isfinite(err_new) and err_new <= err:
                    accepted = True
                    # Model decrease L(0) − L(δ) = ½ δᵀ(λ D δ − g) for the damped step.
                    dv = d.ravel()
                    predicted = 0.5 * float(dv @ (lam * scale * dv - g))
                    gain = (err - err_new) / predicted if predicted > 0 else 0.0
                    shrink = max(settings.damping_decrease, 1.0 - (2.0 * gain - 1.0) ** 3)
                    lam = max(lam * shrink, settings.damping_min)
                    break
            lam *= nu
            nu *= 2.0
        if not accepted:
            break
        it += 1
        decrease = err - err_new
        converged = (
            decrease < settings.absolute_tolerance
            or decrease < settings.relative_tolerance * abs(err)
            or float(np.max(np.abs(D))) < settings.step_tolerance
        )
        X = X_new
        err, system = (err_new, system_new) if system_new is not None else linearize(X)
        if on_iteration is not None:
            on_iteration(it, X, err)
        if converged:
            break
    return SceneLMResult(X, err, it)
