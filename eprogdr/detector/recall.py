"""Detection recall and precision against a BOP split's ground truth (numpy only, no torch).

A ground-truth instance counts when its ``visib_fract`` ≥ ``min_visib_fract`` (0.1, BOP's test
targets); its box is ``bbox_visib``. Per image and object, detections are matched greedily by decreasing
score to the unmatched instance of highest IoU, a match needing IoU ≥ ``iou``; each detection and each
instance is matched at most once. recall = matched instances / instances; precision = matched
detections / detections (detections of counted objects only; a detection of a barely visible instance
that is not counted is neither a hit nor a miss).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.detections import Detection
from eprogdr.errors import InputError


@dataclass(frozen=True)
class ObjectRecall:
    instances: int
    matched: int
    detections: int
    true_positives: int

    @property
    def recall(self) -> float:
        return self.matched / self.instances if self.instances else float("nan")

    @property
    def precision(self) -> float:
        return self.true_positives / self.detections if self.detections else float("nan")


@dataclass(frozen=True)
class RecallReport:
    """Per object and overall (``overall``: all objects' counts summed)."""

    iou: float
    min_visib_fract: float
    per_object: dict[int, ObjectRecall] = field(default_factory=dict)

    @property
    def overall(self) -> ObjectRecall:
        v = list(self.per_object.values())
        return ObjectRecall(*(sum(getattr(r, f) for r in v) for f in ObjectRecall.__dataclass_fields__))

    @property
    def recall(self) -> float:
        return self.overall.recall

    @property
    def precision(self) -> float:
        return self.overall.precision

    def table(self) -> str:
        """A Markdown table: object, instances, matched, recall, detections, precision."""
        rows = [
            f"| recall@IoU{self.iou:g} | instances | matched | recall | detections | precision |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        items = [(str(o), r) for o, r in sorted(self.per_object.items())] + [("all", self.overall)]
        for name, r in items:
            cells = [name, r.instances, r.matched, f"{r.recall:.3f}", r.detections, f"{r.precision:.3f}"]
            rows.append("| " + " | ".join(str(c) for c in cells) + " |")
        return "\n".join(rows)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of (N, 4) and (M, 4) boxes x, y, w, h."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    ax1, ay1 = a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]
    bx1, by1 = b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = (np.minimum(ax1[:, None], bx1[None]) - np.maximum(a[:, None, 0], b[None, :, 0])).clip(0)
    ih = (np.minimum(ay1[:, None], by1[None]) - np.maximum(a[:, None, 1], b[None, :, 1])).clip(0)
    inter = iw * ih
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def match(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray, iou: float) -> np.ndarray:
    """Greedy matching (module docstring): for each GT box the index of its detection, or -1."""
    owner = np.full(len(gt_boxes), -1)
    if not len(gt_boxes) or not len(det_boxes):
        return owner
    ious = box_iou(det_boxes, gt_boxes)
    for d in np.argsort(-np.asarray(det_scores), kind="stable"):
        cand = np.where(owner < 0, ious[d], -1.0)
        g = int(np.argmax(cand))
        if cand[g] >= iou:
            owner[g] = d
    return owner


def detection_recall(
    detections: Iterable[Detection],
    dataset: BopDataset,
    split: str,
    *,
    iou: float = 0.5,
    min_visib_fract: float = 0.1,
    obj_ids: Sequence[int] | None = None,
    images: Iterable[tuple[int, int]] | None = None,
) -> RecallReport:
    """Recall and precision of ``detections`` on ``split`` (module docstring).

    obj_ids: the objects scored (default: every object with a counted instance or a detection).
    images: the (scene_id, im_id) scored (default: every image of the split).
    """
    by_image: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    if images is None:
        keys = [(r.scene_id, r.im_id) for r in dataset.images(split)]
    else:
        keys = sorted({(int(s), int(i)) for s, i in images})
    wanted = None if obj_ids is None else {int(o) for o in obj_ids}
    counts: dict[int, list[int]] = {}
    for sid, im_id in keys:
        rec = dataset.image(split, sid, im_id)
        dets = by_image.get((sid, im_id), [])
        objs = {g.obj_id for g in rec.gt} | {d.obj_id for d in dets}
        for o in sorted(objs):
            if wanted is not None and o not in wanted:
                continue
            gts, ignored = [], []
            for g in rec.gt:
                if g.obj_id != o:
                    continue
                if g.info is None:
                    raise InputError(
                        f"scene {sid} im_id {im_id}: no scene_gt_info.json entry for gt_id {g.gt_id} "
                        "(recall needs bbox_visib and visib_fract)",
                        path=dataset.scene_dir(split, sid),
                    )
                (gts if g.info.visib_fract >= min_visib_fract else ignored).append(g.info.bbox_visib)
            ds = [d for d in dets if d.obj_id == o]
            owner = match(
                np.array([d.bbox for d in ds]).reshape(-1, 4),
                np.array([d.score for d in ds]),
                np.array(gts, np.float64).reshape(-1, 4),
                iou,
            )
            n_det = len(ds)
            if ignored and ds:
                free = np.setdiff1d(np.arange(len(ds)), owner[owner >= 0])
                hits = box_iou(np.array([ds[k].bbox for k in free]).reshape(-1, 4), np.array(ignored))
                n_det -= int((hits.max(1, initial=0.0) >= iou).sum())
            c = counts.setdefault(o, [0, 0, 0, 0])
            matched = int((owner >= 0).sum())
            c[0] += len(gts)
            c[1] += matched
            c[2] += n_det
            c[3] += matched
    if wanted is not None:
        for o in wanted:
            counts.setdefault(o, [0, 0, 0, 0])
    return RecallReport(iou, min_visib_fract, {o: ObjectRecall(*c) for o, c in sorted(counts.items())})
