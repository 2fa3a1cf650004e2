"""Lazy reader of a BOP dataset folder (format of BOP (Hodaň et al., ECCV 2018; BOP Challenge 2020, Hodaň
et al., ECCVW 2020); ``docs/bop.md``), in metres.

Opening a dataset reads nothing. A scene's JSON files are parsed (and validated) the first
time the scene is asked for and then cached; images are never read until one of the
``load_*`` functions is called on a record. Image paths are resolved from one listing of
each modality folder: when a folder exists but an image is missing, the record still holds
the expected path and loading it raises an InputError that names the file.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eprogdr.bop import images as _images
from eprogdr.bop.fields import bop_id, require_int
from eprogdr.bop.json_io import read_json
from eprogdr.bop.models import MODELS_INFO, read_models, read_models_info
from eprogdr.bop.records import ImageRecord, ObjectModel, Scene, TestTarget
from eprogdr.bop.scene_files import read_scene_camera, read_scene_gt
from eprogdr.errors import InputError

TEST_TARGETS_BOP19 = "test_targets_bop19.json"
_RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")
_DEPTH_SUFFIXES = (".png", ".tif")


def _is_scene_dir(entry: os.DirEntry[str]) -> bool:
    return entry.is_dir() and bop_id(entry.name) is not None


def _listing(folder: Path) -> set[str] | None:
    if not folder.is_dir():
        return None
    with os.scandir(folder) as it:
        return {e.name for e in it}


def _resolve(
    folder: Path, names: set[str] | None, stem: str, suffixes: tuple[str, ...], default: str
) -> Path | None:
    if names is None:
        return None
    for s in suffixes:
        if stem + s in names:
            return folder / (stem + s)
    return folder / (stem + default)


class BopDataset:
    """A BOP dataset folder (``<root>/{models,models_eval,<split>/<scene_id>/...}``).

    Lazy: the constructor only checks that ``root`` is a folder. Scenes and models are cached.
    """

    def __init__(
        self, root: str | Path, models_subdir: str = "models", eval_models_subdir: str = "models_eval"
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("expected a BOP dataset folder", path=self.root)
        self.models_dir = self.root / models_subdir
        self.eval_models_dir = self.root / eval_models_subdir
        self._scenes: dict[tuple[str, int], Scene] = {}
        self._models: dict[Path, dict[int, ObjectModel]] = {}
        self._model_ids: frozenset[int] | None = None
        self._model_ids_read = False

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r})"

    # ----------------------------------------------------------------------------- structure

    def splits(self) -> list[str]:
        """Names of the sub-folders that contain scene folders (``train_pbr``, ``test``, ...), sorted."""
        out = []
        with os.scandir(self.root) as it:
            for e in it:
                if e.is_dir() and not e.name.startswith("."):
                    with os.scandir(e.path) as sub:
                        if any(_is_scene_dir(s) for s in sub):
                            out.append(e.name)
        return sorted(out)

    def split_dir(self, split: str) -> Path:
        d = self.root / split
        if not d.is_dir():
            raise InputError(f"no split folder {split!r} (found {self.splits()})", path=d)
        return d

    def scene_ids(self, split: str) -> list[int]:
        """Scene ids of a split (its numeric sub-folders), sorted."""
        with os.scandir(self.split_dir(split)) as it:
            return sorted(int(e.name) for e in it if _is_scene_dir(e))

    def scene_dir(self, split: str, scene_id: int) -> Path:
        d = self.split_dir(split) / f"{scene_id:06d}"
        if not d.is_dir():
            raise InputError(f"no scene {scene_id} in split {split!r}", path=d)
        return d

    # ----------------------------------------------------------------------------- models

    def model_ids(self) -> frozenset[int] | None:
        """Object ids listed in ``models/models_info.json``, or None when there is no models folder."""
        if not self._model_ids_read:
            info_path = self.models_dir / MODELS_INFO
            self._model_ids = frozenset(read_models_info(info_path)) if info_path.is_file() else None
            self._model_ids_read = True
        return self._model_ids

    def _read_models(self, folder: Path) -> dict[int, ObjectModel]:
        if folder not in self._models:
            if not (folder / MODELS_INFO).is_file():
                raise InputError(f"no {MODELS_INFO} in the models folder", path=folder)
            self._models[folder] = read_models(folder)
        return self._models[folder]

    def models(self) -> dict[int, ObjectModel]:
        """{obj_id: ObjectModel} from ``models/`` (metres), loaded once."""
        return self._read_models(self.models_dir)

    def eval_models(self) -> dict[int, ObjectModel]:
        """Models for evaluation: ``models_eval/`` when present, else ``models/``."""
        folder = self.eval_models_dir if (self.eval_models_dir / MODELS_INFO).is_file() else self.models_dir
        return self._read_models(folder)

    # ----------------------------------------------------------------------------- scenes

    def scene(self, split: str, scene_id: int) -> Scene:
        """Parse (once) and return a scene: cameras, GT with info, image paths."""
        key = (split, int(scene_id))
        if key not in self._scenes:
            self._scenes[key] = self._load_scene(split, int(scene_id))
        return self._scenes[key]

    def _load_scene(self, split: str, scene_id: int) -> Scene:
        d = self.scene_dir(split, scene_id)
        cam_path = d / "scene_camera.json"
        if not cam_path.is_file():
            raise InputError("scene folder has no scene_camera.json", path=cam_path)
        cameras = read_scene_camera(cam_path)
        gt_path, info_path = d / "scene_gt.json", d / "scene_gt_info.json"
        gts = {}
        if gt_path.is_file():
            known = self.model_ids()
            gts = read_scene_gt(
                gt_path,
                info_path=info_path if info_path.is_file() else None,
                known_obj_ids=known,
                models_info_path=self.models_dir / MODELS_INFO if known is not None else None,
            )
            extra = sorted(set(gts) - set(cameras))
            if extra:
                raise InputError(f"im_id {extra[0]} has no entry in scene_camera.json", path=gt_path)

        rgb_dir = d / "rgb" if (d / "rgb").is_dir() else d / "gray"
        rgb_names = _listing(rgb_dir)
        depth_dir = d / "depth"
        depth_names = _listing(depth_dir)
        default_rgb = ".jpg" if "pbr" in split else ".png"
        mask_dir, visib_dir = d / "mask", d / "mask_visib"
        has_mask, has_visib = mask_dir.is_dir(), visib_dir.is_dir()

        records = {}
        for im_id, cam in cameras.items():
            stem = f"{im_id:06d}"
            gt = tuple(gts.get(im_id, ()))
            records[im_id] = ImageRecord(
                scene_id=scene_id,
                im_id=im_id,
                camera=cam,
                gt=gt,
                rgb_path=_resolve(rgb_dir, rgb_names, stem, _RGB_SUFFIXES, default_rgb),
                depth_path=_resolve(depth_dir, depth_names, stem, _DEPTH_SUFFIXES, ".png"),
                mask_paths={g.gt_id: mask_dir / f"{stem}_{g.gt_id:06d}.png" for g in gt} if has_mask else {},
                mask_visib_paths=(
                    {g.gt_id: visib_dir / f"{stem}_{g.gt_id:06d}.png" for g in gt} if has_visib else {}
                ),
            )
        return Scene(split=split, scene_id=scene_id, images=records)

    def image(self, split: str, scene_id: int, im_id: int) -> ImageRecord:
        scene = self.scene(split, scene_id)
        if im_id not in scene.images:
            raise InputError(
                f"no im_id {im_id} in scene {scene_id} of split {split!r}",
                path=self.scene_dir(split, scene_id) / "scene_camera.json",
            )
        return scene.images[im_id]

    def images(self, split: str) -> Iterator[ImageRecord]:
        """Every image of a split, by scene then im_id (scenes are parsed as the iteration reaches them)."""
        for scene_id in self.scene_ids(split):
            yield from self.scene(split, scene_id).images.values()

    # ----------------------------------------------------------------------------- targets

    def test_targets(self, filename: str = TEST_TARGETS_BOP19) -> list[TestTarget]:
        """Entries of ``test_targets_bop19.json`` in file order."""
        return read_test_targets(self.root / filename)

    def image_size(self, record: ImageRecord) -> tuple[int, int]:
        """(width, height) of an image from its file header (rgb, else depth); pixels are not decoded."""
        return load_image_size(record)


def read_test_targets(path: str | Path) -> list[TestTarget]:
    """``test_targets_bop19.json`` -> [TestTarget], validated."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError("expected a list of {scene_id, im_id, obj_id, inst_count}", path=path)
    out = []
    for i, e in enumerate(data):
        where = f"entry {i}"
        if not isinstance(e, dict):
            raise InputError(f"{where}: expected an object, got {e!r}", path=path)
        vals = {}
        for f in ("scene_id", "im_id", "obj_id", "inst_count"):
            if f not in e:
                raise InputError(f"{where}: missing", path=path, field=f)
            vals[f] = require_int(e[f], path=path, field=f, where=where)
        if vals["inst_count"] < 1:
            raise InputError(
                f"{where}: expected inst_count >= 1, got {vals['inst_count']}", path=path, field="inst_count"
            )
        out.append(TestTarget(**vals))
    return out


# --------------------------------------------------------------------------------- image loading


def load_image_size(record: ImageRecord) -> tuple[int, int]:
    """(width, height) of a record's image from the file header (rgb, else depth)."""
    path = record.rgb_path or record.depth_path
    if path is None:
        raise InputError(
            f"scene {record.scene_id} im_id {record.im_id} has no rgb, gray or depth image", field="rgb_path"
        )
    return _images.read_image_size(path)


def load_rgb(record: ImageRecord) -> np.ndarray:
    """(H, W, 3) uint8 (gray images repeated over 3 channels)."""
    if record.rgb_path is None:
        raise InputError(
            f"scene {record.scene_id} im_id {record.im_id} has no rgb/ or gray/ folder", field="rgb_path"
        )
    return _images.read_rgb(record.rgb_path)


def load_depth(record: ImageRecord) -> np.ndarray:
    """(H, W) float32 metres, 0 where there is no depth; needs ``camera.depth_scale``."""
    if record.depth_path is None:
        raise InputError(
            f"scene {record.scene_id} im_id {record.im_id} has no depth/ folder", field="depth_path"
        )
    if record.camera.depth_scale is None:
        raise InputError(
            f"scene {record.scene_id} im_id {record.im_id}: scene_camera.json gives no depth_scale",
            path=record.depth_path,
            field="depth_scale",
        )
    return _images.read_depth(record.depth_path, record.camera.depth_scale)


def load_mask(record: ImageRecord, gt_id: int, visible: bool = True) -> np.ndarray:
    """(H, W) bool mask of GT ``gt_id``: visible part (``mask_visib``) or full silhouette (``mask``)."""
    paths = record.mask_visib_paths if visible else record.mask_paths
    if gt_id not in paths:
        kind = "mask_visib" if visible else "mask"
        have = sorted(g.gt_id for g in record.gt)
        raise InputError(
            f"scene {record.scene_id} im_id {record.im_id}: no {kind} for gt_id {gt_id} "
            f"(GT ids {have}; a {kind}/ folder is needed)",
            field="gt_id",
        )
    return _images.read_mask(paths[gt_id])
