"""A set of images of one static scene: a BOP scene folder, or a plain folder with ``cameras.json``.

``load_image_set(path)`` reads and validates either form (schema: ``docs/images.md``) and decodes every
image once, so a corrupt file is refused before any work, with an error naming the file and field:

- a **BOP scene folder** (``<dataset>/<split>/<scene_id>/``): ``rgb/`` (or ``gray/``),
  ``scene_camera.json``, optional ``depth/`` and, when present, ``scene_gt.json`` /
  ``scene_gt_info.json`` (then the run is scored). Its ids are the BOP ones.
- a **plain folder** of images (``.png``, ``.jpg``, ``.jpeg``, ``.tif``) with ``cameras.json``: per image
  its intrinsics, optionally ``T_world_cam`` (metres) with its uncertainty, a depth file and its scale.
  Scene id 0; image ids are the positions of the file names in sorted order.

The set is used through :meth:`ImageSet.as_dataset`, which gives the pipeline (``build_problems``)
and the metrics (``eprogdr.metrics.evaluate``) the part of ``BopDataset`` they use, for this one scene.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from eprogdr.bop import images as bop_images
from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.fields import bop_id, finite_floats, parse_depth_scale, require_range
from eprogdr.bop.json_io import read_json
from eprogdr.bop.records import Camera, ImageRecord, ObjectModel, Scene
from eprogdr.errors import InputError
from eprogdr.geometry import MAX_TRANSLATION_M, check_intrinsics, check_pose

CAMERAS_JSON = "cameras.json"
SCENE_CAMERA_JSON = "scene_camera.json"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
SIGMA_ROTATION_DEG = (1e-6, 180.0)
"""The range of ``T_world_cam_sigma.rotation_deg``: below it the camera is fixed (give no uncertainty
for that), above it the uncertainty is no information."""
SIGMA_TRANSLATION_M = (1e-6, MAX_TRANSLATION_M)
"""The range of ``T_world_cam_sigma.translation_m`` (1 µm to 10 km)."""
COVARIANCE_EIGENVALUES = (SIGMA_ROTATION_DEG[0] * math.pi / 180.0) ** 2, MAX_TRANSLATION_M**2
"""The range of the eigenvalues of ``T_world_cam_covariance`` (the squares of the sigma ranges)."""
_ENTRY_KEYS = {"K", "T_world_cam", "T_world_cam_sigma", "T_world_cam_covariance", "depth", "depth_scale"}


@dataclass(frozen=True, eq=False)
class ImageSet:
    """The images of one scene, validated.

    kind: ``"bop"`` (a BOP scene folder) or ``"folder"`` (a plain folder with ``cameras.json``).
    records: ``im_id -> ImageRecord`` (camera, ground truth when present, file paths).
    names: ``im_id -> file name`` (relative to ``root``). camera_covariances: ``im_id -> (6, 6)``
    covariance of ``ξ = [ω, v]`` (GTSAM's ``T · Exp(ξ)``) of the images that give an uncertainty
    for their ``T_world_cam``. dataset_root: the BOP dataset above a BOP scene folder (for its
    ``models/``), else None. split: the split name the set answers to (``as_dataset``).
    """

    root: Path
    kind: Literal["bop", "folder"]
    scene_id: int
    records: Mapping[int, ImageRecord]
    names: Mapping[int, str]
    camera_covariances: Mapping[int, np.ndarray] = field(default_factory=dict)
    dataset_root: Path | None = None
    split: str = "images"

    @property
    def im_ids(self) -> list[int]:
        return sorted(self.records)

    @property
    def has_ground_truth(self) -> bool:
        """Whether the images carry ground-truth poses with visibilities (the run can be scored)."""
        return any(r.gt for r in self.records.values()) and all(
            g.info is not None for r in self.records.values() for g in r.gt
        )

    @property
    def all_cameras_posed(self) -> bool:
        """Whether every image gives ``T_world_cam`` (``--cameras known`` is possible)."""
        return all(r.camera.T_world_cam is not None for r in self.records.values())

    def camera_file(self) -> Path:
        return self.root / (SCENE_CAMERA_JSON if self.kind == "bop" else CAMERAS_JSON)

    def as_dataset(
        self, models: Mapping[int, ObjectModel], eval_models: Mapping[int, ObjectModel] | None = None
    ) -> ImageSetDataset:
        """The set as a one-scene dataset with these object models (``eval_models``: for scoring)."""
        return ImageSetDataset(self, dict(models), dict(eval_models or models))


class ImageSetDataset:
    """An :class:`ImageSet` with object models, through the part of ``BopDataset``'s interface that
    ``sceneopt.pipeline`` and ``eprogdr.metrics.evaluate`` use (one split, one scene).

    ``root`` is the image folder itself, where no ``test_targets_bop19.json`` lies: the metrics take
    their targets from the ground truth (every instance with ``visib_fract >= 0.1``).
    """

    def __init__(self, images: ImageSet, models: dict[int, ObjectModel], eval_models: dict[int, ObjectModel]):
        self.image_set = images
        self.root = images.root
        self._models = models
        self._eval_models = eval_models
        self._scene = Scene(split=images.split, scene_id=images.scene_id, images=dict(images.records))

    def _check_split(self, split: str) -> None:
        if split != self.image_set.split:
            raise InputError(f"expected split {self.image_set.split!r}, got {split!r}", field="split")

    def splits(self) -> list[str]:
        return [self.image_set.split]

    def scene_ids(self, split: str) -> list[int]:
        self._check_split(split)
        return [self.image_set.scene_id]

    def scene(self, split: str, scene_id: int) -> Scene:
        self._check_split(split)
        if int(scene_id) != self.image_set.scene_id:
            raise InputError(
                f"no scene {scene_id} (the images are scene {self.image_set.scene_id})", field="scene_id"
            )
        return self._scene

    def images(self, split: str) -> Iterator[ImageRecord]:
        self._check_split(split)
        return iter([self.image_set.records[i] for i in self.image_set.im_ids])

    def models(self) -> dict[int, ObjectModel]:
        return self._models

    def eval_models(self) -> dict[int, ObjectModel]:
        return self._eval_models

    def image_size(self, record: ImageRecord) -> tuple[int, int]:
        return bop_images.read_image_size(record.rgb_path)


# ------------------------------------------------------------------------------------------ loading


def load_image_set(path: str | Path, *, decode: bool = True) -> ImageSet:
    """Read a BOP scene folder or a plain folder with ``cameras.json`` (see the module docstring).

    decode: decode every image (and depth) now, so a truncated or corrupt file fails here, before
    any work (without it only the image headers are read, for the intrinsics' check). Raises
    InputError naming the file and field.
    """
    root = Path(path)
    if not root.exists():
        raise InputError("image folder not found", path=root, field="IMAGES")
    if not root.is_dir():
        raise InputError(
            "expected a folder (a BOP scene folder, or images with a cameras.json)", path=root, field="IMAGES"
        )
    if (root / SCENE_CAMERA_JSON).is_file():
        out = _load_bop_scene(root)
    elif (root / CAMERAS_JSON).is_file():
        out = _load_plain_folder(root)
    else:
        n = len(_image_files(root))
        if n == 0:
            raise InputError(
                "no images: expected a BOP scene folder (rgb/, scene_camera.json) or image files "
                f"({', '.join(IMAGE_SUFFIXES)}) with a {CAMERAS_JSON}",
                path=root,
                field="IMAGES",
            )
        raise InputError(
            f"has {n} image(s) but no {CAMERAS_JSON} giving each image's intrinsics (docs/images.md)",
            path=root / CAMERAS_JSON,
        )
    for im_id in out.im_ids:
        _check_image(out, out.records[im_id], decode)
    return out


def _image_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _check_image(images: ImageSet, rec: ImageRecord, decode: bool) -> None:
    """The image decodes (with ``decode``; else its header is read), its K passes the estimator's rule
    for its size (``eprogdr.geometry.check_intrinsics``, one rule for both), its depth decodes, has
    the image's size and is in metres with its ``depth_scale``."""
    assert rec.rgb_path is not None
    if decode:
        H, W = bop_images.read_rgb(rec.rgb_path).shape[:2]
    else:
        W, H = bop_images.read_image_size(rec.rgb_path)
    check_intrinsics(
        rec.camera.K,
        (W, H),
        path=images.camera_file(),
        field="cam_K" if images.kind == "bop" else "K",
        where=images.names[rec.im_id],
    )
    if decode and rec.depth_path is not None and rec.camera.depth_scale is not None:
        depth = bop_images.read_depth(rec.depth_path, rec.camera.depth_scale)
        if depth.shape != (H, W):
            raise InputError(
                f"depth is {depth.shape[1]}x{depth.shape[0]}, the image {W}x{H}", path=rec.depth_path
            )
        _check_depth_scale(images, rec, depth)


def _check_depth_scale(images: ImageSet, rec: ImageRecord, depth_m: np.ndarray) -> None:
    """A depth whose median reading is no plausible distance: the depth_scale is for another unit."""
    problem = bop_images.depth_unit_problem(depth_m)
    if problem is None:
        return
    _, median = problem
    scale = float(rec.camera.depth_scale)  # type: ignore[arg-type]
    lo, hi = bop_images.PLAUSIBLE_DEPTH_M
    fix = scale / 10.0 ** round(math.log10(median))  # the scale that brings the median nearest 1 m
    raise InputError(
        f"{images.names[rec.im_id]}: with depth_scale {scale:g} its median depth is {median:.4g} m, where "
        f"{lo:g} to {hi:g} m is plausible: raw depth x depth_scale must be millimetres (depth_scale "
        f"{fix:g}?)",
        path=images.camera_file(),
        field="depth_scale",
    )


def _load_bop_scene(root: Path) -> ImageSet:
    scene_id = bop_id(root.name)
    if scene_id is None:
        raise InputError(
            "a BOP scene folder is named by its scene id, of the digits 0-9 (e.g. 000048)",
            path=root,
            field="IMAGES",
        )
    split = root.parent.name
    ds = BopDataset(root.parent.parent)
    scene = ds.scene(split, scene_id)
    if not scene.images:
        raise InputError("lists no images", path=root / SCENE_CAMERA_JSON)
    rgb_dir = root / "rgb" if (root / "rgb").is_dir() else root / "gray"
    if not rgb_dir.is_dir():
        raise InputError("scene folder has no rgb/ (or gray/) folder of images", path=root, field="IMAGES")
    on_disk = set(_image_files(rgb_dir))
    if not on_disk:
        raise InputError("no images in the folder", path=rgb_dir, field="IMAGES")
    listed = {r.rgb_path.name for r in scene.images.values() if r.rgb_path is not None}
    extra = sorted(on_disk - listed)
    if extra:
        raise InputError(
            f"image {rgb_dir.name}/{extra[0]} has no entry in {SCENE_CAMERA_JSON} (its intrinsics)",
            path=root / SCENE_CAMERA_JSON,
        )
    for im_id, rec in sorted(scene.images.items()):
        if rec.rgb_path is None or not rec.rgb_path.is_file():
            raise InputError(
                f"im_id {im_id} has no image file ({rgb_dir.name}/{im_id:06d}.png or .jpg)",
                path=root / SCENE_CAMERA_JSON,
            )
    records = {}
    for im_id, rec in scene.images.items():
        # A depth folder without this image's file, or without a depth_scale, is no depth for it.
        has_depth = rec.depth_path is not None and rec.depth_path.is_file() and rec.camera.depth_scale
        records[im_id] = rec if has_depth else _replace_depth(rec, None)
    names = {i: f"{rgb_dir.name}/{r.rgb_path.name}" for i, r in records.items()}
    return ImageSet(
        root=root,
        kind="bop",
        scene_id=scene_id,
        records=records,
        names=names,
        dataset_root=ds.root,
        split=split,
    )


def _replace_depth(rec: ImageRecord, depth: Path | None) -> ImageRecord:
    return ImageRecord(
        scene_id=rec.scene_id,
        im_id=rec.im_id,
        camera=rec.camera,
        gt=rec.gt,
        rgb_path=rec.rgb_path,
        depth_path=depth,
        mask_paths=rec.mask_paths,
        mask_visib_paths=rec.mask_visib_paths,
    )


def _matrix(value: Any, n: int, *, path: Path, field: str, where: str) -> np.ndarray:
    """An (n, n) matrix given nested ([[...], ...], n rows of n) or flat (n·n numbers, row-major)."""
    if isinstance(value, list) and len(value) == n and all(isinstance(r, list) for r in value):
        ragged = [len(r) for r in value]
        if any(m != n for m in ragged):
            raise InputError(
                f"{where}: expected {n} rows of {n} numbers, got rows of {ragged}", path=path, field=field
            )
        value = [x for r in value for x in r]
    return finite_floats(value, n * n, path=path, field=field, where=where).reshape(n, n)


def _intrinsics(value: Any, path: Path, where: str) -> np.ndarray:
    K = _matrix(value, 3, path=path, field="K", where=where)
    return check_intrinsics(K, path=path, field="K", where=where)  # the image size: _check_image


def _pose(value: Any, path: Path, where: str) -> np.ndarray:
    T = _matrix(value, 4, path=path, field="T_world_cam", where=where)
    return check_pose(T, path=path, field="T_world_cam", where=where)


def _covariance(entry: dict, path: Path, where: str) -> np.ndarray | None:
    if "T_world_cam_sigma" in entry and "T_world_cam_covariance" in entry:
        raise InputError(
            f"{where}: give T_world_cam_sigma or T_world_cam_covariance, not both",
            path=path,
            field="T_world_cam_covariance",
        )
    if ("T_world_cam_sigma" in entry or "T_world_cam_covariance" in entry) and "T_world_cam" not in entry:
        raise InputError(f"{where}: an uncertainty without T_world_cam", path=path, field="T_world_cam")
    if "T_world_cam_sigma" in entry:
        s = entry["T_world_cam_sigma"]
        fld = "T_world_cam_sigma"
        if not isinstance(s, dict) or set(s) != {"rotation_deg", "translation_m"}:
            raise InputError(
                f'{where}: expected {{"rotation_deg": number, "translation_m": number}}, got {s!r}',
                path=path,
                field=fld,
            )
        rot = require_range(
            s["rotation_deg"],
            *SIGMA_ROTATION_DEG,
            path=path,
            field=f"{fld}.rotation_deg",
            where=where,
            unit=" degrees (smaller: give no uncertainty, the camera is then fixed)",
        )
        trans = require_range(
            s["translation_m"],
            *SIGMA_TRANSLATION_M,
            path=path,
            field=f"{fld}.translation_m",
            where=where,
            unit=" m (smaller: give no uncertainty, the camera is then fixed)",
        )
        return np.diag([math.radians(rot) ** 2] * 3 + [trans**2] * 3)
    if "T_world_cam_covariance" in entry:
        fld = "T_world_cam_covariance"
        C = _matrix(entry[fld], 6, path=path, field=fld, where=where)
        lo, hi = COVARIANCE_EIGENVALUES
        ev = np.linalg.eigvalsh(0.5 * (C + C.T)) if np.abs(C).max() <= hi else np.array([np.inf])
        if not np.allclose(C, C.T, rtol=1e-6, atol=1e-12) or not (lo <= ev.min() and ev.max() <= hi):
            raise InputError(
                f"{where}: expected a symmetric positive definite 6x6 matrix (ξ = [ω, v]) with eigenvalues "
                f"in [{lo:.3g}, {hi:g}] (standard deviations of 1e-6 degrees to 10 km)",
                path=path,
                field=fld,
            )
        return 0.5 * (C + C.T)
    return None


def _load_plain_folder(root: Path) -> ImageSet:
    path = root / CAMERAS_JSON
    data = read_json(path, keys_to_int=False)
    if not isinstance(data, dict) or not isinstance(data.get("images"), dict):
        raise InputError(
            'expected an object {"images": {"<file name>": {"K": ...}, ...}} (docs/images.md)',
            path=path,
            field="images",
        )
    unknown_top = sorted(set(data) - {"images", "K"})
    if unknown_top:
        raise InputError(f"unknown key {unknown_top[0]!r} (expected images, K)", path=path)
    default_K = _intrinsics(data["K"], path, "K") if "K" in data else None
    entries: dict[str, Any] = data["images"]
    if not entries:
        raise InputError("lists no images", path=path, field="images")
    on_disk = _image_files(root)
    if not on_disk:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", path=root, field="IMAGES")
    missing = [n for n in on_disk if n not in entries]
    if missing:
        raise InputError(
            f"image {missing[0]} has no entry (its intrinsics K)", path=path, field=f"images.{missing[0]}"
        )
    records: dict[int, ImageRecord] = {}
    names: dict[int, str] = {}
    covs: dict[int, np.ndarray] = {}
    for im_id, name in enumerate(sorted(entries)):
        where = f"images.{name}"
        entry = entries[name]
        file = root / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise InputError(f"{where}: expected a file name inside the folder", path=path, field="images")
        if not file.is_file():
            raise InputError(f"{where}: image file {file} not found", path=path, field="images")
        if file.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(
                f"{where}: expected an image file ({', '.join(IMAGE_SUFFIXES)})", path=path, field="images"
            )
        if not isinstance(entry, dict):
            raise InputError(f"{where}: expected an object, got {entry!r}", path=path, field=where)
        unknown = sorted(set(entry) - _ENTRY_KEYS)
        if unknown:
            raise InputError(
                f"{where}: unknown key {unknown[0]!r} (expected {', '.join(sorted(_ENTRY_KEYS))})",
                path=path,
                field=unknown[0],
            )
        if "K" in entry:
            K = _intrinsics(entry["K"], path, where)
        elif default_K is not None:
            K = default_K
        else:
            raise InputError(f"{where}: missing (3x3 intrinsics, pixels)", path=path, field="K")
        T = _pose(entry["T_world_cam"], path, where) if "T_world_cam" in entry else None
        cov = _covariance(entry, path, where)
        if cov is not None:
            covs[im_id] = cov
        depth_path, depth_scale = None, None
        if "depth" in entry:
            dname = entry["depth"]
            if not isinstance(dname, str) or Path(dname).is_absolute() or ".." in Path(dname).parts:
                raise InputError(
                    f"{where}: expected a file name inside the folder, got {dname!r}",
                    path=path,
                    field="depth",
                )
            depth_path = root / dname
            if not depth_path.is_file():
                raise InputError(f"{where}: depth file {depth_path} not found", path=path, field="depth")
            if "depth_scale" not in entry:
                raise InputError(
                    f"{where}: missing (raw depth value x depth_scale = millimetres)",
                    path=path,
                    field="depth_scale",
                )
            depth_scale = parse_depth_scale(entry["depth_scale"], path=path, where=where)
        elif "depth_scale" in entry:
            raise InputError(f"{where}: depth_scale without depth", path=path, field="depth_scale")
        records[im_id] = ImageRecord(
            scene_id=0,
            im_id=im_id,
            camera=Camera(K=K, depth_scale=depth_scale, T_world_cam=T),
            gt=(),
            rgb_path=file,
            depth_path=depth_path,
        )
        names[im_id] = name
    return ImageSet(
        root=root, kind="folder", scene_id=0, records=records, names=names, camera_covariances=covs
    )


def write_cameras_json(
    path: str | Path,
    entries: Mapping[str, Mapping[str, Any]],
    *,
    K: np.ndarray | None = None,
) -> None:
    """Write a ``cameras.json`` (``entries``: file name -> {K, T_world_cam, ...}), atomically."""
    import json

    from eprogdr.atomic_io import atomic_write_text
    from eprogdr.bop.json_io import to_jsonable

    doc: dict[str, Any] = {}
    if K is not None:
        doc["K"] = to_jsonable(np.asarray(K))
    doc["images"] = {name: to_jsonable(dict(e)) for name, e in sorted(entries.items())}
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
