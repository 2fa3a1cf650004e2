"""``Calibration``: the temperatures an estimator checkpoint carries (temperature scaling, Guo et al., ICML
2017), one for RGB-only inference and one with a depth image, the scale of its depth measurement's
standard deviation, and the scale of its object coordinates.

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

The coordinate scale corrects the network's shrinkage. A regression trained with an L1 loss on
coordinates it cannot pin down pulls them towards the middle of the object's box, so the predicted
points span a smaller object than the one seen; PnP then places that smaller object nearer the camera,
at the same rotation. ``coordinate_scale`` multiplies the predicted coordinates about the centre of
the object's box before the pose is solved. For an object whose box is centred on its model origin
(BOP's convention) scaling the coordinates by s scales every pose's translation by s exactly, since a
projection is unchanged when the whole camera-frame point cloud is scaled; so ``eprogdr calibrate``
fits it in closed form from the RGB-only modes' distance against the truth's on the validation scenes
(``eprogdr.estimator.calibrate.fit_coordinate_scale``). 1: the coordinates as predicted.
"""

from __future__ import annotations

from dataclasses import dataclass

from eprogdr.config_io import check_number

MIN_TEMPERATURE = 1e-3
MAX_TEMPERATURE = 1e3
MIN_DEPTH_SIGMA_SCALE = 1e-2
MAX_DEPTH_SIGMA_SCALE = 1e2
MIN_COORDINATE_SCALE = 0.5
MAX_COORDINATE_SCALE = 2.0


def check_temperature(value: object, field: str) -> float:
    """``value`` as a temperature in [0.001, 1000]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_TEMPERATURE, le=MAX_TEMPERATURE)


def check_depth_sigma_scale(value: object, field: str) -> float:
    """``value`` as a scale of the depth measurement's σ in [0.01, 100]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_DEPTH_SIGMA_SCALE, le=MAX_DEPTH_SIGMA_SCALE)


def check_coordinate_scale(value: object, field: str) -> float:
    """``value`` as a scale of the object coordinates in [0.5, 2]; InputError naming ``field``."""
    return check_number(value, field, ge=MIN_COORDINATE_SCALE, le=MAX_COORDINATE_SCALE)


@dataclass(frozen=True)
class Calibration:
    """temperature_rgb: the temperature of RGB-only inference; temperature_rgbd: with a depth image;
    depth_sigma_scale: the factor on the depth measurement's standard deviation (RGB-D only);
    coordinate_scale: the factor on the predicted object coordinates about their box's centre (RGB and
    RGB-D)."""

    temperature_rgb: float = 1.0
    temperature_rgbd: float = 1.0
    depth_sigma_scale: float = 1.0
    coordinate_scale: float = 1.0

    def __post_init__(self) -> None:
        check_temperature(self.temperature_rgb, "temperature_rgb")
        check_temperature(self.temperature_rgbd, "temperature_rgbd")
        check_depth_sigma_scale(self.depth_sigma_scale, "depth_sigma_scale")
        check_coordinate_scale(self.coordinate_scale, "coordinate_scale")

    def temperature(self, with_depth: bool) -> float:
        return self.temperature_rgbd if with_depth else self.temperature_rgb
