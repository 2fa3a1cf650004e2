"""The 2D detector stage: a CenterNet-style detector of the user's own objects, trained from scratch.

Submodules: ``config`` (training config), ``model`` (``CenterNet``), ``targets`` (heatmap targets,
decoding, the letterbox), ``dataset``, ``losses``, ``trainer`` (``eprogdr train-detector``),
``detector`` (``Detector``, ``DetectorOptions``), ``recall`` (recall and precision against a BOP split's
ground truth), ``cli`` (``eprogdr train-detector``, ``eprogdr detect``). Names are imported on first
use, so the CLI starts without torch. External detections (BOP/GDRNPP JSON) are read by
``eprogdr.bop.detections.read_detections_json``.
"""

_EXPORTS = {
    "DEMO": "detector",
    "Detector": "detector",
    "DetectorOptions": "detector",
    "export_checkpoint": "detector",
    "resolve_checkpoint": "detector",
    "DetectorTrainConfig": "config",
    "load_detector_config": "config",
    "train_detector": "trainer",
    "detection_recall": "recall",
    "RecallReport": "recall",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"eprogdr.detector.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'eprogdr.detector' has no attribute {name!r}")


__all__ = list(_EXPORTS)
