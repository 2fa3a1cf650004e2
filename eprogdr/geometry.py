"""Rigid-transform helpers in NumPy, batched over leading dimensions: the one implementation of
each piece of SE(3) maths in the project (the multi-view layer imports them from here).

Conventions (``docs/conventions.md``): ``T_a_b`` maps points of frame ``b`` into
frame ``a``; tangent vectors follow GTSAM's ``Pose3``: ``T ⊕ ξ = T · Exp(ξ)``, with
``ξ = [ω, v]`` (rotation first). ``se3_exp``/``se3_log`` and the right Jacobians match
``gtsam.Pose3.Expmap``/``Logmap``/``ExpmapDerivative``/``LogmapDerivative`` and are written here
(and tested against gtsam) because ``eprogdr`` must not depend on the optimization side, and the
multi-view layer needs them vectorized over thousands of poses, which gtsam's per-pose Python
calls are not.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-10


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3), t: (..., 3) -> T: (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) rigid -> T^-1 (..., 4, 4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4), pts: (N, 3) -> (..., N, 3)."""
    return np.einsum("...ij,nj->...ni", T[..., :3, :3], pts) + T[..., None, :3, 3]


def project_points(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """K: (3, 3), pts_cam: (..., N, 3) in the camera frame -> pixels (..., N, 2)."""
    uvw = pts_cam @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of R: (..., 3, 3), the cosine clipped to [-1, 1]."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def rotation_error(R: np.ndarray) -> np.ndarray:
    """Max deviation of R: (..., 3, 3) from orthonormality, and +inf where det <= 0."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-2, -1))
    return np.where(np.linalg.det(R) > 0, err, np.inf)


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """True where R: (..., 3, 3) is orthonormal within ``atol`` with det +1 (NaN counts as False)."""
    err = rotation_error(R)
    return np.isfinite(err) & (err <= atol)


def hat(w: np.ndarray) -> np.ndarray:
    """w: (..., 3) -> skew matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: w: (..., 3) axis-angle -> R (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    th2 = np.sum(w * w, -1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-12
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) -> axis-angle (..., 3), angle in [0, pi]; stable near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    th = np.arccos(cos)
    vee = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = np.sin(th)
    scale = np.where(th < 1e-6, 1.0 + th**2 / 6.0, th / np.where(sin < 1e-12, 1.0, sin))
    out = vee * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
    near_pi = th > np.pi - 1e-3
    if np.any(near_pi):
        Rp = R[near_pi]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - np.eye(3) * cos[near_pi][:, None, None]
        diag = np.clip(np.diagonal(S, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        idx = np.arange(len(k))
        axis = S[idx, k, :] / np.sqrt(np.maximum(diag[idx, k], _EPS))[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # Pick the sign consistent with the (small) antisymmetric part.
        sign = np.where(np.sum(axis * vee[near_pi], -1) < 0, -1.0, 1.0)
        out[near_pi] = axis * (sign * th[near_pi])[:, None]
    return out


# Below this angle the closed forms lose digits to cancellation ((θ - sin θ)/θ³ and the Q-block
# coefficients ~ θ⁵/θ⁵); the series are exact to ~θ⁶ ≈ 1e-8 relative there.
_SMALL = 0.05


def _coefficients(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Series-safe scalar coefficients of the SO(3)/SE(3) Jacobians, th: (...,) -> a, b, q2, q3:
    a = (θ - sin θ)/θ³, b = (1 - cos θ)/θ², and the two higher ones of Barfoot's Q block."""
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    t2, s, c = t * t, np.sin(t), np.cos(t)
    th2 = th * th
    th4 = th2 * th2
    b = np.where(small, 0.5 - th2 / 24.0 + th4 / 720.0, (1.0 - c) / t2)
    a = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0, (t - s) / (t2 * t))
    q2 = np.where(small, 1.0 / 24.0 - th2 / 720.0 + th4 / 40320.0, (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2))
    q3 = np.where(
        small, 1.0 / 120.0 - th2 / 2520.0 + th4 / 120960.0, (2.0 * t - 3.0 * s + t * c) / (2.0 * t2 * t2 * t)
    )
    return a, b, q2, q3


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """J_l(ω) = I + b W + a W², (..., 3, 3)."""
    a, b, _, _ = _coefficients(np.linalg.norm(w, axis=-1))
    W = hat(w)
    return np.eye(3) + b[..., None, None] * W + a[..., None, None] * (W @ W)


def _so3_left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """J_l⁻¹(ω) = I − ½W + (1/θ² − cot(θ/2)/(2θ)) W², (..., 3, 3), closed form (no linear solve).

    cot(θ/2) stands for (1 + cos θ)/sin θ, which is 0/0 at θ = π."""
    th = np.linalg.norm(w, axis=-1)
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    series = 1.0 / 12.0 + th**2 / 720.0 + th**4 / 30240.0
    d = np.where(small, series, 1.0 / t**2 - 0.5 / (t * np.tan(0.5 * t)))
    W = hat(w)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi: (..., 6) = [ω, v] -> T (..., 4, 4), as ``gtsam.Pose3.Expmap``."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    return make_pose(so3_exp(w), np.einsum("...ij,...j->...i", _so3_left_jacobian(w), v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) -> xi (..., 6) = [ω, v], as ``gtsam.Pose3.Logmap``; v = J_l⁻¹(ω) t."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    v = (_so3_left_jacobian_inverse(w) @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([w, v], -1)


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(ξ): (..., 6, 6) of ξ: (..., 6), [ω, v] ordering (Barfoot's Q block:
    T. D. Barfoot, *State Estimation for Robotics*, Cambridge University Press 2017)."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    a, b, q2, q3 = (x[..., None, None] for x in _coefficients(np.linalg.norm(w, axis=-1)))
    W, Vh = hat(w), hat(v)
    WW = W @ W
    J3 = np.eye(3) + b * W + a * WW
    WV, VW = W @ Vh, Vh @ W
    WVW = WV @ W
    Q = 0.5 * Vh + a * (WV + VW + WVW) + q2 * (WW @ Vh + VW @ W - 3.0 * WVW) + q3 * (WVW @ W + W @ WVW)
    J = np.zeros(xi.shape[:-1] + (6, 6))
    J[..., :3, :3] = J3
    J[..., 3:, 3:] = J3
    J[..., 3:, :3] = Q
    return J


def se3_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian J_r(ξ) = J_l(-ξ): (..., 6, 6), as ``gtsam.Pose3.ExpmapDerivative``."""
    return se3_left_jacobian(-np.asarray(xi, dtype=np.float64))


def se3_right_jacobian_inverse(xi: np.ndarray) -> np.ndarray:
    """J_r⁻¹(ξ): (..., 6, 6), as ``gtsam.Pose3.LogmapDerivative`` (block-triangular inverse);
    ``Log(Exp(ξ) Exp(δ)) ≈ ξ + J_r⁻¹(ξ) δ``."""
    xi = np.asarray(xi, dtype=np.float64)
    J = se3_right_jacobian(xi)
    Ainv = _so3_left_jacobian_inverse(-xi[..., :3])  # J_r(ω)⁻¹ = J_l(−ω)⁻¹
    out = np.zeros_like(J)
    out[..., :3, :3] = Ainv
    out[..., 3:, 3:] = Ainv
    out[..., 3:, :3] = -Ainv @ J[..., 3:, :3] @ Ainv
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (..., 6, 6) of T (..., 4, 4) in GTSAM order [ω, v]: Exp(Ad_T ξ) = T Exp(ξ) T^-1."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., 3:, :3] = hat(T[..., :3, 3]) @ R
    return Ad


def bbox_corners(bbox_min: np.ndarray, bbox_size: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box given its min corner and size."""
    lo = np.asarray(bbox_min, dtype=np.float64)
    hi = lo + np.asarray(bbox_size, dtype=np.float64)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at
    ``target``, image "up" = world +z. ``roll`` (rad) rotates the camera about its optical axis,
    positive from image x towards image y (clockwise as seen from behind the camera, so the
    image content turns counter-clockwise). A view along ±z, where "up" is undefined, is refused."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    y = -up + np.dot(up, z) * z  # image y points down: minus world up, made orthogonal to the view ray
    norm = np.linalg.norm(y)
    if norm < 1e-9:
        raise ValueError("look_at: the view direction is parallel to world +z, so image up is undefined")
    y /= norm
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    c, s = np.cos(roll), np.sin(roll)
    R_roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_pose(R @ R_roll, eye)


def nearest_symmetry(M: np.ndarray, symmetries: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """argmin_S Σ_i ‖M S p_i − p_i‖² (CosyPose's S* criterion: Labbé et al., ECCV 2020).

    M: (..., 4, 4) relative pose; symmetries: (S, 4, 4); corners: (P, 3) -> index (...,). For two
    poses T1, T2 of one object, ``M = T2⁻¹ T1`` gives the copy ``T1 S`` nearest ``T2`` (a rigid
    ``T2`` does not change distances). The squared distance is expanded so that no (..., S, P, 3)
    array is formed: with M = (R, t) and q_i = S p_i, Σ_i ‖M q_i − p_i‖² = Σ_i ‖q_i‖² + 2 tᵀR Σ_i q_i
    − 2 ⟨R, Σ_i p_i q_iᵀ⟩ + (terms without S): one (..., 12) x (12, S) product.
    """
    M = np.asarray(M, dtype=np.float64)
    symmetries = np.asarray(symmetries, dtype=np.float64)
    corners = np.asarray(corners, dtype=np.float64)
    q = np.einsum("sij,pj->spi", symmetries[:, :3, :3], corners) + symmetries[:, None, :3, 3]  # (S, P, 3)
    c = np.einsum("spi,spi->s", q, q)
    Q = q.sum(axis=1)  # (S, 3)
    P = np.einsum("pi,spj->sij", corners, q)  # Σ_i p_i q_iᵀ: (S, 3, 3)
    R, t = M[..., :3, :3], M[..., :3, 3]
    u = (np.swapaxes(R, -1, -2) @ t[..., None])[..., 0]  # Rᵀt, so tᵀR Q = uᵀQ
    feats = np.concatenate([u, R.reshape(R.shape[:-2] + (9,))], axis=-1)  # (..., 12)
    W = np.concatenate([2.0 * Q.T, -2.0 * P.reshape(-1, 9).T], axis=0)  # (12, S)
    return np.argmin(feats @ W + c, axis=-1)


def projection_information(
    T_cam_obj: np.ndarray, K: np.ndarray, points: np.ndarray, sigma_px: float, min_depth: float | None = None
) -> np.ndarray:
    """(6, 6) Fisher information of the pixel projections of ``points`` (P, 3, model frame, metres)
    about the body-frame tangent ξ = [ω, v] of ``T_cam_obj · Exp(ξ)`` (GTSAM's convention), under
    isotropic pixel noise ``sigma_px``: Σ_i J_iᵀ J_i / σ², J_i = ∂π(K T Exp(ξ) p_i)/∂ξ — the inverse
    of the Cramér-Rao bound of the pose from these points. With ``min_depth``, points at depth ≤ it
    count nothing (all zero when none is in front); without, every point counts (they must be in
    front)."""
    T = np.asarray(T_cam_obj, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    pts = np.asarray(points, dtype=np.float64)
    pc = pts @ R.T + t
    if min_depth is not None:
        front = pc[:, 2] > min_depth
        if not front.any():
            return np.zeros((6, 6))
        pts, pc = pts[front], pc[front]
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    J_proj = np.zeros((len(pc), 2, 3))
    J_proj[:, 0, 0] = fx / z
    J_proj[:, 0, 2] = -fx * x / z**2
    J_proj[:, 1, 1] = fy / z
    J_proj[:, 1, 2] = -fy * y / z**2
    # d p_cam / d ξ = R [-[p]x, I] for p_cam = R Exp(ξ) p + t
    J_pt = np.concatenate([-R @ hat(pts), np.broadcast_to(R, (len(pc), 3, 3))], axis=2)  # (P, 3, 6)
    J = np.einsum("pij,pjk->pik", J_proj, J_pt).reshape(-1, 6)
    return J.T @ J / sigma_px**2


# ------------------------------------------------------------------------------------------ validation
# The one set of rules for the poses, rotations and intrinsics a user gives (files, the API). Each
# check raises InputError naming ``path`` and ``field``, ``where`` (e.g. ``"im_id 3"``) prefixing the
# message. The loaders (``eprogdr.bop``, ``sceneopt.inputs``), the estimator and PnP all call these.

ROTATION_TOL = 1e-4
"""Largest ``max |RᵀR − I|`` of a rotation given as input: BOP files store rotations with about 6
decimals; 1e-4 accepts those and refuses real garbage."""
MAX_TRANSLATION_M = 1e4
"""Largest translation component of an input pose (10 km): a larger one is another unit."""
FOCAL_RANGE_PX = (1.0, 1e6)
"""Focal lengths outside this range (pixels) are no camera: a typo or another unit."""
MAX_IMAGE_SIDE_PX = 100_000
"""Largest plausible image side (pixels): principal points and boxes beyond it are refused."""
MAX_SKEW = 0.1
"""Largest ``|K[0, 1]| / f_x`` (real cameras have none)."""
PRINCIPAL_POINT_MIDDLE = (0.25, 0.75)
"""The principal point lies in this fraction of the image's width and height (its middle half). One
outside it means K was calibrated for another resolution (a resized or cropped image), which would
put every pose off."""


def _prefix(where: str | None) -> str:
    return f"{where}: " if where else ""


def _input_error(message: str, path, field: str | None, where: str | None):
    from eprogdr.errors import InputError  # the maths above has no error types; only the checks do

    return InputError(_prefix(where) + message, path=path, field=field)


def _finite_array(
    value, shape: tuple[int, ...], path, field: str, where: str | None, what: str
) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        arr = None
    if arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
        bad_shape = arr is not None and arr.shape != shape
        got = f"shape {arr.shape}" if bad_shape else "non-finite or non-numeric values"
        raise _input_error(f"expected a finite {shape} {what}, got {got}", path, field, where)
    return arr


def rotation_problem(R: np.ndarray, tol: float = ROTATION_TOL) -> str | None:
    """Why the finite (3, 3) R is no rotation (``max |RᵀR − I| > tol`` or a reflection), or None."""
    err = float(rotation_error(R))
    if err <= tol:
        return None
    detail = "determinant <= 0 (a reflection)" if np.isinf(err) else f"max |R^T R - I| = {err:.2e}"
    return f"not a rotation matrix ({detail}; tolerance {tol:g})"


def check_rotation(
    R, *, path=None, field: str = "R", where: str | None = None, tol: float = ROTATION_TOL
) -> np.ndarray:
    """R as a finite (3, 3) float64 rotation, or InputError (see :func:`rotation_problem`)."""
    R = _finite_array(R, (3, 3), path, field, where, "rotation")
    problem = rotation_problem(R, tol)
    if problem is not None:
        raise _input_error(problem, path, field, where)
    return R


def check_pose(
    T,
    *,
    path=None,
    field: str = "T",
    where: str | None = None,
    tol: float = ROTATION_TOL,
    max_translation_m: float = MAX_TRANSLATION_M,
) -> np.ndarray:
    """T as a finite (4, 4) float64 rigid transform in metres, or InputError: the rotation block a
    rotation (``tol``), the last row 0 0 0 1, the translation within ``max_translation_m``."""
    T = _finite_array(T, (4, 4), path, field, where, "pose")
    problem = rotation_problem(T[:3, :3], tol)
    if problem is not None:
        raise _input_error(f"not a rigid transform: its rotation block is {problem}", path, field, where)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-8):
        raise _input_error(
            f"not a rigid transform: its last row is {T[3].tolist()}, not 0 0 0 1", path, field, where
        )
    if np.abs(T[:3, 3]).max() > max_translation_m:
        raise _input_error(
            f"translation {T[:3, 3].tolist()} is beyond {max_translation_m:g} m: poses are in metres",
            path,
            field,
            where,
        )
    return T


def pinhole_violations(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The structural rule of intrinsics, per matrix of finite K (B, 3, 3): (not_pinhole, singular),
    each (B,) bool, True where it is broken.

    A pinhole K is ``[[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]]`` with ``f_x, f_y > 0``: ``not_pinhole``
    where the bottom row is not 0 0 1, ``singular`` where ``f_x <= 0``, ``f_y <= 0`` or ``K[1,0] != 0``.
    PnP needs no more (an extreme focal length fails only its RoI there); every input K also passes
    :func:`check_intrinsics`, which applies this rule first.
    """
    K = np.asarray(K, dtype=np.float64)
    not_pinhole = ~np.all(np.abs(K[:, 2] - [0.0, 0.0, 1.0]) <= 1e-9, axis=-1)
    singular = ~((K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (K[:, 1, 0] == 0))
    return not_pinhole, singular


def check_intrinsics(
    K,
    image_size: tuple[int, int] | None = None,
    *,
    path=None,
    field: str = "K",
    where: str | None = None,
) -> np.ndarray:
    """K as finite (3, 3) float64 pixel intrinsics of a real camera, or InputError.

    The rule (one for every loader and the estimator): :func:`pinhole_violations`; focal lengths in
    ``FOCAL_RANGE_PX``; skew ``|s| <= MAX_SKEW · f_x``; the principal point in ``(0, MAX_IMAGE_SIDE_PX)``
    and, with ``image_size`` = (width, height), in the image's middle half (``PRINCIPAL_POINT_MIDDLE``).
    """
    K = _finite_array(K, (3, 3), path, field, where, "intrinsics matrix")
    not_pinhole, singular = pinhole_violations(K[None])
    if not_pinhole[0] or singular[0]:
        raise _input_error(
            f"expected fx, fy > 0, K[1,0] = 0 and last row 0 0 1, got {K.tolist()}", path, field, where
        )
    lo, hi = FOCAL_RANGE_PX
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (lo <= fx <= hi and lo <= fy <= hi):
        raise _input_error(
            f"focal lengths f_x {fx:g}, f_y {fy:g} px outside [{lo:g}, {hi:g}] (intrinsics in pixels)",
            path,
            field,
            where,
        )
    if abs(K[0, 1]) > MAX_SKEW * fx:
        raise _input_error(
            f"skew K[0,1] = {K[0, 1]:g} is more than {MAX_SKEW:g} f_x (real cameras have none)",
            path,
            field,
            where,
        )
    if not (0.0 < cx < MAX_IMAGE_SIDE_PX and 0.0 < cy < MAX_IMAGE_SIDE_PX):
        raise _input_error(
            f"principal point ({cx:g}, {cy:g}) outside (0, {MAX_IMAGE_SIDE_PX}) px", path, field, where
        )
    if image_size is not None:
        W, H = image_size
        a, b = PRINCIPAL_POINT_MIDDLE
        if not (a * W < cx < b * W and a * H < cy < b * H):
            raise _input_error(
                f"principal point ({cx:g}, {cy:g}) lies outside the middle half of the {W}x{H} image: "
                "the intrinsics are for another image size",
                path,
                field,
                where,
            )
    return K
