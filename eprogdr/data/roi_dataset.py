"""Training RoIs of a BOP split as a torch ``Dataset``: zoomed-in crops and GDRNPP's dense targets.

One item is one ground-truth instance (visible fraction ≥ ``min_visib_fract`` and ≥ ``min_px_visib``
visible pixels, GDRNPP's filters). Its targets at output resolution:

- ``xyz`` (3, R, R): normalised object coordinates x̂ of the object rendered *alone* (amodal) through
  the crop camera K' with the project's renderer — GDRNPP's online ``XYZ_BP`` targets, so real BOP
  datasets (which ship no coordinate maps) work unchanged; ``mask_amodal`` is where that render hits.
- ``mask_visib`` (R, R): the dataset's ``mask_visib`` resampled (nearest).
- ``region`` (R, R) int: 1 + index of the nearest of the 64 FPS points, 0 off the object.
- ``site`` (3,): SITE targets; ``T_cam_obj`` (4, 4) the ground truth used for all targets.

Symmetric objects: GDRNPP trains coordinates against one arbitrary member of the symmetry class, which
asks the network to tell apart poses no image can tell apart. Here every target is built from the
member whose *allocentric* rotation is closest to the identity (``closest_symmetric`` with R_ray as the
reference), a function of what the camera sees; the pose losses still take the closest symmetric pose.

Randomness (DZI, colour) is drawn from a generator seeded by (seed, epoch, index): items do not depend on
the number of loader workers, and a resumed run sees the same data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from eprogdr.bop.dataset import BopDataset, load_mask, load_rgb
from eprogdr.bop.records import ObjectModel
from eprogdr.data.augment import augment, color_augmentation
from eprogdr.data.config import RoiDataConfig
from eprogdr.data.crop import CropBox, crop_image, crop_intrinsics, dzi_crop, grid_points, inference_crop
from eprogdr.data.object_geometry import ObjectGeometry
from eprogdr.errors import InputError
from eprogdr.net.pose_decoding import closest_symmetric, ray_rotation, translation_to_site
from eprogdr.render import RenderInstance, render_scene


@dataclass(frozen=True)
class RoiItem:
    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int


def clip_box(bbox: Sequence[float], W: int, H: int) -> np.ndarray:
    """GDRNPP's AMODAL_CLIP box: the amodal box clipped to the image, as (x, y, w, h)."""
    x, y, w, h = (float(v) for v in bbox)
    x0, y0 = max(x, 0.0), max(y, 0.0)
    x1, y1 = min(x + w, W - 1.0), min(y + h, H - 1.0)
    return np.array([x0, y0, max(x1 - x0, 1.0), max(y1 - y0, 1.0)])


def crop_inputs(rgb: np.ndarray, K: np.ndarray, crop: CropBox, input_res: int, output_res: int) -> dict:
    """What the network needs of one crop, shared by training and inference (numpy, float32).

    roi_img (input_res, input_res, 3) uint8; x2d (R², 2) px; coord2d (2, R, R) = x2d / (W, H);
    center (2,), scale (), box_wh (2,), zoom () = R / s; K (3, 3).
    """
    H, W = rgb.shape[:2]
    x2d = grid_points(crop, output_res)
    coord2d = (x2d / np.array([W, H])).T.reshape(2, output_res, output_res)
    return {
        "roi_img": crop_image(rgb, crop, input_res),
        "x2d": x2d.astype(np.float32),
        "coord2d": coord2d.astype(np.float32),
        "center": np.asarray(crop.center, np.float32),
        "scale": np.float32(crop.scale),
        "box_wh": np.asarray(crop.box_wh, np.float32),
        "zoom": np.float32(output_res / crop.scale),
        "K": np.asarray(K, np.float32),
    }


class RoiDataset(Dataset):
    """GT instances of ``split`` (optionally only ``scene_ids``) of objects ``obj_ids`` (the class order).

    train=True: DZI crops and colour augmentation; False: the inference crop of the amodal box.
    Items are indexed by ``index`` or ``(epoch, index)`` (the epoch seeds the augmentation).
    """

    def __init__(
        self,
        dataset: BopDataset,
        split: str,
        obj_ids: Sequence[int],
        models: Mapping[int, ObjectModel],
        geometries: Mapping[int, ObjectGeometry],
        config: RoiDataConfig,
        input_res: int,
        output_res: int,
        *,
        scene_ids: Sequence[int] | None = None,
        train: bool = True,
        seed: int = 0,
    ):
        self.dataset, self.split, self.config, self.train, self.seed = dataset, split, config, train, seed
        self.input_res, self.output_res = input_res, output_res
        self.obj_ids = tuple(int(i) for i in obj_ids)
        self.class_index = {o: i for i, o in enumerate(self.obj_ids)}
        missing = [o for o in self.obj_ids if o not in models or o not in geometries]
        if missing:
            raise InputError(f"objects {missing} have no model in {dataset.models_dir}", field="obj_ids")
        self.models, self.geometries = models, geometries
        self._transform = color_augmentation()
        self.items = self._index(scene_ids)
        if not self.items:
            raise InputError(
                f"no training instance of objects {list(self.obj_ids)} with visib_fract >= "
                f"{config.min_visib_fract} in split {split!r}",
                path=dataset.split_dir(split),
            )

    def _index(self, scene_ids: Sequence[int] | None) -> list[RoiItem]:
        c = self.config
        items = []
        for sid in self.dataset.scene_ids(self.split) if scene_ids is None else scene_ids:
            for im_id, rec in sorted(self.dataset.scene(self.split, sid).images.items()):
                for g in rec.gt:
                    if g.obj_id not in self.class_index or g.info is None:
                        continue
                    if g.info.visib_fract >= c.min_visib_fract and g.info.px_count_visib >= c.min_px_visib:
                        items.append(RoiItem(sid, im_id, g.gt_id, g.obj_id))
        return items

    def __len__(self) -> int:
        return len(self.items)

    def canonical_pose(self, obj_id: int, T_cam_obj: np.ndarray) -> np.ndarray:
        """The symmetric equivalent of T_cam_obj whose allocentric rotation is nearest the identity."""
        syms = self.geometries[obj_id].symmetries
        if len(syms) == 1:
            return T_cam_obj
        T = torch.from_numpy(T_cam_obj)[None]
        ref = ray_rotation(T[:, :3, 3])
        return closest_symmetric(ref, T, torch.from_numpy(syms)[None])[0].numpy()

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        c = self.config
        item = self.items[index]
        rng = np.random.default_rng([self.seed, epoch, index])
        rec = self.dataset.image(self.split, item.scene_id, item.im_id)
        gt = next(g for g in rec.gt if g.gt_id == item.gt_id)
        rgb = load_rgb(rec)
        H, W = rgb.shape[:2]
        K = np.asarray(rec.camera.K, np.float64)
        box = clip_box(gt.info.bbox_obj, W, H)
        if self.train:
            crop = dzi_crop(box, (W, H), rng, pad=c.pad, shift=c.dzi_shift, scale=c.dzi_scale)
        else:
            crop = inference_crop(box, (W, H), pad=c.pad)
        out = crop_inputs(rgb, K, crop, self.input_res, self.output_res)
        img = torch.from_numpy(out.pop("roi_img")).permute(2, 0, 1).contiguous()
        if self.train and rng.random() < c.color_aug_prob:
            out["roi_img"] = augment(img, self._transform, int(rng.integers(2**31)))
        else:
            out["roi_img"] = img.float() / 255.0
        R = self.output_res
        T = self.canonical_pose(item.obj_id, np.asarray(gt.T_cam_obj, np.float64))
        K_crop = crop_intrinsics(K, crop, R)
        render = render_scene(
            [RenderInstance(self.models[item.obj_id].mesh, T, 0)], K_crop, R, R, amodal=False
        )
        hit = render.instance_index >= 0
        geo = self.geometries[item.obj_id]
        xyz = np.where(hit[..., None], (render.xyz - geo.bbox_min) / geo.bbox_size, 0.0)
        visib = crop_image(load_mask(rec, item.gt_id).view(np.uint8), crop, R, cv2.INTER_NEAREST) > 0
        region = np.zeros((R, R), np.int64)
        if hit.any():
            pts = render.xyz[hit].astype(np.float64)
            d = ((pts[:, None, :] - geo.fps_points[None]) ** 2).sum(-1)
            region[hit] = 1 + d.argmin(1)
        tt = torch.from_numpy(T[None, :3, 3])
        site = translation_to_site(
            tt,
            torch.from_numpy(out["center"][None]).double(),
            torch.from_numpy(out["box_wh"][None]).double(),
            torch.tensor([float(out["zoom"])], dtype=torch.float64),
            torch.from_numpy(K[None]),
        )[0].numpy()
        out.update(
            xyz=xyz.transpose(2, 0, 1).astype(np.float32),
            mask_amodal=hit.astype(np.float32),
            mask_visib=(visib & hit).astype(np.float32),
            region=region,
            site=site.astype(np.float32),
            T_cam_obj=T.astype(np.float32),
            class_index=np.int64(self.class_index[item.obj_id]),
            obj_id=np.int64(item.obj_id),
        )
        return out
