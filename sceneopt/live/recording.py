"""The rerun recording of a live scene: one step per added view on the ``view`` timeline.

After each view the scene (problem and estimate so far) is logged with ``sceneopt.outputs.viz.log_scene``
at ``view = k`` (the k-th fused view, from 0), so scrubbing the timeline replays the scene as it grew;
``log_scene`` also puts the poses on its ``solver_step`` timeline (iSAM2's one snapshot per view).

Two sinks:

- the ``.rrd`` file, always: rebuilt in memory from every step and written atomically after each view
  (``eprogdr.atomic_io``), so a run killed at any moment leaves the file of the last finished view.
  Rebuilt, not appended: an in-memory rerun stream drained twice gives two encoded streams that do
  not concatenate into one valid file (CRC error on reading).
- a viewer, when asked: ``connect`` streams to a running viewer (``rr.connect_grpc``, default address),
  ``spawn`` starts one first. Only the new step is sent each time. A viewer that is not there is a
  note and no connection (the file is written all the same): rerun's gRPC sink would buffer
  silently and then fail the run after 10 s, so the address is probed first with a plain TCP
  connection. A viewer that goes away mid-run is a note too, and the steps go on to the file.
"""

from __future__ import annotations

import socket
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.bop.records import ObjectModel
from sceneopt.outputs.viz import VizOptions, log_scene, scene_blueprint
from sceneopt.problem import SceneProblem
from sceneopt.scene import SceneEstimate

if TYPE_CHECKING:
    from sceneopt.live.scene import LiveScene

VIEW_TIMELINE = "view"
#: rerun's default viewer port (``rr.connect_grpc()`` without a URL goes there).
DEFAULT_VIEWER = ("127.0.0.1", 9876)


@dataclass(frozen=True, eq=False)
class _Step:
    problem: SceneProblem
    estimate: SceneEstimate
    images: Mapping[int, np.ndarray]
    boxes: tuple[tuple[int, int, tuple[float, float, float, float], float], ...]


def viewer_reachable(address: tuple[str, int] = DEFAULT_VIEWER, timeout: float = 0.5) -> bool:
    """Whether something listens at the viewer's address (a TCP connection succeeds)."""
    try:
        with socket.create_connection(address, timeout=timeout):
            return True
    except OSError:
        return False


class LiveRecording:
    """Log a :class:`~sceneopt.live.scene.LiveScene` after each view (see the module docstring).

    path: the ``.rrd`` file (rewritten after each view). models: meshes for the objects. connect /
    spawn: also stream to a running viewer / spawn one (never in tests). Use as
    ``LiveScene(..., on_view=recording.on_view)`` or call :meth:`log` yourself. ``notes`` collects
    what could not be logged or reached.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        models: Mapping[int, ObjectModel] | None = None,
        connect: bool = False,
        spawn: bool = False,
        options: VizOptions | None = None,
    ):
        self.path = Path(path)
        self.models = dict(models or {})
        self.options = options or VizOptions()
        self.recording_id = uuid.uuid4().hex
        self.notes: list[str] = []
        self._steps: list[_Step] = []
        self._viewer: rr.RecordingStream | None = None
        if spawn or connect:
            rec = rr.RecordingStream(self.options.app_id, recording_id=self.recording_id)
            rec.set_log_time_enabled(False)
            if spawn:
                rec.spawn(connect=True)
                self._viewer = rec
            elif viewer_reachable():
                rec.connect_grpc()
                self._viewer = rec
            else:
                self.notes.append(
                    f"no rerun viewer at {DEFAULT_VIEWER[0]}:{DEFAULT_VIEWER[1]} (start one: `rerun`): "
                    f"the recording goes to {self.path} only"
                )

    @property
    def steps(self) -> int:
        """Views logged so far."""
        return len(self._steps)

    def _blueprint(self, step: _Step):
        # The time panel opens on the view timeline, where the scene grows one view per step (every
        # pose is on the solver timeline too, so the scene shows on either).
        return scene_blueprint([(step.problem, step.estimate)], timeline=VIEW_TIMELINE)

    def _log_step(self, rec: rr.RecordingStream, k: int, step: _Step) -> list[str]:
        rec.set_time(VIEW_TIMELINE, sequence=k)
        # Files are logged by path (encoded, small); only images given as arrays go in raw.
        images = {v.view_id: step.images[v.view_id] for v in step.problem.views if v.image_path is None}
        notes = log_scene(
            rec,
            step.problem,
            step.estimate,
            models=self.models,
            images={i: a for i, a in images.items() if a is not None},
            options=self.options,
            boxes=list(step.boxes),
        )
        rec.reset_time()
        return notes

    def log(self, scene: LiveScene) -> float:
        """Log the scene's current state as the next step; returns the seconds it took."""
        t0 = time.perf_counter()
        if not scene.views:  # nothing fused yet: nothing to draw
            return 0.0
        step = _Step(scene.problem, scene.estimate, dict(scene.images), tuple(scene.boxes))
        self._steps.append(step)
        k = len(self._steps) - 1
        if self._viewer is not None:
            try:
                self._viewer.send_blueprint(self._blueprint(step), make_active=True, make_default=True)
                self._log_step(self._viewer, k, step)
                self._viewer.flush()
            except RuntimeError as err:  # rerun's gRPC sink gave up on the viewer
                self._lost_viewer(err)
        self.write()
        return time.perf_counter() - t0

    def on_view(self, scene: LiveScene, report) -> None:
        """A ``LiveScene`` ``on_view`` hook: log after every added view (skipped views add no step)."""
        if report.added:
            self.log(scene)

    def write(self) -> Path:
        """Rebuild the recording from every step and write it atomically."""
        rec = rr.RecordingStream(self.options.app_id, recording_id=self.recording_id)
        rec.set_log_time_enabled(False)
        memory = rec.memory_recording()
        if self._steps:
            rec.send_blueprint(self._blueprint(self._steps[-1]), make_active=True, make_default=True)
        notes: list[str] = []
        for k, step in enumerate(self._steps):
            notes = self._log_step(rec, k, step)
        for n in notes:  # the last step's: earlier ones repeat them
            if n not in self.notes:
                self.notes.append(n)
        rec.flush()
        data = memory.drain_as_bytes()
        rec.disconnect()
        atomic_write_bytes(self.path, data)
        return self.path

    def _lost_viewer(self, err: Exception) -> None:
        self.notes.append(f"the rerun viewer went away ({err}): the recording goes to {self.path} only")
        self._viewer = None

    def close(self) -> None:
        """Flush and drop the viewer connection (the file is already written)."""
        if self._viewer is not None:
            try:
                self._viewer.flush()
                self._viewer.disconnect()
            except RuntimeError as err:
                self._lost_viewer(err)
            self._viewer = None
