"""The support policy: which solved objects are fused, and what the other views report.

Fusing views may only add information: the fused pose of an object is reported in a view only
where that view's own detection finds it plausible (``sceneopt.frontend.agreement``). A detection
whose distribution rules the fused pose out is that view's dissent, and the view keeps its own
single-view estimate at a lower score (CosyPose's fallback to the single-view candidates). An
object that fewer than ``min_views`` views support is not fused at all: every one of its views keeps
its own estimate, at its own score, so a lone detection is never dropped (the earlier policy left
such objects out and lost their recall) and a scene whose views all disagree gives back exactly
its single-view rows.
"""

from __future__ import annotations

from dataclasses import dataclass

from scipy.stats import chi2

from eprogdr.errors import InputError


@dataclass(frozen=True)
class SupportPolicy:
    """min_views: an object is fused when at least this many views support it (1: every object,
    a lone detection included, reports its solved pose). level: a detection supports the fused
    pose when it lies inside the level-``level`` region of one of its mixture components (squared
    Mahalanobis ≤ the χ²₆ quantile, symmetry-aware; 0.999: 22.5). 0.999 is the level re-association
    detaches at (``PipelineOptions.mahalanobis_threshold``), so a detection that re-association keeps in
    its object also counts as its support; at 0.99 (16.8) such detections dissented. Measured on a
    tuning split (``bench/pipeline.py``, seed 4242, the shipped demo models, sum over GT/detector boxes
    x RGB/RGB-D x known/unknown cameras of the fused-minus-single AR): 0.99 +1.403, 0.999 +1.462,
    0.9999 +1.466; every cell gains or holds. fallback_score_scale: a
    dissenting view's own row gets its detection score times this (ranked below the fused rows of
    its image; BOP scores stay in [0, 1])."""

    min_views: int = 2
    level: float = 0.999
    fallback_score_scale: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.min_views, bool) or int(self.min_views) != self.min_views or self.min_views < 1:
            raise InputError(f"expected an integer >= 1, got {self.min_views!r}", field="min_views")
        if not 0.0 < self.level < 1.0:
            raise InputError(f"expected a level in (0, 1), got {self.level!r}", field="level")
        if not 0.0 < self.fallback_score_scale <= 1.0:
            raise InputError(
                f"expected a number in (0, 1], got {self.fallback_score_scale!r}",
                field="fallback_score_scale",
            )

    @property
    def threshold(self) -> float:
        """The squared-Mahalanobis bound of the agreement test (6 degrees of freedom)."""
        return float(chi2.ppf(self.level, 6))


@dataclass(frozen=True)
class UnfusedObject:
    """An object the policy did not fuse: its label, its views, how many of them support the
    solved pose, and its score. Its views keep their own single-view estimates."""

    object_index: int
    obj_id: int
    n_views: int
    n_supporting: int
    score: float
