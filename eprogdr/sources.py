"""The interface a source of pose distributions satisfies, and a source backed by a distribution file.

A source turns one image (and, optionally, the detections to explain) into one
:class:`~eprogdr.distribution.DetectionDistribution` per detection. The simulator
(``eprogdr.simulate.Simulator``) is one and the network's estimator (``eprogdr.estimator.Estimator``,
which needs the detections) another. ``sceneopt`` takes any source through this protocol
(``sceneopt.pipeline.distributions_from_source``) and never asks which one it has.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ImageRecord
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError


@runtime_checkable
class DistributionSource(Protocol):
    def distributions_for_image(
        self, record: ImageRecord, detections: Sequence[Detection] | None
    ) -> list[DetectionDistribution]:
        """Pose distributions of one image's detections (None: the source picks its own, e.g. the simulator's GT-based ones)."""  # noqa: E501
        ...


class DistributionFile:
    """A source that serves the distributions already written to a distribution file (or a list).

    With ``detections`` given, it returns the file's distributions of that image whose obj_id is
    among the detections' (a file cannot re-estimate, so it can only select).
    """

    def __init__(self, detections: Sequence[DetectionDistribution]) -> None:
        self._by_image: dict[tuple[int, int], list[DetectionDistribution]] = {}
        for d in detections:
            self._by_image.setdefault((d.scene_id, d.im_id), []).append(d)

    @staticmethod
    def load(path) -> DistributionFile:
        from eprogdr.distribution import load_distributions

        return DistributionFile(load_distributions(path))

    def distributions_for_image(
        self, record: ImageRecord, detections: Sequence[Detection] | None
    ) -> list[DetectionDistribution]:
        found = list(self._by_image.get((record.scene_id, record.im_id), []))
        if detections is None:
            return found
        for d in detections:
            if (d.scene_id, d.im_id) != (record.scene_id, record.im_id):
                raise InputError(
                    f"detection of scene {d.scene_id} im_id {d.im_id} passed for image "
                    f"scene {record.scene_id} im_id {record.im_id}",
                    field="detections",
                )
        wanted = {d.obj_id for d in detections}
        return [f for f in found if f.distribution.obj_id in wanted]
