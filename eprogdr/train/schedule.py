"""GDRNPP's ``flat_and_anneal`` learning-rate factor: linear warm-up, flat, then cosine to 0."""

from __future__ import annotations

import math

from eprogdr.config_io import OptimConfig


def lr_factor(step: int, max_steps: int, optim: OptimConfig) -> float:
    """Multiplier of the base learning rate at ``step`` (0-based)."""
    if step < optim.warmup_steps:
        a = step / max(optim.warmup_steps, 1)
        warm = optim.warmup_factor * (1 - a) + a
    else:
        warm = 1.0
    start = optim.anneal_point * max_steps
    if step < start:
        return warm
    frac = min((step - start) / max(max_steps - start, 1), 1.0)
    return warm * 0.5 * (1.0 + math.cos(math.pi * frac))
