"""Patch-PnP's pose parameterisation (GDRNPP): allocentric 6D rotation and SITE translation.

- Rotation: Zhou et al.'s continuous 6D representation (two columns, Gram–Schmidt: ``roma``), predicted
  *allocentrically* — relative to the ray through the object centre — and turned egocentric with
  R_ego = R_ray · R_allo, where R_ray rotates the optical axis ẑ onto t/‖t‖ (Kundu et al. 2018; GDR-Net).
- Translation, SITE (scale-invariant translation estimation, CDPN/GDR-Net): (δx, δy, z_r) with
  c = c_box + δ ∘ (b_w, b_h) the projected centre and t_z = z_r · r, r = output_res / s the zoom.

All functions are batched torch, differentiable, and exact inverses of each other where stated.
"""

from __future__ import annotations

import roma
import torch


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """x (B, 6) = two 3-vectors [a₁, a₂] → (B, 3, 3) with columns n(a₁), z × x, n(a₁ × a₂) (Zhou et al.)."""
    return roma.special_gramschmidt(x.reshape(-1, 2, 3).transpose(-1, -2))


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) → (B, 6): the first two columns, the inverse of :func:`rot6d_to_matrix` on SO(3)."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def ray_rotation(t: torch.Tensor) -> torch.Tensor:
    """(B, 3) → (B, 3, 3): the smallest rotation taking ẑ onto t/‖t‖ (identity on the optical axis)."""
    d = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    z = torch.zeros_like(d)
    z[..., 2] = 1.0
    axis = torch.cross(z, d, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    angle = torch.atan2(sin, d[..., 2:3])
    rotvec = axis / sin.clamp_min(1e-12) * angle
    return roma.rotvec_to_rotmat(rotvec)


def allocentric_to_egocentric(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R_ego (B, 3, 3) = R_ray(t) · R_allo."""
    return ray_rotation(t) @ R_allo


def egocentric_to_allocentric(R_ego: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R_allo (B, 3, 3) = R_ray(t)ᵀ · R_ego."""
    return ray_rotation(t).transpose(-1, -2) @ R_ego


def site_to_translation(
    site: torch.Tensor, center: torch.Tensor, box_wh: torch.Tensor, zoom: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """t (B, 3) metres from SITE (B, 3) = (δx, δy, z_r).

    center (B, 2) crop centre px; box_wh (B, 2) unpadded box size px; zoom (B,) r = output_res / s;
    K (B, 3, 3).
    """
    c = center + site[:, :2] * box_wh
    tz = site[:, 2] * zoom
    x = (c[:, 0] - K[:, 0, 2]) * tz / K[:, 0, 0]
    y = (c[:, 1] - K[:, 1, 2]) * tz / K[:, 1, 1]
    return torch.stack([x, y, tz], dim=-1)


def translation_to_site(
    t: torch.Tensor, center: torch.Tensor, box_wh: torch.Tensor, zoom: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """SITE (B, 3) target of translations t (B, 3): the inverse of :func:`site_to_translation`."""
    uv = (K @ t[..., None])[..., 0]
    c = uv[:, :2] / uv[:, 2:3]
    return torch.cat([(c - center) / box_wh, (t[:, 2] / zoom)[:, None]], dim=-1)


def closest_symmetric(
    R_ref: torch.Tensor, T_gt: torch.Tensor, symmetries: torch.Tensor, n_sym: torch.Tensor | None = None
) -> torch.Tensor:
    """The symmetric equivalent T_gt · S_k (B, 4, 4) whose rotation is nearest R_ref (B, 3, 3).

    symmetries: (B, S, 4, 4) model-frame symmetry transforms, identity first (``symmetry_transforms``),
    padded per RoI; n_sym (B,) how many are real (None: all). Nearest = largest tr(R_refᵀ R_gt R_k),
    i.e. the smallest geodesic angle (GDRNPP's ``get_closest_rot``).
    """
    cand = T_gt[:, None] @ symmetries  # (B, S, 4, 4)
    score = torch.einsum("bij,bsij->bs", R_ref, cand[..., :3, :3])
    if n_sym is not None:
        idx = torch.arange(symmetries.shape[1], device=score.device)[None]
        score = torch.where(idx < n_sym[:, None], score, torch.full_like(score, -torch.inf))
    k = score.argmax(dim=1)
    return cand[torch.arange(cand.shape[0], device=cand.device), k]


def angular_loss(R_est: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """(B,) 1 − cos θ of the rotation between R_est and R_gt (EPro-PnP v2's convention; GDRNPP's is half)."""
    return 1.0 - roma.rotmat_cosine_angle(R_est.transpose(-1, -2) @ R_gt)
