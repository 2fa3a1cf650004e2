"""Options of the front-end (components, association, RANSAC) and of re-association after a solve."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from scipy.stats import chi2

from eprogdr.errors import InputError
from sceneopt.frontend.association import AssociationOptions
from sceneopt.frontend.components import ComponentOptions
from sceneopt.frontend.ransac import RansacOptions
from sceneopt.frontend.support import SupportPolicy

CAMERA_MODES = ("known", "unknown")


@dataclass(frozen=True)
class PipelineOptions:
    """Options of the front-end and of re-association.

    n_continuous: samples per continuous symmetry axis in the symmetry sets (64, CosyPose).
    score_threshold: detections scoring lower are dropped first (CosyPose uses 0.3).
    camera_prior_sigma_rot (rad) / camera_prior_sigma_trans (m): with known cameras, None fixes the
    cameras at the dataset poses; numbers make those poses priors with this covariance (partially
    known cameras) that the solver refines.
    outlier_posterior_threshold: detach a detection whose outlier posterior exceeds this.
    mahalanobis_threshold: detach a detection whose best component is farther (squared
    Mahalanobis, 6 dof; default the 99.9 % χ² quantile). reassociation_rounds: at most this many
    re-solves. front_end: "all" associates and initialises with every component of every detection
    (this project's front-end); "top" with each detection's top component only (CosyPose's, for the
    baselines): the problem keeps all components either way. support: where the fused pose is
    reported and where each view keeps its own estimate (``sceneopt.frontend.support``; default: an
    object is fused where at least two views support it).
    """

    component: ComponentOptions = field(default_factory=ComponentOptions)
    association: AssociationOptions = field(default_factory=AssociationOptions)
    ransac: RansacOptions = field(default_factory=RansacOptions)
    n_continuous: int = 64
    score_threshold: float = 0.0
    camera_prior_sigma_rot: float | None = None
    camera_prior_sigma_trans: float | None = None
    reassociate: bool = True
    outlier_posterior_threshold: float = 0.5
    mahalanobis_threshold: float = float(chi2.ppf(0.999, 6))
    reassociation_rounds: int = 1
    front_end: str = "all"
    support: SupportPolicy = field(default_factory=SupportPolicy)

    def __post_init__(self) -> None:
        rot, trans = self.camera_prior_sigma_rot, self.camera_prior_sigma_trans
        if (rot is None) != (trans is None):
            raise InputError(
                "give both camera_prior_sigma_rot and camera_prior_sigma_trans, or neither",
                field="camera_prior_sigma",
            )
        if self.front_end not in ("all", "top"):
            raise InputError(f"expected 'all' or 'top', got {self.front_end!r}", field="front_end")
        if rot is not None and not (rot > 0 and trans > 0 and math.isfinite(rot) and math.isfinite(trans)):
            raise InputError(f"expected positive sigmas, got {rot}, {trans}", field="camera_prior_sigma")
