"""BOP19 targets of a split and the valid GTs of an image (bop_toolkit ``eval_calc_errors.py``;
``docs/metrics.md``).

Targets come from ``test_targets_bop19.json`` for ``test*`` splits when the file exists; otherwise
they are enumerated from the GT as ``scripts/enumerate_test_targets.py`` does. The valid GTs of a
target are its object's ``inst_count`` most visible instances (``visib_gt_min = -1``).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping

import numpy as np

from eprogdr.bop.dataset import TEST_TARGETS_BOP19, BopDataset
from eprogdr.bop.records import ImageRecord, TestTarget
from eprogdr.errors import InputError
from eprogdr.metrics.matching import valid_gt_mask


def targets_from_gt(records: Iterable[ImageRecord], min_visib_fract: float = 0.1) -> list[TestTarget]:
    """Targets as ``scripts/enumerate_test_targets.py``: per image and object, the number of GT
    instances with ``visib_fract >= min_visib_fract``; objects with none get no target."""
    out = []
    for rec in records:
        counts: dict[int, int] = defaultdict(int)
        for g in rec.gt:
            if g.info is None:
                raise InputError(
                    f"scene {rec.scene_id} im_id {rec.im_id} gt_id {g.gt_id}: no scene_gt_info.json entry "
                    "(visib_fract is needed to enumerate targets)",
                    field="visib_fract",
                )
            if g.info.visib_fract >= min_visib_fract:
                counts[g.obj_id] += 1
        out.extend(TestTarget(rec.scene_id, rec.im_id, o, n) for o, n in sorted(counts.items()))
    return out


def load_targets(
    dataset: BopDataset,
    split: str,
    records: Mapping[tuple[int, int], ImageRecord],
    *,
    targets_filename: str = TEST_TARGETS_BOP19,
    min_visib_fract: float = 0.1,
) -> list[TestTarget]:
    """The targets of ``split``: ``<root>/<targets_filename>`` for ``test*`` splits when it exists
    (every target must name an image of ``records``), else :func:`targets_from_gt`."""
    path = dataset.root / targets_filename
    if not (split.startswith("test") and path.is_file()):
        return targets_from_gt(records.values(), min_visib_fract)
    targets = dataset.test_targets(targets_filename)
    for t in targets:
        if (t.scene_id, t.im_id) not in records:
            raise InputError(
                f"target scene_id {t.scene_id} im_id {t.im_id} is not an image of split {split!r}",
                path=path,
                field="im_id",
            )
    return targets


def image_gt_valid(rec: ImageRecord, inst_counts: Mapping[int, int]) -> np.ndarray:
    """(G,) bool over ``rec.gt``: the valid GTs for the image's targets ``{obj_id: inst_count}``."""
    visib = []
    for g in rec.gt:
        if g.obj_id not in inst_counts:
            visib.append(0.0)  # not a target object: never valid, its visibility does not matter
        elif g.info is None:
            raise InputError(
                f"scene {rec.scene_id} im_id {rec.im_id} gt_id {g.gt_id}: no scene_gt_info.json entry "
                "(visib_fract decides which GTs are valid)",
                field="visib_fract",
            )
        else:
            visib.append(g.info.visib_fract)
    return valid_gt_mask([g.obj_id for g in rec.gt], visib, inst_counts)
