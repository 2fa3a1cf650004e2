"""``Estimator``: from an image, its intrinsics and 2D detections to one pose distribution per detection.

Per image, batched over its detections (EPRO-GDR inference):
1. the inference crop of each box (centre, 1.5 · max side) and one network forward for all of them;
2. the initial pose from the *filtered* correspondences (points whose visible-mask probability is
   ≥ ``mask_threshold``; EPnP on the top 20 % by weight), competing on cost with EPnP on all points and
   with the Patch-PnP pose;
3. Gauss-Newton / LM to the mode on all points, AMIS samples with densities (``pose_distribution``),
   with the √(N_test / N_train) weight correction of the checkpoint's training resolution;
4. with a depth image, before sampling: GDRNPP's depth refinement of the mode's translation, whose
   depth becomes a ``DepthPrior`` (± the refinement's residual spread): the mode and the samples are
   those of the posterior given the image *and* the depth.

It implements the ``DistributionSource`` interface (``distributions_for_image``), so ``sceneopt`` takes
it in place of the simulator. Device-agnostic: the network and the PnP run on ``device``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from eprogdr.bop.dataset import load_depth, load_rgb
from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ImageRecord, ObjectModel
from eprogdr.data.crop import check_box_in_image, inference_crop
from eprogdr.data.roi_dataset import crop_inputs
from eprogdr.distribution import DetectionDistribution, PoseDistribution
from eprogdr.errors import InputError
from eprogdr.estimator.depth_refine import depth_refine_translation
from eprogdr.net.model import EProGDR, NetworkOutput
from eprogdr.pnp.distribution import (
    DepthPrior,
    DepthRange,
    DistributionOptions,
    box_depth_range,
    pose_distribution,
    posterior_mode,
)
from eprogdr.pnp.solve import solve_pnp
from eprogdr.train.checkpoint import checkpoint_path, load_checkpoint, load_weights, save_inference_copy
from eprogdr.train.config import config_from_mapping

DEMO = "demo"
"""Name of the shipped checkpoint of the built-in demo objects (``eprogdr/checkpoints/``)."""
_PACKAGED = {DEMO: "demo_estimator.pt"}


@dataclass(frozen=True)
class EstimatorOptions:
    """Inference settings.

    num_samples: AMIS samples per detection. mask_threshold: visible-mask probability of the points used
    for the initial pose. use_patch_pnp: offer the Patch-PnP pose as an initial candidate.
    depth_refine_iterations / depth_refine_threshold: GDRNPP's depth refinement (with a depth image).
    depth_sigma_min: metres, the least standard deviation of a refined depth (sensor noise and the
    depth of the surface the mesh and the sensor disagree on).
    max_batch: RoIs per network forward. seed: AMIS generator seed (results are reproducible).
    on_invalid: a detection whose correspondences give no valid pose (e.g. every point behind the camera)
    gets ``None`` in its place (``"none"``) or raises an ``InputError`` naming it (``"raise"``).
    """

    num_samples: int = 512
    mask_threshold: float = 0.5
    use_patch_pnp: bool = True
    depth_refine_iterations: int = 2
    depth_refine_threshold: float = 0.8
    depth_sigma_min: float = 0.005
    max_batch: int = 64
    seed: int = 0
    on_invalid: Literal["none", "raise"] = "none"

    def __post_init__(self) -> None:
        if (
            isinstance(self.num_samples, bool)
            or not isinstance(self.num_samples, int)
            or self.num_samples < 4
        ):
            raise InputError(f"expected an integer >= 4, got {self.num_samples!r}", field="num_samples")
        if not 0.0 <= self.mask_threshold < 1.0:
            raise InputError(
                f"expected a number in [0, 1), got {self.mask_threshold!r}", field="mask_threshold"
            )
        if not self.depth_sigma_min > 0:
            raise InputError(f"expected a number > 0, got {self.depth_sigma_min!r}", field="depth_sigma_min")
        if self.on_invalid not in ("none", "raise"):
            raise InputError(f"expected 'none' or 'raise', got {self.on_invalid!r}", field="on_invalid")


def resolve_checkpoint(path_or_name: str | Path) -> Path:
    """A checkpoint path, or the packaged file of a shipped name (``"demo"``)."""
    return checkpoint_path(path_or_name, _PACKAGED)


def mask_probability(raw: torch.Tensor) -> torch.Tensor:
    """GDRNPP's test-time mask probability: the raw L1-trained map min-max normalised per RoI, (B, R, R)."""
    lo = raw.flatten(1).amin(1)[:, None, None]
    hi = raw.flatten(1).amax(1)[:, None, None]
    return (raw - lo) / (hi - lo).clamp_min(1e-6)


class Estimator:
    """The per-view EPRO-GDR estimator. Build it with :meth:`from_checkpoint`."""

    def __init__(
        self,
        model: EProGDR,
        obj_ids: Sequence[int],
        n_train_points: int,
        pad: float,
        options: EstimatorOptions,
        device: torch.device,
        models: Mapping[int, ObjectModel] | None = None,
    ):
        self.model = model.eval().to(device)
        self.obj_ids = tuple(int(o) for o in obj_ids)
        self.class_index = {o: i for i, o in enumerate(self.obj_ids)}
        self.n_train_points = int(n_train_points)
        self.pad = float(pad)
        self.options = options
        self.device = device
        self.models = dict(models) if models is not None else None

    @classmethod
    def from_checkpoint(
        cls,
        path_or_name: str | Path,
        *,
        device: str | torch.device | None = None,
        options: EstimatorOptions | None = None,
        models: Mapping[int, ObjectModel] | None = None,
    ) -> Estimator:
        """Load a training checkpoint (``best.pt``/``last.pt``) or an exported one, or ``"demo"``.

        device: default CUDA when available, else CPU. models: the object models, needed for depth
        refinement (the demo checkpoint defaults to the built-in demo objects).
        """
        path = resolve_checkpoint(path_or_name)
        ckpt = load_checkpoint(path)
        try:
            config = config_from_mapping(ckpt["config"])
            obj_ids = [int(o) for o in ckpt["obj_ids"]]
            state = ckpt["model"]
            n_train = int(ckpt["n_train_points"])
        except (KeyError, TypeError) as e:
            raise InputError(f"checkpoint lacks the estimator's fields ({e})", path=path) from None
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        n = len(obj_ids)
        model = EProGDR(config.network, np.zeros((n, 3)), np.ones((n, 3)), load_pretrained=False)
        load_weights(model, state, path)
        if models is None and path_or_name == DEMO:
            from eprogdr.synth.objects import demo_object

            models = {o: demo_object(o) for o in obj_ids}
        return cls(
            model,
            obj_ids,
            n_train,
            config.data.pad,
            options or EstimatorOptions(),
            torch.device(device),
            models,
        )

    # ------------------------------------------------------------------------------------------ checks

    def check_models(self, models: Mapping[int, ObjectModel], where: str | Path | None = None) -> None:
        """Refuse models other than those the checkpoint was trained for (ids and box sizes)."""
        ids = sorted(models)
        if ids != sorted(self.obj_ids):
            raise InputError(
                f"the checkpoint was trained for objects {sorted(self.obj_ids)}, the models are {ids}",
                path=where,
            )
        size = self.model.bbox_size.cpu().numpy()
        for o in ids:
            got = np.asarray(models[o].bbox_size)
            if not np.allclose(got, size[self.class_index[o]], rtol=0.02, atol=1e-4):
                raise InputError(
                    f"object {o}: model box {np.round(got, 4).tolist()} m, the checkpoint's "
                    f"{np.round(size[self.class_index[o]].astype(float), 4).tolist()} m "
                    "(another mesh, or other units)",
                    path=where,
                )

    def _check_image(self, image: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(
                f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}", field="image"
            )
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError("expected finite (3, 3) intrinsics with fx, fy > 0", field="K")
        H, W = image.shape[:2]
        # A real principal point lies near the image centre; one outside the middle half means K was
        # calibrated for another resolution (a resized or cropped image), which would put every pose off.
        if not (0.25 * W < K[0, 2] < 0.75 * W and 0.25 * H < K[1, 2] < 0.75 * H):
            raise InputError(
                f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the middle of the {W}x{H} "
                "image: the intrinsics are for another image size",
                field="K",
            )
        return image, K

    # --------------------------------------------------------------------------------------- inference

    @torch.no_grad()
    def forward(self, image: np.ndarray, K: np.ndarray, detections: Sequence[Detection]):
        """Network outputs and crops for the detections of one image (validated)."""
        H, W = image.shape[:2]
        crops, items = [], []
        for i, d in enumerate(detections):
            if d.obj_id not in self.class_index:
                raise InputError(
                    f"detection {i}: obj_id {d.obj_id} is not one the checkpoint was trained for "
                    f"({list(self.obj_ids)})",
                    field="detections",
                )
            check_box_in_image(np.asarray(d.bbox), (W, H), field=f"detections[{i}].bbox")
            crop = inference_crop(np.asarray(d.bbox), (W, H), self.pad)
            crops.append(crop)
            items.append(
                crop_inputs(image, K, crop, self.model.config.input_res, self.model.config.output_res)
            )
        batch = {k: torch.as_tensor(np.stack([it[k] for it in items])).to(self.device) for k in items[0]}
        batch["roi_img"] = batch["roi_img"].permute(0, 3, 1, 2).float() / 255.0
        batch["class_index"] = torch.tensor(
            [self.class_index[d.obj_id] for d in detections], device=self.device
        )
        keys = ("roi_img", "class_index", "coord2d", "x2d", "center", "box_wh", "zoom", "scale", "K")
        out = self.model(**{k: batch[k] for k in keys})
        return out, batch, crops

    def predict(
        self,
        image: np.ndarray,
        K: np.ndarray,
        detections: Sequence[Detection],
        depth: np.ndarray | None = None,
    ) -> list[PoseDistribution | None]:
        """One :class:`PoseDistribution` of ``T_cam_obj`` per detection, in order ([] for none).

        ``None`` where a detection's correspondences give no valid pose (``options.on_invalid``).

        image (H, W, 3) uint8 RGB; K (3, 3); detections: boxes ``(x, y, w, h)`` px with obj_id and score;
        depth (H, W) metres (0 = no reading), optional.
        """
        image, K = self._check_image(image, K)
        detections = list(detections)
        if not detections:
            return []
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != image.shape[:2]:
                raise InputError(
                    f"expected the image's size {image.shape[:2]}, got {depth.shape}", field="depth"
                )
            if self.models is None:
                raise InputError(
                    "depth refinement renders the objects: build the estimator with models=", field="models"
                )
        out_all: list[PoseDistribution | None] = []
        step = self.options.max_batch
        for start in range(0, len(detections), step):
            out_all += self._predict_chunk(image, K, detections[start : start + step], depth, start)
        return out_all

    def _predict_chunk(self, image, K, detections, depth, offset: int) -> list[PoseDistribution | None]:
        o = self.options
        out, batch, crops = self.forward(image, K, detections)
        mask = mask_probability(out.head.mask_visib).flatten(1)  # (B, N)
        w_init = out.w2d * (mask >= o.mask_threshold)[..., None]
        b = len(detections)
        T_net = torch.eye(4, device=self.device).repeat(b, 1, 1)
        T_net[:, :3, :3], T_net[:, :3, 3] = out.R, out.t
        # Filtered correspondences only choose the start; a RoI whose mask keeps too few points falls back
        # to the Patch-PnP pose there (EPnP on all points still competes inside pose_distribution).
        net_cands = T_net[None] if o.use_patch_pnp else None
        init = solve_pnp(out.x3d, out.x2d, w_init, batch["K"], candidates=net_cands).T_cam_obj
        cands = init[None] if net_cands is None else torch.cat([init[None], net_cands])
        gen = torch.Generator(device=self.device).manual_seed(o.seed)
        depth_range = self.depth_range(detections, batch["K"])
        prior = None
        if depth is not None:
            prior = self._depth_prior(out, batch, cands, depth, K, crops, mask, detections)
        dists = pose_distribution(
            out.x3d,
            out.x2d,
            out.w2d,
            batch["K"],
            o.num_samples,
            obj_ids=[d.obj_id for d in detections],
            scores=[min(max(d.score, 0.0), 1.0) for d in detections],
            bboxes=np.array([d.bbox for d in detections]),
            n_train_points=self.n_train_points,
            generator=gen,
            options=DistributionOptions(on_invalid="none"),
            candidates=cands,
            depth_prior=prior,
            depth_range=depth_range,
        )
        result: list[PoseDistribution | None] = []
        for i, dist in enumerate(dists):
            if dist is None and o.on_invalid == "raise":
                raise InputError(
                    f"detection {offset + i}: no valid pose from its correspondences", field="detections"
                )
            result.append(dist)
        return result

    def depth_range(self, detections: Sequence[Detection], K: torch.Tensor) -> DepthRange:
        """The proper depth prior of each detection (``eprogdr.pnp.distribution``): the depths at which its
        object (the extents the network was trained with) can project onto its box; K (B, 3, 3)."""
        cls = torch.tensor([self.class_index[d.obj_id] for d in detections])
        box_wh = torch.tensor([[d.bbox[2], d.bbox[3]] for d in detections], dtype=torch.float64)
        extents = self.model.bbox_size.double().cpu()[cls]
        return box_depth_range(box_wh, K.double().cpu(), extents)

    def _depth_prior(self, out: NetworkOutput, batch, cands, depth, K, crops, mask, detections) -> DepthPrior:
        """Each RoI's depth, measured at its image-only mode (the one ``pose_distribution`` starts from)
        by GDRNPP's refinement against the depth image; σ = inf where it measured nothing."""
        o, R = self.options, self.model.config.output_res
        sol = posterior_mode(
            out.x3d, out.x2d, out.w2d, batch["K"], n_train_points=self.n_train_points, candidates=cands
        )
        modes = sol.T_cam_obj.double().cpu().numpy()
        z, sigma = modes[:, 2, 3].copy(), np.full(len(detections), np.inf)
        for i, det in enumerate(detections):
            if not bool(sol.valid[i]):
                continue
            ref = depth_refine_translation(
                modes[i],
                self.models[det.obj_id].mesh,
                depth,
                K,
                crops[i],
                out.x3d[i].T.reshape(3, R, R).cpu().numpy(),
                mask[i].reshape(R, R).cpu().numpy(),
                res=R,
                iterations=o.depth_refine_iterations,
                threshold=o.depth_refine_threshold,
                sigma_min=o.depth_sigma_min,
            )
            z[i] += ref.dt[2]
            sigma[i] = ref.sigma
        return DepthPrior(torch.from_numpy(z), torch.from_numpy(sigma))

    # ------------------------------------------------------------------------------ DistributionSource

    def distributions_for_image(
        self, record: ImageRecord, detections: Sequence[Detection] | None
    ) -> list[DetectionDistribution]:
        """The ``DistributionSource`` interface: the distributions of one BOP image's detections."""
        if detections is None:
            raise InputError(
                "the estimator needs detections (a detector's or ground-truth boxes)", field="detections"
            )
        depth = load_depth(record) if record.depth_path is not None and self.models is not None else None
        dists = self.predict(load_rgb(record), record.camera.K, detections, depth)
        return [DetectionDistribution(record.scene_id, record.im_id, d) for d in dists if d is not None]


def export_checkpoint(src: str | Path, dst: str | Path, *, half: bool = True) -> None:
    """A weights-only inference checkpoint of a training checkpoint (no optimizer; float16 by default)."""
    ckpt = load_checkpoint(src)
    keep = (
        "config",
        "phase",
        "obj_ids",
        "n_train_points",
        "step",
        "best",
        "train_images_per_s",
        "train_seconds",
    )
    save_inference_copy(ckpt, dst, keep, half=half)


__all__ = ["DEMO", "Estimator", "EstimatorOptions", "export_checkpoint", "resolve_checkpoint"]
