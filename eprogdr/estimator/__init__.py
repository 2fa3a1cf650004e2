"""The per-view estimator: image + intrinsics + detections → pose distributions (``Estimator``)."""

from eprogdr.estimator.estimator import (
    DEMO,
    Estimator,
    EstimatorOptions,
    export_checkpoint,
    resolve_checkpoint,
)

__all__ = ["DEMO", "Estimator", "EstimatorOptions", "export_checkpoint", "resolve_checkpoint"]
