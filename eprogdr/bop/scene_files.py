"""Parsing of a scene's JSON files (``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json``).

Every field is validated; errors name the file, the ``im_id``, the GT index and the field.
Millimetres become metres here.
"""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.bop.fields import (
    finite_floats,
    parse_depth_scale,
    parse_intrinsics,
    parse_rotation,
    require_int,
    require_number,
)
from eprogdr.bop.json_io import read_json
from eprogdr.bop.records import Camera, GTInfo, GTInstance
from eprogdr.errors import InputError
from eprogdr.geometry import MAX_TRANSLATION_M, invert_pose, make_pose


def _im_dict(data: Any, path: Path) -> dict[int, Any]:
    if not isinstance(data, dict):
        raise InputError("expected an object mapping im_id to entries", path=path)
    bad = [k for k in data if not isinstance(k, int)]
    if bad:
        raise InputError(f"expected integer im_id keys, got {bad[0]!r}", path=path)
    return data


def _translation_m(value: Any, path: Path, field: str, where: str) -> np.ndarray:
    """A translation of 3 finite numbers in millimetres, within ``MAX_TRANSLATION_M``, in metres."""
    t = finite_floats(value, 3, path=path, field=field, where=where) / 1000.0
    if np.abs(t).max() > MAX_TRANSLATION_M:
        raise InputError(
            f"{where}: translation {(t * 1000).tolist()} mm is beyond {MAX_TRANSLATION_M:g} m "
            "(BOP translations are millimetres)",
            path=path,
            field=field,
        )
    return t


def parse_camera(entry: Any, path: Path, im_id: int) -> Camera:
    """One ``scene_camera.json`` entry -> Camera (T_world_cam in metres, the inverse of w2c)."""
    where = f"im_id {im_id}"
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected an object, got {entry!r}", path=path)
    if "cam_model" in entry:
        if "cam_K" in entry:
            raise InputError(
                f"{where}: has both cam_K and cam_model (a file must not hold both)",
                path=path,
                field="cam_model",
            )
        raise InputError(
            f"{where}: cam_model (BOP24 non-pinhole cameras) is not supported; expected cam_K",
            path=path,
            field="cam_model",
        )
    if "cam_K" not in entry:
        raise InputError(f"{where}: missing (9 floats, row-major 3x3 intrinsics)", path=path, field="cam_K")
    K = parse_intrinsics(entry["cam_K"], path=path, field="cam_K", where=where)
    depth_scale = None
    if entry.get("depth_scale") is not None:
        depth_scale = parse_depth_scale(entry["depth_scale"], path=path, where=where)
    has_R, has_t = "cam_R_w2c" in entry, "cam_t_w2c" in entry
    T_world_cam = None
    if has_R != has_t:
        missing = "cam_t_w2c" if has_R else "cam_R_w2c"
        raise InputError(f"{where}: cam_R_w2c and cam_t_w2c must be given together", path=path, field=missing)
    if has_R:
        R = parse_rotation(entry["cam_R_w2c"], path=path, field="cam_R_w2c", where=where)
        t = _translation_m(entry["cam_t_w2c"], path, "cam_t_w2c", where)
        T_world_cam = invert_pose(make_pose(R, t))
    return Camera(K=K, depth_scale=depth_scale, T_world_cam=T_world_cam)


def read_scene_camera(path: str | Path) -> dict[int, Camera]:
    """``scene_camera.json`` -> {im_id: Camera}."""
    path = Path(path)
    data = _im_dict(read_json(path), path)
    return {im_id: parse_camera(data[im_id], path, im_id) for im_id in sorted(data)}


def _is_placeholder(t: Any) -> bool:
    return isinstance(t, list) and len(t) == 3 and all(x == -1 for x in t)


def read_scene_gt(
    path: str | Path,
    info_path: str | Path | None = None,
    known_obj_ids: Collection[int] | None = None,
    models_info_path: Path | None = None,
) -> dict[int, list[GTInstance]]:
    """``scene_gt.json`` (+ ``scene_gt_info.json``) -> {im_id: [GTInstance]}, ``T_cam_obj`` in metres.

    ``gt_id`` is the index in the file's list (it names the mask files). Placeholders
    (``cam_t_m2c`` all -1, fully occluded instances) are skipped, as the toolkit does.
    With ``info_path``, each instance gets its ``GTInfo``; the info file must list the same
    images with as many entries each. With ``known_obj_ids``, an unknown ``obj_id`` raises
    (naming ``models_info_path``).
    """
    path = Path(path)
    data = _im_dict(read_json(path), path)
    infos = read_scene_gt_info(info_path) if info_path is not None else None
    if infos is not None:
        missing = sorted(set(data) - set(infos))
        if missing:
            raise InputError(f"im_id {missing[0]} of {path.name} has no entry", path=info_path)
        for im_id, entries in data.items():
            if isinstance(entries, list) and len(infos[im_id]) != len(entries):
                raise InputError(
                    f"im_id {im_id}: {len(infos[im_id])} entries, but {path.name} has {len(entries)}",
                    path=info_path,
                )
    out: dict[int, list[GTInstance]] = {}
    for im_id in sorted(data):
        entries = data[im_id]
        if not isinstance(entries, list):
            raise InputError(f"im_id {im_id}: expected a list of annotations", path=path)
        gts = []
        for k, e in enumerate(entries):
            where = f"im_id {im_id}, gt {k}"
            if not isinstance(e, dict):
                raise InputError(f"{where}: expected an object, got {e!r}", path=path)
            for f in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
                if f not in e:
                    raise InputError(f"{where}: missing", path=path, field=f)
            obj_id = require_int(e["obj_id"], path=path, field="obj_id", where=where)
            if known_obj_ids is not None and obj_id not in known_obj_ids:
                src = f" ({models_info_path})" if models_info_path is not None else ""
                raise InputError(
                    f"{where}: obj_id {obj_id} is not in models_info{src}", path=path, field="obj_id"
                )
            if _is_placeholder(e["cam_t_m2c"]):
                continue
            t = _translation_m(e["cam_t_m2c"], path, "cam_t_m2c", where)
            R = parse_rotation(e["cam_R_m2c"], path=path, field="cam_R_m2c", where=where)
            info = infos[im_id][k] if infos is not None else None
            gts.append(GTInstance(gt_id=k, obj_id=obj_id, T_cam_obj=make_pose(R, t), info=info))
        out[im_id] = gts
    return out


def _bbox(value: Any, path: Path, field: str, where: str) -> tuple[int, int, int, int]:
    arr = finite_floats(value, 4, path=path, field=field, where=where)
    return tuple(int(round(x)) for x in arr)  # type: ignore[return-value]


def parse_gt_info(e: Any, path: Path, where: str) -> GTInfo:
    if not isinstance(e, dict):
        raise InputError(f"{where}: expected an object, got {e!r}", path=path)
    for f in ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"):
        if f not in e:
            raise InputError(f"{where}: missing", path=path, field=f)
    visib = require_number(e["visib_fract"], path=path, field="visib_fract", where=where)
    if not 0.0 <= visib <= 1.0:
        raise InputError(
            f"{where}: expected a fraction in [0, 1], got {visib}", path=path, field="visib_fract"
        )
    return GTInfo(
        bbox_obj=_bbox(e["bbox_obj"], path, "bbox_obj", where),
        bbox_visib=_bbox(e["bbox_visib"], path, "bbox_visib", where),
        px_count_all=require_int(e["px_count_all"], path=path, field="px_count_all", where=where),
        px_count_valid=require_int(e["px_count_valid"], path=path, field="px_count_valid", where=where),
        px_count_visib=require_int(e["px_count_visib"], path=path, field="px_count_visib", where=where),
        visib_fract=visib,
    )


def read_scene_gt_info(path: str | Path) -> dict[int, list[GTInfo]]:
    """``scene_gt_info.json`` -> {im_id: [GTInfo]}, one per entry of ``scene_gt.json`` (same order)."""
    path = Path(path)
    data = _im_dict(read_json(path), path)
    out: dict[int, list[GTInfo]] = {}
    for im_id in sorted(data):
        entries = data[im_id]
        if not isinstance(entries, list):
            raise InputError(f"im_id {im_id}: expected a list of entries", path=path)
        out[im_id] = [parse_gt_info(e, path, f"im_id {im_id}, gt {k}") for k, e in enumerate(entries)]
    return out
