"""Writers of a scene's JSON files and of the test targets, from records in metres.

The inverse of ``scene_files`` / ``dataset``: metres become millimetres here. Files are
written atomically in BOP's compact JSON layout with shortest round-trip floats, so reading
a written file gives the same poses up to one rounding of the x1000 / /1000 conversion,
and the same input always gives byte-identical files.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.bop.json_io import write_bop_json
from eprogdr.bop.records import Camera, GTInfo, GTInstance, TestTarget
from eprogdr.errors import InputError
from eprogdr.geometry import check_pose, invert_pose


def camera_entry(cam: Camera, path: Path, im_id: int) -> dict[str, Any]:
    where = f"im_id {im_id}"
    K = np.asarray(cam.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"{where}: expected a finite (3, 3) K", path=path, field="cam_K")
    entry: dict[str, Any] = {"cam_K": K.reshape(9)}
    if cam.depth_scale is not None:
        entry["depth_scale"] = float(cam.depth_scale)
    if cam.T_world_cam is not None:
        T_cam_world = invert_pose(check_pose(cam.T_world_cam, path=path, field="T_world_cam", where=where))
        entry["cam_R_w2c"] = T_cam_world[:3, :3].reshape(9)
        entry["cam_t_w2c"] = T_cam_world[:3, 3] * 1000.0
    return entry


def write_scene_camera(path: str | Path, cameras: Mapping[int, Camera]) -> None:
    """Write ``scene_camera.json``: cam_K, depth_scale, and cam_R/t_w2c (mm) when T_world_cam is set."""
    path = Path(path)
    write_bop_json(path, {int(im_id): camera_entry(c, path, int(im_id)) for im_id, c in cameras.items()})


def _ordered(gt: Sequence[GTInstance], path: Path, im_id: int) -> list[GTInstance]:
    ordered = sorted(gt, key=lambda g: g.gt_id)
    ids = [g.gt_id for g in ordered]
    if ids != list(range(len(ordered))):
        raise InputError(
            f"im_id {im_id}: gt_ids must be 0..{len(ordered) - 1} (they index the list and name the masks), "
            f"got {ids}",
            path=path,
            field="gt_id",
        )
    return ordered


def write_scene_gt(path: str | Path, gt: Mapping[int, Sequence[GTInstance]]) -> None:
    """Write ``scene_gt.json`` ({im_id: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]}), ordered by gt_id."""
    path = Path(path)
    out: dict[int, list[dict[str, Any]]] = {}
    for im_id, gts in gt.items():
        im_id = int(im_id)
        entries = []
        for g in _ordered(gts, path, im_id):
            T = check_pose(g.T_cam_obj, path=path, field="T_cam_obj", where=f"im_id {im_id}, gt {g.gt_id}")
            entries.append(
                {"cam_R_m2c": T[:3, :3].reshape(9), "cam_t_m2c": T[:3, 3] * 1000.0, "obj_id": int(g.obj_id)}
            )
        out[im_id] = entries
    write_bop_json(path, out)


def gt_info_entry(info: GTInfo) -> dict[str, Any]:
    return {
        "bbox_obj": [int(v) for v in info.bbox_obj],
        "bbox_visib": [int(v) for v in info.bbox_visib],
        "px_count_all": int(info.px_count_all),
        "px_count_valid": int(info.px_count_valid),
        "px_count_visib": int(info.px_count_visib),
        "visib_fract": float(info.visib_fract),
    }


def write_scene_gt_info(path: str | Path, gt: Mapping[int, Sequence[GTInstance]]) -> None:
    """Write ``scene_gt_info.json`` from each ``GTInstance.info`` (same order as ``scene_gt.json``)."""
    path = Path(path)
    out: dict[int, list[dict[str, Any]]] = {}
    for im_id, gts in gt.items():
        im_id = int(im_id)
        entries = []
        for g in _ordered(gts, path, im_id):
            if g.info is None:
                raise InputError(
                    f"im_id {im_id}, gt {g.gt_id}: GTInstance.info is None", path=path, field="info"
                )
            entries.append(gt_info_entry(g.info))
        out[im_id] = entries
    write_bop_json(path, out)


def write_test_targets(path: str | Path, targets: Sequence[TestTarget]) -> None:
    """Write ``test_targets_bop19.json`` sorted by (scene_id, im_id, obj_id); duplicates raise."""
    path = Path(path)
    keys = Counter((t.scene_id, t.im_id, t.obj_id) for t in targets)
    dup = [k for k, n in keys.items() if n > 1]
    if dup:
        raise InputError(f"target (scene_id, im_id, obj_id) = {dup[0]} is listed twice", path=path)
    rows = [
        {
            "im_id": int(t.im_id),
            "inst_count": int(t.inst_count),
            "obj_id": int(t.obj_id),
            "scene_id": int(t.scene_id),
        }
        for t in sorted(targets, key=lambda t: (t.scene_id, t.im_id, t.obj_id))
    ]
    write_bop_json(path, rows)


def compute_test_targets(
    scene_gt_by_image: Mapping[tuple[int, int], Sequence[GTInstance]], min_visib_fract: float = 0.1
) -> list[TestTarget]:
    """Targets as ``scripts/enumerate_test_targets.py``: per (scene_id, im_id) key and object, the
    number of GT instances with ``visib_fract >= min_visib_fract``; objects with none get no target.

    Needs ``GTInstance.info``. Sorted by (scene_id, im_id, obj_id).
    """
    out = []
    for (scene_id, im_id), gts in sorted(scene_gt_by_image.items()):
        counts: Counter[int] = Counter()
        for g in gts:
            if g.info is None:
                raise InputError(
                    f"scene {scene_id} im_id {im_id} gt {g.gt_id}: info is None (visib_fract is needed)",
                    field="info",
                )
            if g.info.visib_fract >= min_visib_fract:
                counts[g.obj_id] += 1
        out += [TestTarget(int(scene_id), int(im_id), int(o), n) for o, n in sorted(counts.items())]
    return out


def rgb_path(scene_dir: str | Path, im_id: int, suffix: str = ".png") -> Path:
    """``<scene_dir>/rgb/{im_id:06d}<suffix>`` (BOP uses .jpg for PBR images)."""
    return Path(scene_dir) / "rgb" / f"{im_id:06d}{suffix}"


def depth_path(scene_dir: str | Path, im_id: int) -> Path:
    """``<scene_dir>/depth/{im_id:06d}.png``."""
    return Path(scene_dir) / "depth" / f"{im_id:06d}.png"


def mask_path(scene_dir: str | Path, im_id: int, gt_id: int, visible: bool = True) -> Path:
    """``<scene_dir>/mask_visib/{im_id:06d}_{gt_id:06d}.png`` (or ``mask/`` for the full silhouette)."""
    return Path(scene_dir) / ("mask_visib" if visible else "mask") / f"{im_id:06d}_{gt_id:06d}.png"
