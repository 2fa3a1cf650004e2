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

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from eprogdr.bop.detections import Detection
from eprogdr.bop.images import check_depth_metres, median_depth, unit_of
from eprogdr.bop.records import ImageRecord, ObjectModel
from eprogdr.checkpoints import DEMO, ESTIMATOR, resolve
from eprogdr.checkpoints.contents import read_estimator_checkpoint
from eprogdr.checkpoints.io import export_checkpoint as _export_checkpoint
from eprogdr.checkpoints.io import load_weights
from eprogdr.data.crop import check_box_in_image, inference_crop
from eprogdr.data.roi_dataset import crop_inputs
from eprogdr.devices import resolve_device
from eprogdr.distribution import DetectionDistribution, PoseDistribution
from eprogdr.errors import InputError
from eprogdr.estimator.depth_refine import depth_refine_translation
from eprogdr.estimator.temperature import (
    Calibration,
    check_coordinate_scale,
    check_depth_sigma_scale,
    check_temperature,
)
from eprogdr.geometry import check_intrinsics
from eprogdr.net.model import EProGDR, NetworkOutput
from eprogdr.pnp.config import PnPConfig, solver_options
from eprogdr.pnp.distribution import (
    DepthPrior,
    DepthRange,
    DistributionOptions,
    box_depth_range,
    pose_distribution,
    posterior_mode,
)
from eprogdr.pnp.solve import solve_pnp

DEPTH_UNIT_FACTOR = 5.0
"""A depth whose median reading inside the boxes is more than this many times the farthest the objects
can be for their boxes (``box_depth_range``) is in another unit: in metres it is about 0.4 (the bound is
loose), in millimetres about 400; a background 5 times beyond that bound is 12 times the objects' depth."""


@dataclass(frozen=True)
class EstimatorOptions:
    """Inference settings.

    num_samples: AMIS samples per detection. mask_threshold: visible-mask probability of the points used
    for the initial pose. use_patch_pnp: offer the Patch-PnP pose as an initial candidate.
    depth_refine_iterations / depth_refine_threshold: GDRNPP's depth refinement (with a depth image).
    depth_sigma_min: metres, the least standard deviation of a refined depth (sensor noise and the
    depth of the surface the mesh and the sensor disagree on).
    depth_sigma_scale: the factor on that standard deviation (after the floor); None (the default) takes
    the checkpoint's (``eprogdr calibrate --depth-sigma-scales`` fits it; 1 where it has none).
    max_batch: RoIs per network forward. seed: AMIS generator seed (results are reproducible).
    temperature: the distribution is ∝ exp(−cost / temperature) (temperature scaling, Guo et al., ICML
    2017); None (the default) takes the checkpoint's, fitted on validation scenes for RGB-only and for
    RGB-D inference (``eprogdr calibrate``; ``eprogdr.estimator.temperature``; 1 where it has none, the
    distribution EPro-PnP's KL loss trained); a number overrides both. Below 1 sharpens it, above 1
    broadens it. Without depth the mode is unchanged and the Laplace covariance scales by it (up to the
    solver's damping εI, negligible against a trained network's weights); with depth the image term is
    weighed against the depth term by it. ``bench/estimator.py --temperature`` measures what it does to
    the mode's confidence (ECE) and to the ellipsoids (``docs/model_card_estimator.md``).
    coordinate_scale: the factor on the predicted object coordinates about their box's centre, which
    undoes the regression's shrinkage (``eprogdr.estimator.temperature``); None (the default) takes the
    checkpoint's (``eprogdr calibrate`` fits it; 1 where it has none).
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
    temperature: float | None = None
    depth_sigma_scale: float | None = None
    coordinate_scale: float | None = None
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
        if self.temperature is not None:
            check_temperature(self.temperature, "temperature")
        if self.depth_sigma_scale is not None:
            check_depth_sigma_scale(self.depth_sigma_scale, "depth_sigma_scale")
        if self.coordinate_scale is not None:
            check_coordinate_scale(self.coordinate_scale, "coordinate_scale")
        if self.on_invalid not in ("none", "raise"):
            raise InputError(f"expected 'none' or 'raise', got {self.on_invalid!r}", field="on_invalid")


def resolve_checkpoint(path_or_name: str | Path) -> Path:
    """A checkpoint path, or the packaged file of a shipped name (``"demo"``; ``eprogdr.checkpoints``)."""
    return resolve(ESTIMATOR, path_or_name)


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
        pnp: PnPConfig = PnPConfig(),
        calibration: Calibration = Calibration(),
    ):
        """pnp: the EPro-PnP cost the network was trained under (the checkpoint's; ``PnPConfig``).
        calibration: the checkpoint's temperatures, depth σ scale and coordinate scale (the options' None
        takes them)."""
        device = resolve_device(device)
        self.model = model.eval().to(device)
        self.obj_ids = tuple(int(o) for o in obj_ids)
        self.class_index = {o: i for i, o in enumerate(self.obj_ids)}
        self.n_train_points = int(n_train_points)
        self.pad = float(pad)
        self.options = options
        self.device = device
        self.models = dict(models) if models is not None else None
        self.pnp = pnp
        self.solver = solver_options(pnp)
        self.calibration = calibration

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

        device: default CUDA when available, else CPU; one this machine lacks (``"cuda"`` without a GPU,
        ``"meta"``, a bogus name) is refused before the checkpoint is read (``eprogdr.devices``).
        models: the object models, needed for depth refinement (the demo checkpoint defaults to the
        built-in demo objects).
        """
        device = resolve_device(device)
        path = resolve_checkpoint(path_or_name)
        ck = read_estimator_checkpoint(path)  # every field checked, a detector checkpoint named
        obj_ids = list(ck.obj_ids)
        n = len(obj_ids)
        # the weights come from the checkpoint: no pretrained weights are fetched or read
        model = EProGDR(ck.network, np.zeros((n, 3)), np.ones((n, 3)), load_pretrained=False)
        load_weights(model, ck.state, path)
        if models is None and path_or_name == DEMO:
            from eprogdr.synth.objects import demo_object

            models = {o: demo_object(o) for o in obj_ids}
        return cls(
            model,
            obj_ids,
            ck.n_train_points,
            ck.pad,
            options or EstimatorOptions(),
            device,
            models,
            ck.pnp,
            ck.calibration,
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

    def _check_image(
        self, image: np.ndarray, K: np.ndarray, image_path: str | Path | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(
                f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}",
                path=image_path,
                field="image",
            )
        H, W = image.shape[:2]
        # The one intrinsics rule (eprogdr.geometry), which the image-set loader applies up front too:
        # focal lengths, skew, and the principal point in the middle half of the image.
        K = check_intrinsics(K, (W, H), path=image_path, field="K")
        return image, K

    def check_detections(
        self, detections: Sequence[Detection], image_wh: tuple[int, int], image_path: str | Path | None = None
    ) -> None:
        """Refuse detections of objects the checkpoint does not know, or boxes off the image (naming the
        image's file ``image_path`` when given)."""
        for i, d in enumerate(detections):
            if d.obj_id not in self.class_index:
                raise InputError(
                    f"detection {i}: obj_id {d.obj_id} is not one the checkpoint was trained for "
                    f"({list(self.obj_ids)})",
                    path=image_path,
                    field="detections",
                )
            try:
                check_box_in_image(np.asarray(d.bbox), image_wh, field=f"detections[{i}].bbox")
            except InputError as e:
                if image_path is None:
                    raise
                raise InputError(e.detail, path=image_path, field=e.field) from None

    def check_depth(
        self,
        depth: np.ndarray,
        image_wh: tuple[int, int],
        K: np.ndarray,
        detections: Sequence[Detection],
        image_path: str | Path | None = None,
    ) -> np.ndarray:
        """The depth (H, W) as float32 metres, or InputError: of the image's size, finite, >= 0, a
        plausible median (``eprogdr.bop.images.check_depth_metres``), and within reach of the boxes: the
        median reading inside the boxes at most ``DEPTH_UNIT_FACTOR`` times the farthest an object of
        its size can be for its box and K (:meth:`depth_range`). A depth in millimetres fails it."""
        depth = np.asarray(depth, dtype=np.float32)
        W, H = image_wh
        if depth.shape != (H, W):
            raise InputError(
                f"expected the image's size {(H, W)}, got {depth.shape}", path=image_path, field="depth"
            )
        check_depth_metres(depth, path=image_path, field="depth")
        if not detections:
            return depth
        Kb = torch.as_tensor(K, dtype=torch.float64)[None].expand(len(detections), 3, 3)
        rng = self.depth_range(detections, Kb)
        ratio, factor = [], []
        for d, z_min, z_max in zip(detections, rng.z_min.tolist(), rng.z_max.tolist(), strict=True):
            x, y, w, h = d.bbox
            x0, y0 = max(int(np.floor(x)), 0), max(int(np.floor(y)), 0)
            x1, y1 = min(int(np.ceil(x + w)), W), min(int(np.ceil(y + h)), H)
            m = median_depth(depth[y0:y1, x0:x1])
            if m is not None:
                ratio.append(m / z_max)
                factor.append(m / float(np.sqrt(z_min * z_max)))
        if ratio and float(np.median(ratio)) > DEPTH_UNIT_FACTOR:
            r = float(np.median(ratio))
            raise InputError(
                f"depth looks like {unit_of(float(np.median(factor)))}: the median reading in the boxes is "
                f"{r:.0f} times the farthest objects of their size can be for their boxes; depth must be "
                "metres",
                path=image_path,
                field="depth",
            )
        return depth

    # --------------------------------------------------------------------------------------- inference

    def temperature(self, with_depth: bool) -> float:
        """The temperature of RGB-only (or, ``with_depth``, RGB-D) inference: ``options.temperature``,
        else the checkpoint's (``calibration``)."""
        if self.options.temperature is not None:
            return float(self.options.temperature)
        return self.calibration.temperature(with_depth)

    def depth_sigma_scale(self) -> float:
        """The factor on the depth measurement's σ: ``options.depth_sigma_scale``, else the checkpoint's."""
        if self.options.depth_sigma_scale is not None:
            return float(self.options.depth_sigma_scale)
        return self.calibration.depth_sigma_scale

    def coordinate_scale(self) -> float:
        """The factor on the predicted object coordinates: ``options.coordinate_scale``, else the
        checkpoint's."""
        if self.options.coordinate_scale is not None:
            return float(self.options.coordinate_scale)
        return self.calibration.coordinate_scale

    @torch.no_grad()
    def forward(
        self, image: np.ndarray, K: np.ndarray, detections: Sequence[Detection], *, with_depth: bool = False
    ):
        """Network outputs and crops for the detections of one image (validated); ``w2d`` carries the
        temperature of RGB-only inference (``with_depth``: of RGB-D; :meth:`temperature`), so every
        density computed from it agrees, and ``x3d`` the :meth:`coordinate_scale`."""
        H, W = image.shape[:2]
        self.check_detections(detections, (W, H))
        crops, items = [], []
        for d in detections:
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
        temperature = self.temperature(with_depth)
        if temperature != 1.0:
            # The cost is quadratic in w2d and EPro-PnP's Huber threshold is proportional to it, so
            # w2d / √T divides the whole cost by T: exactly exp(−cost / T), the mode unchanged.
            out = replace(out, w2d=out.w2d / math.sqrt(temperature))
        scale = self.coordinate_scale()
        if scale != 1.0:
            m = self.model
            centre = (m.bbox_min + 0.5 * m.bbox_size)[batch["class_index"]][:, None]  # (B, 1, 3)
            out = replace(out, x3d=centre + (out.x3d - centre) * scale)
        return out, batch, crops

    def predict(
        self,
        image: np.ndarray,
        K: np.ndarray,
        detections: Sequence[Detection],
        depth: np.ndarray | None = None,
        *,
        image_path: str | Path | None = None,
        on_batch: Callable[[int, int], None] | None = None,
    ) -> list[PoseDistribution | None]:
        """One :class:`PoseDistribution` of ``T_cam_obj`` per detection, in order ([] for none).

        ``None`` where a detection's correspondences give no valid pose (``options.on_invalid``).

        image (H, W, 3) uint8 RGB; K (3, 3) (``eprogdr.geometry.check_intrinsics``); detections: boxes
        ``(x, y, w, h)`` px with obj_id and score; depth (H, W) metres (0 = no reading), optional, checked
        by :meth:`check_depth` (a depth in millimetres is refused). Everything is checked before the
        first forward. image_path: the image's file, named in those errors. on_batch(done, total): called
        after each batch of ``options.max_batch`` detections (the progress of an image with many boxes).
        """
        image, K = self._check_image(image, K, image_path)
        detections = list(detections)
        if not detections:
            return []
        H, W = image.shape[:2]
        self.check_detections(detections, (W, H), image_path)
        if depth is not None:
            if self.models is None:
                raise InputError(
                    "depth refinement renders the objects: build the estimator with models=", field="models"
                )
            depth = self.check_depth(depth, (W, H), K, detections, image_path)
        out_all: list[PoseDistribution | None] = []
        step = self.options.max_batch
        for start in range(0, len(detections), step):
            out_all += self._predict_chunk(image, K, detections[start : start + step], depth, start)
            if on_batch is not None:
                on_batch(len(out_all), len(detections))
        return out_all

    def _predict_chunk(self, image, K, detections, depth, offset: int) -> list[PoseDistribution | None]:
        o = self.options
        out, batch, crops = self.forward(image, K, detections, with_depth=depth is not None)
        mask = mask_probability(out.head.mask_visib).flatten(1)  # (B, N)
        w_init = out.w2d * (mask >= o.mask_threshold)[..., None]
        b = len(detections)
        T_net = torch.eye(4, device=self.device).repeat(b, 1, 1)
        T_net[:, :3, :3], T_net[:, :3, 3] = out.R, out.t
        # Filtered correspondences only choose the start; a RoI whose mask keeps too few points falls back
        # to the Patch-PnP pose there (EPnP on all points still competes inside pose_distribution).
        net_cands = T_net[None] if o.use_patch_pnp else None
        init = solve_pnp(
            out.x3d, out.x2d, w_init, batch["K"], options=self.solver, candidates=net_cands
        ).T_cam_obj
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
            options=DistributionOptions(solver=self.solver, on_invalid="none"),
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
        by GDRNPP's refinement against the depth image, σ times :meth:`depth_sigma_scale`; σ = inf where
        it measured nothing."""
        o, R = self.options, self.model.config.output_res
        sol = posterior_mode(
            out.x3d,
            out.x2d,
            out.w2d,
            batch["K"],
            n_train_points=self.n_train_points,
            candidates=cands,
            options=DistributionOptions(solver=self.solver),
        )
        modes = sol.T_cam_obj.double().cpu().numpy()
        z, sigma = modes[:, 2, 3].copy(), np.full(len(detections), np.inf)
        scale = self.depth_sigma_scale()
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
            sigma[i] = ref.sigma * scale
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
        from eprogdr.estimator.dataset_predict import estimate_image

        return estimate_image(self, record, detections, use_depth=self.models is not None).distributions


def export_checkpoint(src: str | Path, dst: str | Path, *, half: bool = True) -> None:
    """A weights-only inference checkpoint of an estimator training checkpoint (no optimizer; float16 by
    default), keeping its kind; a detector checkpoint is refused (``eprogdr.checkpoints.io`` exports
    either kind)."""
    _export_checkpoint(src, dst, half=half, kind=ESTIMATOR)


__all__ = ["DEMO", "Estimator", "EstimatorOptions", "export_checkpoint", "resolve_checkpoint"]
