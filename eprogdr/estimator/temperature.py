"""``Calibration``: the temperatures an estimator checkpoint carries (temperature scaling, Guo et al., ICML
2017), one for RGB-only inference and one with a depth image, and the scale of its depth measurement's
standard deviation.

EPro-PnP's KL loss trains the shape of the pose distribution, p ∝ exp(−cost); how sharp it comes out
depends on the training length and the data, so the mode's own probability of being right can be far from
how often it is. One temperature T, p ∝ exp(−cost / T), rescales it without moving the RGB-only mode.
It is fitted on validation scenes that training did not use (``eprogdr calibrate``,
``eprogdr.estimator.calibrate``) and travels in the checkpoint, so every user of the checkpoint samples
the distribution that was scored. With depth the image term is weighed against the depth prior by it, so
the RGB-D optimum is another number. The depth term has its own scale: the depth refinement's σ (the
spread of its pixels' residuals, floored by ``EstimatorOptions.depth_sigma_min``) is a guess at how far
its depth is off, not a trained quantity; ``depth_sigma_scale`` multiplies it (``eprogdr calibrate
--depth-sigma-scales`` fits it). A checkpoint without the section, or without a field, gets 1 for it:
the distribution its KL loss trained, under the refinement's own σ.
"""

from __future__ import annotations

from dataclasses import dataclass

from eprogdr.config_io import check_number

MIN_TEMPERATURE = 1e-3
MAX_TEMPERATURE = 1e3
MIN_DEPTH_SIGMA_SCALE = 1e-2
MAX_DEPTH_SIGMA_SCALE = 1e2


def check_temperature(value: object, field: str) -> float:
    """``value`` as a temperature in [0.001, 1000]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_TEMPERATURE, le=MAX_TEMPERATURE)


def check_depth_sigma_scale(value: object, field: str) -> float:
    """``value`` as a scale of the depth measurement's σ in [0.01, 100]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_DEPTH_SIGMA_SCALE, le=MAX_DEPTH_SIGMA_SCALE)


@dataclass(frozen=True)
class Calibration:
    """temperature_rgb: the temperature of RGB-only inference; temperature_rgbd: with a depth image;
    depth_sigma_scale: the factor on the depth measurement's standard deviation (RGB-D only)."""

    temperature_rgb: float = 1.0
    temperature_rgbd: float = 1.0
    depth_sigma_scale: float = 1.0

    def __post_init__(self) -> None:
        check_temperature(self.temperature_rgb, "temperature_rgb")
        check_temperature(self.temperature_rgbd, "temperature_rgbd")
        check_depth_sigma_scale(self.depth_sigma_scale, "depth_sigma_scale")

    def temperature(self, with_depth: bool) -> float:
        return self.temperature_rgbd if with_depth else self.temperature_rgb
