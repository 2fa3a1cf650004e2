"""The training losses of both phases (GDR-Net: Wang et al., CVPR 2021; GDRNPP's
code, github.com/shanice-l/gdrnpp_bop2022; and EPRO-GDR's phase-2 changes), one function each.

Every term returns a scalar; :func:`total_loss` weights them by :class:`LossWeights` and skips terms of
weight 0 (their inputs may not exist, e.g. EPro-PnP outputs in phase 1). Pose terms on symmetric objects
use the symmetric ground truth nearest the prediction (GDRNPP's ``get_closest_rot``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from eprogdr.net.model import NetworkOutput
from eprogdr.net.pose_decoding import angular_loss, closest_symmetric
from eprogdr.pnp.layer import EProPnPOutput
from eprogdr.pnp.pose_vector import yvec_to_matrix
from eprogdr.train.config import LossWeights


@dataclass(frozen=True, eq=False)
class ObjectTensors:
    """Per-class constants on the training device: model_points (C, P, 3); symmetries (C, S, 4, 4) padded
    with identities; n_sym (C,) real counts."""

    model_points: torch.Tensor
    symmetries: torch.Tensor
    n_sym: torch.Tensor


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Σ |pred − target| over masked pixels / mask count, summed over channels (GDRNPP's loss_coor_x+y+z).

    pred, target (B, C, R, R); mask (B, R, R).
    """
    m = mask[:, None]
    return ((pred - target).abs() * m).sum() / m.sum().clamp_min(1.0)


def region_loss(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the 1 + num_regions region logits (B, 1 + num_regions, R, R) on the masked pixels,
    labels (B, R, R)."""
    ce = F.cross_entropy(logits, labels, reduction="none")
    return (ce * mask).sum() / mask.sum().clamp_min(1.0)


def point_matching_loss(R_est: torch.Tensor, R_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """GDRNPP's PM_R loss: 3 · mean L1 between model points (B, P, 3) rotated by R_est and by R_gt."""
    return 3.0 * ((points @ R_est.transpose(-1, -2)) - (points @ R_gt.transpose(-1, -2))).abs().mean()


def total_loss(
    weights: LossWeights,
    out: NetworkOutput,
    batch: dict[str, torch.Tensor],
    objects: ObjectTensors,
    pnp: EProPnPOutput | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum and the unweighted terms (floats, for the logs).

    batch: the ``RoiDataset`` fields (collated). pnp: the EProPnP training forward (phase 2).
    """
    head = out.head
    visib, amodal = batch["mask_visib"], batch["mask_amodal"]
    T_gt = batch["T_cam_obj"]
    cls = batch["class_index"]
    terms: dict[str, torch.Tensor] = {}
    if weights.coord:
        terms["coord"] = masked_l1(head.xyz, batch["xyz"], visib)
    if weights.mask_visib:
        terms["mask_visib"] = (head.mask_visib - visib).abs().mean()
    if weights.mask_amodal:
        terms["mask_amodal"] = (head.mask_amodal - amodal).abs().mean()
    if weights.region:
        terms["region"] = region_loss(head.region, batch["region"], visib)
    syms, n_sym = objects.symmetries[cls], objects.n_sym[cls]
    if weights.point_matching:
        T_sym = closest_symmetric(out.R.detach(), T_gt, syms, n_sym)
        terms["point_matching"] = point_matching_loss(out.R, T_sym[:, :3, :3], objects.model_points[cls])
    if weights.centroid:
        terms["centroid"] = (out.site[:, :2] - batch["site"][:, :2]).abs().mean()
    if weights.z:
        terms["z"] = (out.site[:, 2] - batch["site"][:, 2]).abs().mean()
    if weights.kl or weights.rotation or weights.translation:
        if pnp is None:
            raise ValueError("the KL, rotation and translation losses need the EProPnP forward")
        if weights.kl:
            terms["kl"] = pnp.loss_kl
        if weights.rotation:
            T_plus = yvec_to_matrix(pnp.y_plus)
            T_sym = closest_symmetric(T_plus[:, :3, :3].detach(), T_gt, syms, n_sym)
            terms["rotation"] = angular_loss(T_plus[:, :3, :3], T_sym[:, :3, :3]).mean()
        if weights.translation:
            terms["translation"] = pnp.loss_t
    total = sum(getattr(weights, k) * torch.nan_to_num(v, nan=0.0) for k, v in terms.items())
    return total, {k: float(v.detach()) for k, v in terms.items()}
