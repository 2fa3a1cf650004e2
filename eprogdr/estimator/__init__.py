"""The per-view estimator: image + intrinsics + detections → pose distributions (``Estimator``).

Submodules: ``estimator`` (``Estimator``), ``depth_refine``, ``dataset_predict`` (a whole BOP split),
``cli`` (``eprogdr predict``). Names are imported on first use, so the CLI starts without torch.
"""

_EXPORTS = ("DEMO", "Estimator", "EstimatorOptions", "export_checkpoint", "resolve_checkpoint")


def __getattr__(name: str):
    if name in _EXPORTS:
        from eprogdr.estimator import estimator

        return getattr(estimator, name)
    raise AttributeError(f"module 'eprogdr.estimator' has no attribute {name!r}")


__all__ = list(_EXPORTS)
