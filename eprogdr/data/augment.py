"""Colour augmentation of RoI crops (torchvision v2), a lighter stand-in for GDRNPP's imgaug sequence.

GDRNPP applies a strong imgaug chain with probability 0.8 (``COLOR_AUG_PROB``); imgaug is unmaintained,
so the same kinds of change — brightness, contrast, saturation, hue, grey, blur, sensor noise — come
from torchvision here. Draws use a seeded torch generator state so that a sample is a function of
(seed, epoch, index) whatever the number of loader workers.
"""

from __future__ import annotations

import torch
from torchvision.transforms import v2


def color_augmentation() -> v2.Transform:
    """The chain applied to a (3, H, W) uint8 crop."""
    return v2.Compose(
        [
            v2.ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.05),
            v2.RandomGrayscale(p=0.1),
            v2.RandomApply([v2.GaussianBlur(kernel_size=5, sigma=(0.1, 1.2))], p=0.3),
        ]
    )


def augment(img: torch.Tensor, transform: v2.Transform, seed: int, noise_std: float = 4.0) -> torch.Tensor:
    """(3, H, W) uint8 → float [0, 1] after ``transform`` and Gaussian noise of up to ``noise_std`` /255."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        out = transform(img).float()
        out = out + torch.randn_like(out) * (torch.rand(()) * noise_std)
    return (out / 255.0).clamp_(0.0, 1.0)
