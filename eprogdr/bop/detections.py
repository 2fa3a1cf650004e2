"""2D detections in GDRNPP's JSON format: ``{"scene_id/im_id": [{obj_id, bbox_est, score, time}]}``.

``bbox_est`` is ``[x, y, w, h]`` in pixels. Keys are written in numeric (scene_id, im_id) order,
detections of an image in the given order; extra keys in a read file (e.g. ``segmentation``)
are ignored. A file holds at most ``MAX_DETECTIONS_PER_IMAGE`` detections per image (the estimator
takes about 0.1 s per box on a CPU: 100 000 boxes in one image would run for hours).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eprogdr.bop.fields import bop_id, finite_floats, normalize_image_record, require_int, require_number
from eprogdr.bop.json_io import read_json, write_bop_json
from eprogdr.errors import InputError
from eprogdr.geometry import MAX_IMAGE_SIDE_PX

MAX_DETECTIONS_PER_IMAGE = 1000
"""Most detections one image of a detections file may have (BOP's detectors give at most ~100)."""


def bbox_problem(bbox: tuple[float, ...]) -> str | None:
    """Why ``bbox`` (x, y, w, h) px is no box of an image, or None: 4 finite numbers, w, h >= 0, and
    every coordinate within ``MAX_IMAGE_SIDE_PX`` (a box of 1e300 is another unit or garbage)."""
    if len(bbox) != 4 or not all(math.isfinite(v) for v in bbox):
        return f"expected 4 finite numbers (x, y, w, h), got {list(bbox)}"
    if bbox[2] < 0 or bbox[3] < 0:
        return f"expected w, h >= 0, got {list(bbox)}"
    if max(abs(v) for v in bbox) > MAX_IMAGE_SIDE_PX:
        return f"expected pixel coordinates within {MAX_IMAGE_SIDE_PX} px, got {list(bbox)}"
    return None


@dataclass(frozen=True)
class Detection:
    """One 2D detection. ``bbox``: (x, y, w, h) pixels; ``time``: seconds for the image, -1 unknown."""

    scene_id: int
    im_id: int
    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float
    time: float = -1.0

    def __post_init__(self) -> None:
        try:
            bbox = tuple(float(v) for v in self.bbox)
        except (TypeError, ValueError, OverflowError):
            bbox = (math.nan,)
        problem = bbox_problem(bbox)
        if problem is not None:
            raise InputError(f"expected finite (x, y, w, h) with w, h >= 0 ({problem})", field="bbox")
        object.__setattr__(self, "bbox", bbox)
        normalize_image_record(self)


def write_detections_json(path: str | Path, dets: Iterable[Detection]) -> None:
    """Write detections in GDRNPP's format, atomically and deterministically."""
    by_image: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for d in dets:
        by_image.setdefault((d.scene_id, d.im_id), []).append(
            {"bbox_est": list(d.bbox), "obj_id": d.obj_id, "score": d.score, "time": d.time}
        )
    content = {f"{s}/{i}": by_image[(s, i)] for s, i in sorted(by_image)}
    write_bop_json(path, content, sort_top_level=False)


def _parse_key(key: Any, path: Path) -> tuple[int, int]:
    parts = [p.strip() for p in str(key).split("/")]
    ids = [bop_id(p) for p in parts]
    if len(ids) == 2 and ids[0] is not None and ids[1] is not None:
        return ids[0], ids[1]
    raise InputError(f"expected keys 'scene_id/im_id', got {key!r} (ids of the digits 0-9)", path=path)


def read_detections_json(path: str | Path) -> list[Detection]:
    """Read GDRNPP detections; validates keys, obj_id, bbox_est (:func:`bbox_problem`), score, time,
    and at most ``MAX_DETECTIONS_PER_IMAGE`` detections per image."""
    path = Path(path)
    data = read_json(path, keys_to_int=False)
    if not isinstance(data, dict):
        raise InputError("expected an object mapping 'scene_id/im_id' to lists of detections", path=path)
    out = []
    spelled: dict[tuple[int, int], str] = {}
    for key, entries in data.items():
        scene_id, im_id = _parse_key(key, path)
        if (scene_id, im_id) in spelled:
            raise InputError(
                f"keys {spelled[scene_id, im_id]!r} and {key!r} are the same image (scene {scene_id}, "
                f"im_id {im_id})",
                path=path,
            )
        spelled[scene_id, im_id] = key
        if not isinstance(entries, list):
            raise InputError(f"{key}: expected a list of detections", path=path)
        if len(entries) > MAX_DETECTIONS_PER_IMAGE:
            raise InputError(
                f"{key}: {len(entries)} detections of one image; at most {MAX_DETECTIONS_PER_IMAGE} per "
                "image (MAX_DETECTIONS_PER_IMAGE): keep the best-scoring ones",
                path=path,
            )
        for k, e in enumerate(entries):
            where = f"{key}, detection {k}"
            if not isinstance(e, dict):
                raise InputError(f"{where}: expected an object, got {e!r}", path=path)
            for f in ("obj_id", "bbox_est", "score"):
                if f not in e:
                    raise InputError(f"{where}: missing", path=path, field=f)
            obj_id = require_int(e["obj_id"], path=path, field="obj_id", where=where)
            bbox = finite_floats(e["bbox_est"], 4, path=path, field="bbox_est", where=where)
            problem = bbox_problem(tuple(bbox.tolist()))
            if problem is not None:
                raise InputError(f"{where}: {problem}", path=path, field="bbox_est")
            score = require_number(e["score"], path=path, field="score", where=where)
            tm = require_number(e.get("time", -1.0), path=path, field="time", where=where)
            out.append(Detection(scene_id, im_id, obj_id, tuple(bbox.tolist()), score, tm))
    return out
