"""A seeded simulator of single-view pose distributions from a BOP dataset's ground truth.

It stands in for the network (and for a user's own estimator): for every visible ground-truth
instance of every image it writes one :class:`~eprogdr.distribution.PoseDistribution` whose
error model is set by :class:`SimulatorConfig`:

- pixel noise σ_px gives a Laplace-like covariance: the Gauss-Newton information of the
  projections of the object's 8 bounding-box corners, plus a depth term (σ_z along the ray);
- the mode is the ground truth perturbed by a draw from that covariance;
- wrong modes: a second mode at the object's most confusable *non-symmetric* transform (found
  from the mesh: the mug with its handle on the other side, a plate upside down), sometimes
  weighted highest;
- spreads along continuous symmetries (the bottle): the mixture is replicated about the axis;
- outlier detections (wrong label at a real instance, or a random pose), missed detections.

The density is an explicit mixture of Gaussians on SE(3) (tangent ξ at each component mean,
GTSAM convention). Samples are drawn from a broadened copy of it (the proposal) and carry
importance weights p/q, as AMIS does; ``log_density`` is log p w.r.t. Haar (total mass π², the
measure of unit quaternions folded onto SO(3), as ``eprogdr.pnp.distribution``; ``docs/conventions.md``) x
Lebesgue.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import logsumexp

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ImageRecord, ObjectModel
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.config_io import build_config, read_mapping
from eprogdr.distribution import DetectionDistribution, PoseDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import (
    adjoint,
    bbox_corners,
    invert_pose,
    make_pose,
    projection_information,
    se3_exp,
    se3_log,
    so3_exp,
)

_LOG_2 = math.log(2.0)


@dataclass(frozen=True)
class SimulatorConfig:
    """The error model of the simulator (all probabilities per detection; metres, pixels).

    num_samples: K samples per distribution. sigma_px: pixel noise behind the covariance.
    depth_sigma_rel: extra depth noise, std as a fraction of the distance. perturb_mode: draw the
    mode from the covariance (False: the mode is the ground truth). proposal_scale: the samples'
    proposal is the mixture with covariances scaled by this squared; 0 puts every sample on a
    component mean (noise-free). wrong_mode_prob: a detection gets a second mode at the object's
    most confusable non-symmetric transform; wrong_mode_highest_prob (<= wrong_mode_prob): the
    second mode is weighted highest. major_weight_range: weight of the heavier mode.
    spread_continuous / spread_discrete: replicate the density over the symmetries (continuous axes
    with ``n_spread`` steps). outlier_prob: expected outlier detections per true detection;
    outlier_wrong_label_fraction: of those, the share with a wrong label at a real instance (the
    rest are random poses). miss_prob: a true detection is dropped. min_visib_fract: instances
    less visible are not detected. score ranges: uniform detection scores.
    """

    num_samples: int = 128
    sigma_px: float = 1.5
    depth_sigma_rel: float = 0.01
    perturb_mode: bool = True
    proposal_scale: float = 1.3
    wrong_mode_prob: float = 0.0
    wrong_mode_highest_prob: float = 0.0
    major_weight_range: tuple[float, float] = (0.55, 0.8)
    spread_continuous: bool = True
    spread_discrete: bool = False
    n_spread: int = 32
    outlier_prob: float = 0.0
    outlier_wrong_label_fraction: float = 0.5
    miss_prob: float = 0.0
    min_visib_fract: float = 0.1
    score_range: tuple[float, float] = (0.6, 1.0)
    outlier_score_range: tuple[float, float] = (0.3, 0.9)

    def __post_init__(self) -> None:
        def bad(name: str, want: str) -> InputError:
            return InputError(f"expected {want}, got {getattr(self, name)!r}", field=f"simulator.{name}")

        if (
            isinstance(self.num_samples, bool)
            or int(self.num_samples) != self.num_samples
            or self.num_samples < 1
        ):
            raise bad("num_samples", "a positive integer")
        if isinstance(self.n_spread, bool) or int(self.n_spread) != self.n_spread or self.n_spread < 1:
            raise bad("n_spread", "a positive integer")
        for name in ("sigma_px",):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise bad(name, "a positive number")
        for name in ("depth_sigma_rel", "proposal_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise bad(name, "a non-negative number")
        for name in (
            "wrong_mode_prob",
            "wrong_mode_highest_prob",
            "outlier_wrong_label_fraction",
            "miss_prob",
            "min_visib_fract",
        ):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise bad(name, "a probability in [0, 1]")
        if not (math.isfinite(self.outlier_prob) and self.outlier_prob >= 0):
            raise bad("outlier_prob", "a non-negative rate")
        if self.wrong_mode_highest_prob > self.wrong_mode_prob + 1e-12:
            raise bad("wrong_mode_highest_prob", f"at most wrong_mode_prob = {self.wrong_mode_prob}")
        for name, lo_ok in (("major_weight_range", 0.5), ("score_range", 0.0), ("outlier_score_range", 0.0)):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not (lo_ok <= v[0] <= v[1] <= 1.0):
                raise bad(name, f"a range [lo, hi] with {lo_ok} <= lo <= hi <= 1")
            object.__setattr__(self, name, v)

    @staticmethod
    def preset(name: str) -> SimulatorConfig:
        """A named error model: 'exact', 'realistic' or 'ambiguous' (see ``PRESETS``)."""
        if name not in PRESETS:
            raise InputError(
                f"unknown simulator preset {name!r}; expected one of {sorted(PRESETS)}", field="preset"
            )
        return PRESETS[name]

    @staticmethod
    def from_mapping(data: Mapping[str, Any], path: Path | None = None) -> SimulatorConfig:
        """Build from a mapping; an optional ``preset`` key gives the base that other keys override."""
        data = dict(data)
        base = SimulatorConfig.preset(str(data.pop("preset"))) if "preset" in data else SimulatorConfig()
        names = {f.name for f in dataclasses.fields(SimulatorConfig)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(
                f"unknown simulator options {unknown}; expected some of {sorted(names)}", path=path
            )
        # the one config loader (eprogdr.config_io): types checked per field, errors naming it
        return build_config(SimulatorConfig, data, path, base=base)

    @staticmethod
    def from_file(path: str | Path) -> SimulatorConfig:
        """Load a YAML or JSON file (a mapping of field names, optionally with ``preset``, and with
        ``base:`` another such file to start from)."""
        path = Path(path)
        return SimulatorConfig.from_mapping(read_mapping(path, "simulator config file"), path=path)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


PRESETS: dict[str, SimulatorConfig] = {
    # Noise-free: every sample is the ground truth (covariance still from the pixel noise).
    "exact": SimulatorConfig(
        perturb_mode=False,
        proposal_scale=0.0,
        depth_sigma_rel=0.0,
        spread_continuous=False,
        score_range=(1.0, 1.0),
        min_visib_fract=0.1,
    ),
    "realistic": SimulatorConfig(
        wrong_mode_prob=0.2, wrong_mode_highest_prob=0.05, outlier_prob=0.03, miss_prob=0.03
    ),
    # The benchmark's model: 30 % of detections weight a wrong mode highest, 10 % outliers.
    "ambiguous": SimulatorConfig(
        wrong_mode_prob=0.5, wrong_mode_highest_prob=0.3, outlier_prob=0.1, miss_prob=0.0
    ),
}


# ----------------------------------------------------------------------------- geometry helpers


def laplace_covariance(
    T_cam_obj: np.ndarray, K: np.ndarray, corners: np.ndarray, sigma_px: float, depth_sigma: float = 0.0
) -> np.ndarray:
    """(6, 6) covariance of ξ (``T_cam_obj · Exp(ξ)``) from pixel noise on the projected corners.

    Information = Σ_i J_iᵀ J_i / σ_px², J_i = ∂π(K T Exp(ξ) p_i)/∂ξ; plus depth noise σ_z along the
    ray to the object centre (added as covariance).
    """
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    info = projection_information(T_cam_obj, K, corners, sigma_px)
    cov = np.linalg.inv(info + 1e-9 * np.eye(6) * np.trace(info))
    if depth_sigma > 0:
        ray = t / np.linalg.norm(t)
        u = np.concatenate([np.zeros(3), R.T @ ray])
        cov = cov + depth_sigma**2 * np.outer(u, u)
    return 0.5 * (cov + cov.T)


def _log_haar_jacobian(xi: np.ndarray) -> np.ndarray:
    """log of d(Haar_π² x Lebesgue)/d⁶ξ at T = μ Exp(ξ): (1-cosθ)/(4θ²) · 2(1-cosθ)/θ²; xi: (..., 6)."""
    th2 = np.sum(xi[..., :3] ** 2, -1)
    th = np.sqrt(th2)
    small = th2 < 1e-8
    # (1 - cos θ)/θ² -> 1/2 - θ²/24 near 0
    f = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    return np.log(f / 4.0) + np.log(2.0 * f)


def mixture_log_density(
    T: np.ndarray, means: np.ndarray, covs: np.ndarray, log_pis: np.ndarray
) -> np.ndarray:
    """log density of a mixture of tangent-space Gaussians on SE(3) at T, w.r.t. Haar(π²) x Lebesgue.

    T: (N, 4, 4); means: (M, 4, 4); covs: (M, 6, 6); log_pis: (M,) normalised. Returns (N,).
    """
    xi = se3_log(np.einsum("mij,njk->nmik", invert_pose(means), T))  # (N, M, 6)
    L = np.linalg.cholesky(covs)  # (M, 6, 6)
    z = np.linalg.solve(L[None], xi[..., None])[..., 0]  # (N, M, 6)
    log_det = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), -1)  # (M,)
    log_n = -0.5 * np.sum(z * z, -1) - 0.5 * log_det - 3.0 * math.log(2 * math.pi)
    return logsumexp(log_pis + log_n - _log_haar_jacobian(xi), axis=1)


def confusable_transform(model: ObjectModel, symmetries: np.ndarray, n_points: int = 1500) -> np.ndarray:
    """(4, 4) model-frame transform F, not a symmetry, under which the mesh looks most like itself.

    Candidates: rotations by 90/180/270° about the model's z axis (then, if all of those are
    symmetries, about x and y), each followed by the translation that best re-aligns the surface (a
    few translation-only ICP steps). F is the candidate with the smallest mean nearest-vertex
    distance, among those whose max vertex displacement from every symmetric copy exceeds 5 % of
    the diameter (so it is a genuinely different pose).
    """
    verts = model.vertices
    if len(verts) > n_points:
        verts = verts[np.linspace(0, len(verts) - 1, n_points).astype(int)]
    tree = cKDTree(verts)
    sym_pts = np.einsum("sij,nj->sni", symmetries[:, :3, :3], verts) + symmetries[:, None, :3, 3]
    # BOP models stand with z up: a turn about the vertical axis (the mug's handle on the other side)
    # is the ambiguity a view really has; flips are used only when every such turn is a symmetry.
    for axes in ((np.array([0.0, 0.0, 1.0]),), (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))):
        best, best_cost = None, np.inf
        for axis in axes:
            for k in (1, 2, 3):
                R = so3_exp(axis * (k * math.pi / 2))
                t = np.zeros(3)
                for _ in range(5):
                    moved = verts @ R.T + t
                    _, idx = tree.query(moved)
                    t = t + np.mean(verts[idx] - moved, 0)
                moved = verts @ R.T + t
                if np.min(np.max(np.linalg.norm(sym_pts - moved[None], axis=-1), -1)) < 0.05 * model.diameter:
                    continue  # equivalent to a symmetry: not a wrong mode
                cost = float(np.mean(tree.query(moved)[0]))
                if cost < best_cost:
                    best, best_cost = make_pose(R, t), cost
        if best is not None:
            return best
    # Every candidate is a symmetry (a sphere): a quarter turn is as wrong as anything.
    return make_pose(so3_exp(np.array([math.pi / 2, 0.0, 0.0])), np.zeros(3))


@dataclass(frozen=True, eq=False)
class _ModelInfo:
    model: ObjectModel
    corners: np.ndarray  # (8, 3)
    symmetries: np.ndarray  # (S, 4, 4) for spreading
    confusable: np.ndarray  # (4, 4)


def _model_info(model: ObjectModel, config: SimulatorConfig) -> _ModelInfo:
    corners = bbox_corners(model.bbox_min, model.bbox_size)
    all_sym = symmetry_transforms(model, n_continuous=config.n_spread)
    spread = np.eye(4)[None]
    if (config.spread_continuous and model.symmetries_continuous) or (
        config.spread_discrete and len(model.symmetries_discrete)
    ):
        if config.spread_discrete or not len(model.symmetries_discrete):
            spread = all_sym
        else:  # continuous only: the continuous copies of the identity (discrete-major order)
            spread = all_sym[: len(all_sym) // (1 + len(model.symmetries_discrete))]
    return _ModelInfo(model, corners, spread, confusable_transform(model, all_sym))


# ----------------------------------------------------------------------------- one distribution


def _bbox(T_cam_obj: np.ndarray, K: np.ndarray, corners: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    pc = corners @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uv = pc[:, :2] / np.maximum(pc[:, 2:3], 1e-6) @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    w, h = size
    lo = np.clip(uv.min(0), 0, [w - 1, h - 1])
    hi = np.clip(uv.max(0), 0, [w - 1, h - 1])
    return np.array([lo[0], lo[1], max(hi[0] - lo[0], 1.0), max(hi[1] - lo[1], 1.0)])


def _distribution(
    rng: np.random.Generator,
    info: _ModelInfo,
    T_true: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    config: SimulatorConfig,
    score: float,
    second_mode: str,
    perturb: bool,
) -> PoseDistribution:
    """second_mode: 'none' | 'minor' | 'major' (the wrong mode weighted highest)."""
    depth = float(np.linalg.norm(T_true[:3, 3]))
    depth_sigma = config.depth_sigma_rel * depth
    cov_true = laplace_covariance(T_true, K, info.corners, config.sigma_px, depth_sigma)
    mode = T_true
    if perturb:
        mode = T_true @ se3_exp(rng.multivariate_normal(np.zeros(6), cov_true))
    means = [mode]
    weights = [1.0]
    if second_mode != "none":
        major = rng.uniform(*config.major_weight_range)
        means.append(mode @ info.confusable)
        weights = [1.0 - major, major] if second_mode == "major" else [major, 1.0 - major]
    # Replicate every mode over the spread symmetries (equal shares).
    S = info.symmetries
    mean_arr = np.einsum("mij,sjk->msik", np.array(means), S).reshape(-1, 4, 4)
    log_pis = np.log(np.repeat(np.array(weights) / len(S), len(S)))
    # The covariance of a component follows its pose: conjugate by the model-frame offset.
    covs = []
    for m in range(len(means)):
        base = laplace_covariance(means[m], K, info.corners, config.sigma_px, depth_sigma)
        for s in range(len(S)):
            Ad = adjoint(invert_pose(S[s]))
            covs.append(Ad @ base @ Ad.T)
    cov_arr = np.array(covs)
    cov_arr = 0.5 * (cov_arr + np.swapaxes(cov_arr, -1, -2))
    n = config.num_samples
    comp = rng.choice(len(mean_arr), size=n, p=np.exp(log_pis - logsumexp(log_pis)))
    if config.proposal_scale > 0:
        L = np.linalg.cholesky(cov_arr[comp]) * config.proposal_scale
        xi = np.einsum("nij,nj->ni", L, rng.standard_normal((n, 6)))
        samples = np.einsum("nij,njk->nik", mean_arr[comp], se3_exp(xi))
        log_p = mixture_log_density(samples, mean_arr, cov_arr, log_pis)
        log_q = mixture_log_density(samples, mean_arr, cov_arr * config.proposal_scale**2, log_pis)
        log_w = log_p - log_q
    else:
        samples = mean_arr[comp]
        log_p = mixture_log_density(samples, mean_arr, cov_arr, log_pis)
        log_w = np.zeros(n)
    log_w = log_w - logsumexp(log_w)
    top = int(np.argmax(log_pis))
    # PnP-like cost at the mode: half the squared corner reprojection error vs the truth, in σ_px units.
    pc_mode = info.corners @ mean_arr[top][:3, :3].T + mean_arr[top][:3, 3]
    pc_true = info.corners @ T_true[:3, :3].T + T_true[:3, 3]
    uv_m = pc_mode[:, :2] / pc_mode[:, 2:3] * [K[0, 0], K[1, 1]]
    uv_t = pc_true[:, :2] / pc_true[:, 2:3] * [K[0, 0], K[1, 1]]
    cost = 0.5 * float(np.sum((uv_m - uv_t) ** 2)) / config.sigma_px**2
    return PoseDistribution(
        obj_id=info.model.obj_id,
        score=float(np.clip(score, 0.0, 1.0)),
        bbox=_bbox(mean_arr[top], K, info.corners, size),
        mode=mean_arr[top],
        covariance=cov_arr[top],
        samples=samples,
        log_weights=log_w,
        log_density=log_p,
        cost_at_mode=cost,
    )


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _visible(inst, record: ImageRecord, min_visib: float, size: tuple[int, int]) -> bool:
    if inst.info is not None:
        return inst.info.visib_fract >= min_visib and inst.info.px_count_visib > 0
    t = inst.T_cam_obj[:3, 3]
    if t[2] <= 0:
        return False
    uv = record.camera.K @ (t / t[2])
    return 0 <= uv[0] < size[0] and 0 <= uv[1] < size[1]


def simulate_image(
    rng: np.random.Generator,
    record: ImageRecord,
    size: tuple[int, int],
    infos: Mapping[int, _ModelInfo],
    config: SimulatorConfig,
) -> list[DetectionDistribution]:
    """All simulated detections of one image (true ones in GT order, then outliers)."""
    K = record.camera.K
    out: list[DetectionDistribution] = []
    visible = [
        g for g in record.gt if g.obj_id in infos and _visible(g, record, config.min_visib_fract, size)
    ]
    n_true = 0
    for g in visible:
        u_miss, u_mode = rng.random(2)
        if u_miss < config.miss_prob:
            continue
        if u_mode < config.wrong_mode_highest_prob:
            second = "major"
        elif u_mode < config.wrong_mode_prob:
            second = "minor"
        else:
            second = "none"
        score = rng.uniform(*config.score_range)
        dist = _distribution(
            rng, infos[g.obj_id], g.T_cam_obj, K, size, config, score, second, config.perturb_mode
        )
        out.append(DetectionDistribution(record.scene_id, record.im_id, dist))
        n_true += 1
    n_out = int(rng.poisson(config.outlier_prob * max(len(visible), 1))) if config.outlier_prob > 0 else 0
    ids = sorted(infos)
    depths = [float(g.T_cam_obj[2, 3]) for g in visible] or [0.5]
    for _ in range(n_out):
        if visible and len(ids) > 1 and rng.random() < config.outlier_wrong_label_fraction:
            g = visible[int(rng.integers(len(visible)))]
            obj_id = int(rng.choice([i for i in ids if i != g.obj_id]))
            T = g.T_cam_obj @ make_pose(_random_rotation(rng), np.zeros(3))
        else:
            obj_id = int(rng.choice(ids))
            z = rng.uniform(min(depths), max(depths))
            uv1 = np.array([rng.uniform(0, size[0]), rng.uniform(0, size[1]), 1.0])
            T = make_pose(_random_rotation(rng), z * np.linalg.solve(K, uv1))
        cfg = dataclasses.replace(config, spread_continuous=False, spread_discrete=False)
        info = infos[obj_id]
        info_one = _ModelInfo(info.model, info.corners, np.eye(4)[None], info.confusable)
        score = rng.uniform(*config.outlier_score_range)
        out.append(
            DetectionDistribution(
                record.scene_id,
                record.im_id,
                _distribution(rng, info_one, T, K, size, cfg, score, "none", False),
            )
        )
    return out


class Simulator:
    """The simulator as a :class:`~eprogdr.sources.DistributionSource`.

    models: obj_id -> model (the dataset's). image_size: (width, height) of a record (default: from
    the image file's header). Each image draws from its own generator seeded by (seed, scene_id,
    im_id), so an image's distributions do not depend on which other images are simulated.

    With ``detections=None`` it detects the visible ground-truth instances itself (with the
    configured misses and outliers). With detections given, each one gets a distribution: about
    the ground-truth instance of its label whose box overlaps its box best (IoU >= ``min_iou``),
    otherwise (a false positive) about a random pose back-projected from its box centre.
    """

    def __init__(
        self,
        models: Mapping[int, ObjectModel],
        config: SimulatorConfig,
        seed: int = 0,
        image_size: Callable[[ImageRecord], tuple[int, int]] | None = None,
        min_iou: float = 0.3,
    ) -> None:
        from eprogdr.bop.dataset import load_image_size

        self.config = config
        self.seed = int(seed)
        self.min_iou = float(min_iou)
        self._infos = {obj_id: _model_info(m, config) for obj_id, m in sorted(models.items())}
        self._image_size = image_size or load_image_size

    def distributions_for_image(
        self, record: ImageRecord, detections: Sequence[Detection] | None
    ) -> list[DetectionDistribution]:
        rng = np.random.default_rng([self.seed, int(record.scene_id), int(record.im_id)])
        size = self._image_size(record)
        if detections is None:
            return simulate_image(rng, record, size, self._infos, self.config)
        return [self._explain(rng, record, size, d) for d in detections]

    def _explain(
        self, rng: np.random.Generator, record: ImageRecord, size: tuple[int, int], det: Detection
    ) -> DetectionDistribution:
        if (det.scene_id, det.im_id) != (record.scene_id, record.im_id):
            raise InputError(
                f"detection of scene {det.scene_id} im_id {det.im_id} passed for image scene "
                f"{record.scene_id} im_id {record.im_id}",
                field="detections",
            )
        if det.obj_id not in self._infos:
            raise InputError(f"detection names obj_id {det.obj_id}, which has no model", field="obj_id")
        info, K = self._infos[det.obj_id], record.camera.K
        best, best_iou = None, self.min_iou
        for g in record.gt:
            if g.obj_id == det.obj_id:
                iou = _iou(_bbox(g.T_cam_obj, K, info.corners, size), np.asarray(det.bbox, dtype=np.float64))
                if iou >= best_iou:
                    best, best_iou = g, iou
        if best is not None:
            u = rng.random()
            second = (
                "major"
                if u < self.config.wrong_mode_highest_prob
                else "minor"
                if u < self.config.wrong_mode_prob
                else "none"
            )
            dist = _distribution(
                rng, info, best.T_cam_obj, K, size, self.config, det.score, second, self.config.perturb_mode
            )
        else:
            # A false positive: the box centre back-projected at a depth of the image's objects.
            depths = [float(g.T_cam_obj[2, 3]) for g in record.gt if g.T_cam_obj[2, 3] > 0] or [0.5]
            x, y, w, h = det.bbox
            z = rng.uniform(min(depths), max(depths))
            centre = np.array([x + w / 2, y + h / 2, 1.0])
            T = make_pose(_random_rotation(rng), z * np.linalg.solve(K, centre))
            cfg = dataclasses.replace(self.config, spread_continuous=False, spread_discrete=False)
            one = _ModelInfo(info.model, info.corners, np.eye(4)[None], info.confusable)
            dist = _distribution(rng, one, T, K, size, cfg, det.score, "none", False)
        return DetectionDistribution(record.scene_id, record.im_id, dist)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x, y, w, h) boxes."""
    w = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = w * h
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def simulate_distributions(
    dataset, split: str, config: SimulatorConfig, seed: int = 0, scene_ids: Sequence[int] | None = None
) -> list[DetectionDistribution]:
    """Simulated distributions for every image of ``split`` (or of ``scene_ids``).

    dataset: a ``BopDataset`` (``scene_ids``, ``scene``, ``models``, ``image_size``). The images go
    through a :class:`Simulator`, so the result is the source's, image by image.
    """
    available = list(dataset.scene_ids(split))
    if scene_ids is None:
        scene_ids = available
    missing = sorted(set(scene_ids) - set(available))
    if missing:
        raise InputError(f"scenes {missing} are not in split {split!r} (has {available})", field="scene_ids")
    source = Simulator(dataset.models(), config, seed=seed, image_size=dataset.image_size)
    out: list[DetectionDistribution] = []
    for sid in scene_ids:
        scene = dataset.scene(split, sid)
        for im_id in sorted(scene.images):
            out.extend(source.distributions_for_image(scene.images[im_id], None))
    return out
