"""Configuration of the training crops and augmentation (light: no torch import)."""

from __future__ import annotations

from dataclasses import dataclass

from eprogdr.errors import InputError


@dataclass(frozen=True)
class RoiDataConfig:
    """Crops and augmentation (GDRNPP's defaults). The resolutions are the network's (``NetworkConfig``).

    pad: crop side = pad · max(w, h). dzi_shift, dzi_scale: uniform DZI ranges (training).
    min_visib_fract, min_px_visib: instance filters. color_aug_prob: chance of the colour chain.
    """

    pad: float = 1.5
    dzi_shift: float = 0.25
    dzi_scale: float = 0.25
    min_visib_fract: float = 0.3
    min_px_visib: int = 64
    color_aug_prob: float = 0.8

    def __post_init__(self) -> None:
        v = self.min_px_visib
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError(f"expected an integer >= 0, got {v!r}", field="min_px_visib")
        for name in ("dzi_shift", "dzi_scale", "min_visib_fract", "color_aug_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"expected a number in [0, 1], got {getattr(self, name)!r}", field=name)
        if not self.pad >= 1.0:
            raise InputError(f"expected a padding factor >= 1, got {self.pad!r}", field="pad")
