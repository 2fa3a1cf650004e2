"""Live fusion: views arrive one at a time (``LiveScene.add_view``), the scene is fused with iSAM2 and
logged to rerun after each view (``LiveRecording``). ``docs/live.md``."""

from sceneopt.live.recording import VIEW_TIMELINE, LiveRecording
from sceneopt.live.scene import (
    CameraPlacement,
    LiveOptions,
    LiveScene,
    ViewReport,
    associate_view,
    place_camera,
)

__all__ = [
    "VIEW_TIMELINE",
    "CameraPlacement",
    "LiveOptions",
    "LiveRecording",
    "LiveScene",
    "ViewReport",
    "associate_view",
    "place_camera",
]
