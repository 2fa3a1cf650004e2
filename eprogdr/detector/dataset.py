"""Training images of a BOP split as a torch ``Dataset``: the network input and CenterNet's dense targets.

One item is one image of the split (images without a kept instance are negatives). Its boxes are the
``bbox_visib`` of the ground-truth instances of the detector's objects with ``visib_fract`` ≥
``min_visib_fract`` (``scene_gt_info.json``). Training draws a scale/shift jitter and a horizontal flip
(one affine warp from the image to the input) and the colour chain of ``eprogdr.data.augment``; without
``train`` the image is letterboxed as at inference. JPEG files are decoded at a reduced size when the
input is at most half the image (libjpeg's DCT scaling: PIL ``draft``), which is several times faster.

Randomness comes from a generator seeded by (seed, epoch, index): items do not depend on the number of
loader workers, and a resumed run sees the same data. Items hold paths and boxes only (cheap to send to
loader workers).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from eprogdr.bop.dataset import BopDataset
from eprogdr.data.augment import augment, color_augmentation
from eprogdr.detector.config import DetectorDataConfig
from eprogdr.detector.targets import InputTransform, cv2_matrix, encode_targets, letterbox, transform_boxes
from eprogdr.errors import InputError

MIN_KEPT_AREA = 0.3
"""A box cut by the input's border is kept when at least this fraction of its area stays inside."""


@dataclass(frozen=True, eq=False)
class ImageItem:
    """One image: its file, size (w, h) px, and the kept boxes (N, 4) x, y, w, h px with class indices."""

    scene_id: int
    im_id: int
    rgb_path: Path
    image_wh: tuple[int, int]
    boxes: np.ndarray
    classes: np.ndarray


def read_rgb_reduced(path: Path, min_wh: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) uint8: the image, a JPEG decoded at the smallest DCT reduction still ≥ ``min_wh``."""
    try:
        with Image.open(path) as im:
            if im.format == "JPEG":
                im.draft("RGB", (max(int(min_wh[0]), 1), max(int(min_wh[1]), 1)))
            im.load()
            if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
                raise InputError(
                    f"expected an 8-bit colour or gray image, got PIL mode {im.mode!r}", path=path
                )
            return np.asarray(im.convert("RGB") if im.mode != "RGB" else im, dtype=np.uint8).copy()
    except FileNotFoundError:
        raise InputError("image file not found", path=path) from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"cannot decode the image (truncated or corrupt?): {e}", path=path) from None


def index_images(
    dataset: BopDataset,
    split: str,
    obj_ids: Sequence[int],
    min_visib_fract: float,
    scene_ids: Sequence[int] | None = None,
) -> list[ImageItem]:
    """The images of ``split`` (or of ``scene_ids``) with their kept boxes (module docstring)."""
    class_index = {int(o): i for i, o in enumerate(obj_ids)}
    items = []
    for sid in dataset.scene_ids(split) if scene_ids is None else scene_ids:
        for im_id, rec in sorted(dataset.scene(split, sid).images.items()):
            if rec.rgb_path is None:
                raise InputError(
                    f"scene {sid} im_id {im_id} has no rgb/ or gray/ image",
                    path=dataset.scene_dir(split, sid),
                )
            boxes, classes = [], []
            for g in rec.gt:
                if g.obj_id not in class_index:
                    continue
                if g.info is None:
                    raise InputError(
                        f"scene {sid} im_id {im_id}: no scene_gt_info.json entry for gt_id {g.gt_id}; the "
                        "detector trains on its bbox_visib",
                        path=dataset.scene_dir(split, sid) / "scene_gt_info.json",
                    )
                x, y, w, h = g.info.bbox_visib
                if g.info.visib_fract >= min_visib_fract and w > 0 and h > 0:
                    boxes.append((x, y, w, h))
                    classes.append(class_index[g.obj_id])
            items.append(
                ImageItem(
                    sid,
                    im_id,
                    rec.rgb_path,
                    dataset.image_size(rec),
                    np.asarray(boxes, np.float64).reshape(-1, 4),
                    np.asarray(classes, np.int64),
                )
            )
    return items


def clip_boxes(xyxy: np.ndarray, input_wh: tuple[int, int], min_box_px: float) -> np.ndarray:
    """Boolean mask of the boxes kept after clipping to the input, and clips ``xyxy`` in place."""
    area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
    xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, input_wh[0])
    xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, input_wh[1])
    w, h = xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]
    return (w >= min_box_px) & (h >= min_box_px) & (w * h >= MIN_KEPT_AREA * np.maximum(area, 1e-9))


class DetectorDataset(Dataset):
    """Images of ``split`` (optionally only ``scene_ids``) for objects ``obj_ids`` (the class order).

    Items are indexed by ``index`` or ``(epoch, index)`` (the epoch seeds the augmentation) and hold
    ``image`` (3, H, W) float [0, 1] and the targets of ``encode_targets`` at ``stride``.
    """

    def __init__(
        self,
        dataset: BopDataset,
        split: str,
        obj_ids: Sequence[int],
        config: DetectorDataConfig,
        stride: int,
        *,
        scene_ids: Sequence[int] | None = None,
        train: bool = True,
        seed: int = 0,
    ):
        self.obj_ids = tuple(int(o) for o in obj_ids)
        self.config, self.stride, self.train, self.seed = config, int(stride), train, seed
        self.input_wh = (config.input_width, config.input_height)
        self.items = index_images(dataset, split, self.obj_ids, config.min_visib_fract, scene_ids)
        if not self.items:
            raise InputError(f"no image in split {split!r}", path=dataset.split_dir(split))
        if not any(len(it.boxes) for it in self.items):
            raise InputError(
                f"no instance of objects {list(self.obj_ids)} with visib_fract >= {config.min_visib_fract} "
                f"in split {split!r}",
                path=dataset.split_dir(split),
            )
        self._transform = color_augmentation()

    def __len__(self) -> int:
        return len(self.items)

    def input_transform(self, image_wh: tuple[int, int], rng: np.random.Generator | None) -> InputTransform:
        """The letterbox (``rng`` None), or it jittered: scale about the image centre, shift and flip."""
        base, _ = letterbox(image_wh, self.input_wh)
        if rng is None:
            return base
        c = self.config
        W, H = image_wh
        a = min(self.input_wh[0] / W, self.input_wh[1] / H) * rng.uniform(
            1 - c.scale_jitter, 1 + c.scale_jitter
        )
        centre = np.array([base.scale[0] * W, base.scale[1] * H]) / 2
        shift = rng.uniform(-c.shift_jitter, c.shift_jitter, 2) * np.array(self.input_wh)
        b = centre + shift - a * np.array([W, H]) / 2
        sx = a
        if rng.random() < c.flip_prob:
            sx, b[0] = -a, self.input_wh[0] - b[0]
        return InputTransform((float(sx), float(a)), (float(b[0]), float(b[1])))

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        item = self.items[index]
        rng = np.random.default_rng([self.seed, epoch, index]) if self.train else None
        tf = self.input_transform(item.image_wh, rng)
        W, H = item.image_wh
        need = (abs(tf.scale[0]) * W, abs(tf.scale[1]) * H)
        img = read_rgb_reduced(item.rgb_path, (int(np.ceil(need[0])), int(np.ceil(need[1]))))
        A = tf.matrix
        # warp from the decoded (maybe reduced) image: compose with its scale to the original pixels
        red = np.array([W / img.shape[1], H / img.shape[0]])
        A_img = A.copy()
        A_img[:, :2] = A[:, :2] * red[None, :]
        warped = cv2.warpAffine(
            img, cv2_matrix(A_img), self.input_wh, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        boxes = transform_boxes(item.boxes, A)
        keep = clip_boxes(boxes, self.input_wh, self.config.min_box_px)
        s = self.stride
        targets = encode_targets(
            boxes[keep],
            item.classes[keep],
            len(self.obj_ids),
            (self.input_wh[1] // s, self.input_wh[0] // s),
            s,
        )
        t = torch.from_numpy(warped).permute(2, 0, 1).contiguous()
        if rng is not None and rng.random() < self.config.color_aug_prob:
            image = augment(t, self._transform, int(rng.integers(2**31)))
        else:
            image = t.float() / 255.0
        return {"image": image, **{k: torch.from_numpy(v) for k, v in targets.items()}}
