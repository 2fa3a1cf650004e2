"""``Detector``: an RGB image → 2D detections of the checkpoint's objects (``eprogdr.bop.detections``).

Per image: letterbox to the network input (aspect kept, ``cv2.INTER_AREA``), one forward, CenterNet
decoding (``eprogdr.detector.targets.decode``), boxes mapped back to the original image's pixels and
clipped to it. ``Detection.score`` is the heatmap peak probability in [0, 1]; ``Detection.time`` the
seconds this image took (preprocessing, network and decoding). Device-agnostic.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from eprogdr.bop.detections import Detection
from eprogdr.checkpoints import DEMO, DETECTOR, resolve
from eprogdr.checkpoints.contents import read_detector_checkpoint
from eprogdr.checkpoints.io import export_checkpoint as _export_checkpoint
from eprogdr.checkpoints.io import load_weights
from eprogdr.detector.model import CenterNet
from eprogdr.detector.targets import decode, letterbox
from eprogdr.devices import resolve_device
from eprogdr.errors import InputError

KIND = DETECTOR
"""The ``kind`` field of a detector checkpoint (estimator checkpoints: ``"estimator"``, or none in older
ones)."""


@dataclass(frozen=True)
class DetectorOptions:
    """Inference settings.

    score_threshold: detections below it are dropped. max_detections: per image (the best scores).
    top_k_per_object: at most this many detections of one object per image (instances of the same
    object in one image need it above 1). peak_kernel: the max-pool window of CenterNet's peak NMS
    (odd, cells). nms_iou: also a per-object box NMS at this IoU (None: peaks only). flip_test:
    CenterNet's flip testing (Zhou et al., 2019): the network also sees the mirrored image, and its
    heatmap probabilities and box sizes, mirrored back, are averaged with the image's own (the centre
    offsets are the image's); twice the network's time. The detector trains on mirrored images
    (``data.flip_prob``), so the mirrored pass is no image unlike those it learnt from. On two tuning
    splits (seeds 4242, 4243) at the threshold 0.3 it keeps or raises both recall and precision
    (``docs/model_card_detector.md``).
    """

    score_threshold: float = 0.3
    max_detections: int = 100
    top_k_per_object: int = 10
    peak_kernel: int = 3
    nms_iou: float | None = 0.6
    flip_test: bool = True

    def __post_init__(self) -> None:
        v = self.score_threshold
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise InputError(f"expected a number in [0, 1], got {v!r}", field="score_threshold")
        for name in ("max_detections", "top_k_per_object", "peak_kernel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"expected an integer >= 1, got {v!r}", field=name)
        if self.peak_kernel % 2 == 0:
            raise InputError(f"expected an odd window, got {self.peak_kernel}", field="peak_kernel")
        v = self.nms_iou
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 < v <= 1.0):
            raise InputError(f"expected None or a number in (0, 1], got {v!r}", field="nms_iou")
        if not isinstance(self.flip_test, bool):
            raise InputError(f"expected true or false, got {self.flip_test!r}", field="flip_test")


def resolve_checkpoint(path_or_name: str | Path) -> Path:
    """A checkpoint path, or the packaged file of a shipped name (``"demo"``; ``eprogdr.checkpoints``)."""
    return resolve(DETECTOR, path_or_name)


def check_image(image: np.ndarray) -> np.ndarray:
    """The image as an (H, W, 3) uint8 array, or an InputError naming ``image``."""
    if not isinstance(image, np.ndarray):
        raise InputError(
            f"expected an (H, W, 3) uint8 RGB numpy array, got {type(image).__name__}", field="image"
        )
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(
            f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}", field="image"
        )
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise InputError(f"expected an image of at least 2x2 pixels, got {image.shape}", field="image")
    return image


class Detector:
    """The built-in 2D detector. Build it with :meth:`from_checkpoint`."""

    obj_ids: tuple[int, ...]

    def __init__(
        self,
        model: CenterNet,
        obj_ids: Sequence[int],
        input_wh: tuple[int, int],
        options: DetectorOptions | None = None,
        device: str | torch.device = "cpu",
    ):
        self.device = resolve_device(device)
        self.model = model.eval().to(self.device)
        self.obj_ids = tuple(int(o) for o in obj_ids)
        if len(self.obj_ids) != model.num_classes:
            raise InputError(
                f"{len(self.obj_ids)} object ids for a network of {model.num_classes} classes",
                field="obj_ids",
            )
        self.input_wh = (int(input_wh[0]), int(input_wh[1]))
        self.options = options or DetectorOptions()

    @classmethod
    def from_checkpoint(
        cls,
        path_or_name: str | Path,
        *,
        device: str | torch.device | None = None,
        options: DetectorOptions | None = None,
    ) -> Detector:
        """Load a ``train-detector`` checkpoint (``best.pt``/``last.pt``), an exported one, or ``"demo"``.

        device: default CUDA when available, else CPU; one this machine lacks (``"cuda"`` without a GPU,
        ``"meta"``, a bogus name) is refused before the checkpoint is read (``eprogdr.devices``).
        Float16 weights are loaded as float32.
        """
        device = resolve_device(device)
        path = resolve_checkpoint(path_or_name)
        if path_or_name == DEMO and not path.is_file():
            raise InputError(
                "the demo detector is not installed (eprogdr/checkpoints/demo_detector.pt)", path=path
            )
        ck = read_detector_checkpoint(path)  # every field checked, an estimator checkpoint named
        # the checkpoint's weights (and input normalisation) replace any pretrained ones: nothing to load
        model = CenterNet(ck.network, len(ck.obj_ids), load_pretrained=False)
        load_weights(model, ck.state, path)
        return cls(model, ck.obj_ids, ck.input_wh, options, device)

    def check_objects(self, obj_ids: Sequence[int], where: str | Path | None = None) -> None:
        """Refuse a detector with objects that are not among ``obj_ids`` (e.g. a dataset's models)."""
        unknown = sorted(set(self.obj_ids) - {int(o) for o in obj_ids})
        if unknown:
            raise InputError(
                f"the detector was trained for objects {sorted(self.obj_ids)}; objects {unknown} are not "
                f"among the models {sorted(int(o) for o in obj_ids)}",
                path=where,
            )

    def _prepare(self, image: np.ndarray):
        H, W = image.shape[:2]
        tf, (rw, rh) = letterbox((W, H), self.input_wh)
        small = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA) if (rw, rh) != (W, H) else image
        canvas = np.zeros((self.input_wh[1], self.input_wh[0], 3), np.uint8)
        canvas[:rh, :rw] = small
        return tf, torch.from_numpy(canvas).permute(2, 0, 1)

    def _maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Heatmap probabilities (B, C, Ho, Wo), sizes and offsets (B, 2, Ho, Wo) of images x (B, 3, H, W).

        With ``flip_test`` the mirrored canvas goes through the network in the same batch; mirroring
        the output maps back is exact cell for cell, as the canvas's width is a multiple of the stride.
        """
        n = len(x)
        if self.options.flip_test:
            x = torch.cat([x, torch.flip(x, dims=[3])])
        out = self.model(x)
        # a negative size is no box (decode clamps it at 0): clamped first, so that it does not cancel the
        # other pass's size in the average
        heat, size = torch.sigmoid(out.heatmap.float()), out.size.float().clamp_min(0.0)
        offset = out.offset.float()[:n]
        if self.options.flip_test:
            heat = (heat[:n] + torch.flip(heat[n:], dims=[3])) / 2
            size = (size[:n] + torch.flip(size[n:], dims=[3])) / 2
        return heat, size, offset

    @torch.no_grad()
    def detect_many(
        self, images: Sequence[np.ndarray], ids: Sequence[tuple[int, int]] | None = None
    ) -> list[list[Detection]]:
        """:meth:`detect` of several images in one forward; ``ids``: (scene_id, im_id) per image.

        ``time`` of each detection is the batch's seconds over the number of images.
        """
        t0 = time.perf_counter()
        images = [check_image(im) for im in images]
        ids = list(ids) if ids is not None else [(0, 0)] * len(images)
        if len(ids) != len(images):
            raise InputError(f"{len(ids)} ids for {len(images)} images", field="ids")
        if not images:
            return []
        prepared = [self._prepare(im) for im in images]
        x = torch.stack([p[1] for p in prepared]).to(self.device).float() / 255.0
        o = self.options
        heat, size, offset = self._maps(x)
        raw = decode(
            heat,
            size,
            offset,
            self.model.config.output_stride,
            score_threshold=o.score_threshold,
            max_detections=o.max_detections,
            top_k_per_object=o.top_k_per_object,
            peak_kernel=o.peak_kernel,
            nms_iou=o.nms_iou,
        )
        seconds = (time.perf_counter() - t0) / len(images)
        results = []
        for (tf, _), r, im, (scene_id, im_id) in zip(prepared, raw, images, ids, strict=True):
            H, W = im.shape[:2]
            xyxy = tf.boxes_to_image(r.boxes.cpu().numpy())
            xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, W)
            xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, H)
            dets = []
            for (x0, y0, x1, y1), s, c in zip(
                xyxy, r.scores.cpu().tolist(), r.classes.cpu().tolist(), strict=True
            ):
                if x1 - x0 <= 0 or y1 - y0 <= 0:
                    continue
                dets.append(
                    Detection(
                        int(scene_id),
                        int(im_id),
                        self.obj_ids[int(c)],
                        (float(x0), float(y0), float(x1 - x0), float(y1 - y0)),
                        float(min(max(s, 0.0), 1.0)),
                        seconds,
                    )
                )
            results.append(dets)
        return results

    def detect(self, image: np.ndarray, *, scene_id: int = 0, im_id: int = 0) -> list[Detection]:
        """Detections of one (H, W, 3) uint8 RGB image, best score first; boxes in its pixels."""
        return self.detect_many([image], [(scene_id, im_id)])[0]


def export_checkpoint(src: str | Path, dst: str | Path, *, half: bool = True) -> None:
    """A weights-only inference checkpoint of a ``train-detector`` checkpoint (float16 by default), with
    its kind; an estimator checkpoint is refused (``eprogdr.checkpoints.io`` exports either kind)."""
    _export_checkpoint(src, dst, half=half, kind=DETECTOR)


__all__ = ["DEMO", "Detector", "DetectorOptions", "check_image", "export_checkpoint", "resolve_checkpoint"]
