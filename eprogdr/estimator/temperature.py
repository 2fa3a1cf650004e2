"""``Calibration``: the temperatures an estimator checkpoint carries (temperature scaling, Guo et al., ICML
2017), one for RGB-only inference and one with a depth image.

EPro-PnP's KL loss trains the shape of the pose distribution, p ∝ exp(−cost); how sharp it comes out
depends on the training length and the data, so the mode's own probability of being right can be far from
how often it is. One temperature T, p ∝ exp(−cost / T), rescales it without moving the RGB-only mode.
It is fitted on validation scenes that training did not use (``eprogdr calibrate``,
``eprogdr.estimator.calibrate``) and travels in the checkpoint, so every user of the checkpoint samples
the distribution that was scored. With depth the image term is weighed against the depth prior by it, so
the RGB-D optimum is another number. A checkpoint without the section gets 1 for both: the distribution
its KL loss trained.
"""

from __future__ import annotations

from dataclasses import dataclass

from eprogdr.config_io import check_number

MIN_TEMPERATURE = 1e-3
MAX_TEMPERATURE = 1e3


def check_temperature(value: object, field: str) -> float:
    """``value`` as a temperature in [0.001, 1000]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_TEMPERATURE, le=MAX_TEMPERATURE)


@dataclass(frozen=True)
class Calibration:
    """temperature_rgb: the temperature of RGB-only inference; temperature_rgbd: with a depth image."""

    temperature_rgb: float = 1.0
    temperature_rgbd: float = 1.0

    def __post_init__(self) -> None:
        check_temperature(self.temperature_rgb, "temperature_rgb")
        check_temperature(self.temperature_rgbd, "temperature_rgbd")

    def temperature(self, with_depth: bool) -> float:
        return self.temperature_rgbd if with_depth else self.temperature_rgb
