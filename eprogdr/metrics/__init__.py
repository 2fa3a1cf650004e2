"""BOP metrics (the BOP19 protocol: Hodaň et al., ECCVW 2020; ``docs/metrics.md``): pose errors, VSD, BOP19
matching and AR, and dataset evaluation.

Inside: metres, radians (``re`` in degrees as the toolkit); see ``docs/metrics.md``.
"""

from eprogdr.metrics.ar_score import (
    BOP19_FRACTION_THRESHOLDS,
    BOP19_MSPD_THRESHOLDS,
    ScoreRow,
    ScoreThresholds,
    TargetErrors,
    compute_scores,
)
from eprogdr.metrics.evaluate import (
    EvalConfig,
    EvaluationScores,
    evaluate,
    ground_truth_estimates,
    scores_table,
    scores_to_json,
    write_scores_json,
)
from eprogdr.metrics.matching import greedy_match, matched_gt_mask, top_n_indices, valid_gt_mask
from eprogdr.metrics.pose_errors import add, adi, centres_within_diameter, mspd, mssd, proj, re, te
from eprogdr.metrics.targets import image_gt_valid, load_targets, targets_from_gt
from eprogdr.metrics.vsd import (
    VSD_DELTA,
    VSD_TAUS,
    depth_to_distance,
    sphere_projections_overlap,
    visibility_mask_est,
    visibility_mask_gt,
    vsd,
    vsd_from_depths,
    vsd_from_distances,
)

__all__ = [
    "BOP19_FRACTION_THRESHOLDS",
    "BOP19_MSPD_THRESHOLDS",
    "VSD_DELTA",
    "VSD_TAUS",
    "EvalConfig",
    "EvaluationScores",
    "ScoreRow",
    "ScoreThresholds",
    "TargetErrors",
    "add",
    "adi",
    "centres_within_diameter",
    "compute_scores",
    "depth_to_distance",
    "evaluate",
    "greedy_match",
    "image_gt_valid",
    "load_targets",
    "ground_truth_estimates",
    "matched_gt_mask",
    "mspd",
    "mssd",
    "proj",
    "re",
    "scores_table",
    "scores_to_json",
    "sphere_projections_overlap",
    "targets_from_gt",
    "te",
    "top_n_indices",
    "valid_gt_mask",
    "visibility_mask_est",
    "visibility_mask_gt",
    "vsd",
    "vsd_from_depths",
    "vsd_from_distances",
    "write_scores_json",
]
