"""The internal pose vector ``y = [t (3), q_wxyz (4)]`` of the PnP solver, batched.

``y`` describes ``T_cam_obj``: ``x_cam = R(q) X_obj + t``. The quaternion is scalar first (as in
EPro-PnP); roma is scalar last (xyzw), so every call into roma goes through ``wxyz_to_xyzw``.

roma does the conversions (matrix ↔ quaternion, rotation vectors). Two hot-path formulas are written
out instead: ``quaternion_to_rotation`` and ``apply_increment`` run once per solver iteration, and the
explicit forms are ~10 tensor ops where roma's generic code is several times more, which dominated
the solver's time at small N (tests check both against roma / the quaternion product).

The local 6-DoF increment ``δ = [δt (3), δθ (3)]`` is EPro-PnP's (Chen et al., CVPR 2022):
``t ← t + δt`` and ``q ← normalize(q + T(q) δθ)``. Since ``T(q) δθ = (0, −δθ) ⊗ q``, the rotation
part is a *left* (camera-frame) rotation by ``−2 δθ`` to first order, so ``∂x_cam/∂δθ = [2 R X]_×``.
"""

from __future__ import annotations

import roma
import torch


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) scalar-first -> scalar-last (roma's order)."""
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) scalar-last -> scalar-first."""
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def quaternion_to_rotation(q_wxyz: torch.Tensor) -> torch.Tensor:
    """q_wxyz: (..., 4), unit or not (normalised here) -> R: (..., 3, 3).

    R = (w² − |v|²) I + 2 v vᵀ + 2 w [v]_× for the unit quaternion (w, v).
    """
    q = q_wxyz / q_wxyz.norm(dim=-1, keepdim=True)
    w, v = q[..., :1, None], q[..., 1:]
    vvt = v[..., :, None] * v[..., None, :]
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    skew = (v @ _LEVI_CIVITA.to(q)).unflatten(-1, (3, 3))
    return (w * w - (v * v).sum(-1)[..., None, None]) * eye + 2.0 * vvt + 2.0 * w * skew


# [v]_× = Σ_k v_k E_k: the generators of so(3) as a (3, 9) matrix.
_LEVI_CIVITA = torch.tensor(
    [[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]],
    dtype=torch.float64,
)


def rotation_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R: (..., 3, 3) -> q_wxyz (..., 4), sign fixed so that q_w >= 0."""
    q = xyzw_to_wxyz(roma.rotmat_to_unitquat(R))
    return torch.where(q[..., :1] < 0, -q, q)


def yvec_to_matrix(y: torch.Tensor) -> torch.Tensor:
    """y: (..., 7) = [t, q_wxyz] -> T_cam_obj: (..., 4, 4)."""
    T = torch.zeros(y.shape[:-1] + (4, 4), dtype=y.dtype, device=y.device)
    T[..., :3, :3] = quaternion_to_rotation(y[..., 3:])
    T[..., :3, 3] = y[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_yvec(T_cam_obj: torch.Tensor) -> torch.Tensor:
    """T_cam_obj: (..., 4, 4) -> y: (..., 7) with q_w >= 0."""
    return torch.cat([T_cam_obj[..., :3, 3], rotation_to_quaternion(T_cam_obj[..., :3, :3])], dim=-1)


def quaternion_increment_matrix(q_wxyz: torch.Tensor) -> torch.Tensor:
    """EPro-PnP's ``T(q)``: q_wxyz (..., 4) -> (..., 4, 3) with ``T(q) δθ = (0, −δθ) ⊗ q``."""
    w, x, y, z = q_wxyz.unbind(-1)
    rows = [
        torch.stack([x, y, z], dim=-1),
        torch.stack([-w, -z, y], dim=-1),
        torch.stack([z, -w, -x], dim=-1),
        torch.stack([-y, x, -w], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def apply_increment(y: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """The solver's local update ``y ⊕ δ``. y: (..., 7), delta: (..., 6) = [δt, δθ] -> (..., 7).

    q + T(q) δθ = q + (0, −δθ) ⊗ q = (w + δθ·v, v − w δθ − δθ × v), then normalised.
    """
    q = y[..., 3:]
    w, v = q[..., :1], q[..., 1:]
    d = delta[..., 3:]
    q_new = torch.cat([w + (d * v).sum(-1, keepdim=True), v - w * d - torch.linalg.cross(d, v, dim=-1)], -1)
    q_new = q_new / q_new.norm(dim=-1, keepdim=True)
    return torch.cat([y[..., :3] + delta[..., :3], q_new], dim=-1)
