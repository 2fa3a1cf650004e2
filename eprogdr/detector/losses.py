"""CenterNet's losses: penalty-reduced focal loss on the heatmaps, L1 on size and offset at the centres."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from eprogdr.detector.config import DetectorLossWeights
from eprogdr.detector.model import DetectorOutput


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0
) -> torch.Tensor:
    """Zhou et al. (2019) eq. 1: −Σ (1−p)^α log p at peaks (target = 1), −Σ (1−y)^β p^α log(1−p)
    elsewhere, over the number of peaks (at least 1). Log-probabilities from log-sigmoid (stable)."""
    logits = logits.float()
    p = torch.sigmoid(logits)
    log_p, log_1p = F.logsigmoid(logits), F.logsigmoid(-logits)
    pos = target.ge(1.0).float()
    pos_loss = ((1 - p) ** alpha * log_p * pos).sum()
    neg_loss = ((1 - target) ** beta * p**alpha * log_1p * (1 - pos)).sum()
    return -(pos_loss + neg_loss) / pos.sum().clamp_min(1.0)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 over the cells where ``mask`` (B, Ho, Wo) is 1, both channels summed (CenterNet)."""
    m = mask[:, None].float()
    return (F.l1_loss(pred.float() * m, target * m, reduction="sum")) / mask.sum().clamp_min(1e-4)


def detector_loss(
    weights: DetectorLossWeights, out: DetectorOutput, batch: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, float]]:
    terms = {
        "heatmap": focal_loss(out.heatmap, batch["heatmap"]),
        "size": masked_l1(out.size, batch["size"], batch["reg_mask"]),
        "offset": masked_l1(out.offset, batch["offset"], batch["reg_mask"]),
    }
    total = (
        weights.heatmap * terms["heatmap"] + weights.size * terms["size"] + weights.offset * terms["offset"]
    )
    return total, {k: float(v.detach()) for k, v in terms.items()}
