"""The pose distribution: the contract between ``eprogdr`` and ``sceneopt``.

One :class:`PoseDistribution` per detection (one object instance in one image), valid by
construction; many of them go to one ``.npz`` distribution file (``docs/conventions.md``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

from eprogdr.atomic_io import atomic_path
from eprogdr.bop.results import PoseEstimate
from eprogdr.errors import InputError
from eprogdr.geometry import rotation_error

FORMAT_VERSION = 1
#: Largest translation accepted in a distribution's poses (metres). Looser than the input poses' bound
#: (``eprogdr.geometry.MAX_TRANSLATION_M``): the samples of a broad RGB-only distribution may run far
#: along the ray; beyond 1000 km squares of such numbers overflow in the solvers (1e200 m gave
#: tracebacks).
MAX_SAMPLE_TRANSLATION_M = 1.0e6
_ROT_ATOL = {np.dtype(np.float32): 1e-4, np.dtype(np.float64): 1e-6}
_LOGW_ATOL = 1e-6


def _check_pose(name: str, T: np.ndarray, atol: float, where: str) -> None:
    if T.shape[-2:] != (4, 4):
        raise InputError(f"expected shape (..., 4, 4), got {T.shape}", field=name, path=None) from None
    if not np.all(np.isfinite(T)):
        raise InputError(f"{where}non-finite entries", field=name)
    t_max = float(np.max(np.abs(T[..., :3, 3]))) if T.size else 0.0
    if t_max > MAX_SAMPLE_TRANSLATION_M:
        raise InputError(
            f"{where}translation of {t_max:.3g} m, expected metres within {MAX_SAMPLE_TRANSLATION_M:g} m",
            field=name,
        )
    err = rotation_error(T[..., :3, :3])
    if np.any(err > atol):
        k = np.unravel_index(int(np.argmax(err)), err.shape) if err.ndim else ()
        raise InputError(
            f"{where}rotation part is not orthonormal with det +1 (deviation {float(np.max(err)):.2e}"
            f"{f' at index {tuple(int(i) for i in k)}' if k else ''}, tolerance {atol:g})",
            field=name,
        )
    bottom = T[..., 3, :]
    if not np.allclose(bottom, np.array([0.0, 0.0, 0.0, 1.0]), atol=1e-6):
        raise InputError(f"{where}last row must be [0, 0, 0, 1]", field=name)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PoseDistribution:
    """A posterior over ``T_cam_obj`` for one detection (metres, GTSAM tangent convention).

    Attributes:
        obj_id: BOP object id.
        score: detection confidence in [0, 1].
        bbox: (4,) ``x, y, w, h`` pixels of the detection used for the crop.
        mode: (4, 4) most probable ``T_cam_obj``.
        covariance: (6, 6) SPD Laplace covariance at the mode, of ``ξ`` in ``mode · Exp(ξ)``,
            ``ξ = [ω, v]``.
        samples: (K, 4, 4) pose samples ``T_cam_obj`` (float32 or float64).
        log_weights: (K,) normalised log importance weights (logsumexp = 0).
        log_density: (K,) log posterior density at each sample w.r.t. Haar(SO(3)) x Lebesgue(R^3).
        cost_at_mode: the cost at the mode: PnP cost plus the priors' terms (depth range, depth measurement).
    """

    obj_id: int
    score: float
    bbox: np.ndarray
    mode: np.ndarray
    covariance: np.ndarray
    samples: np.ndarray
    log_weights: np.ndarray
    log_density: np.ndarray
    cost_at_mode: float

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "obj_id", int(self.obj_id))
        set_(self, "score", float(self.score))
        set_(self, "cost_at_mode", float(self.cost_at_mode))
        if not 0.0 <= self.score <= 1.0:
            raise InputError(f"must be in [0, 1], got {self.score}", field="score")
        if not np.isfinite(self.cost_at_mode):
            raise InputError(f"must be finite, got {self.cost_at_mode}", field="cost_at_mode")
        bbox = np.asarray(self.bbox, dtype=np.float64)
        if bbox.shape != (4,) or not np.all(np.isfinite(bbox)):
            raise InputError(f"expected 4 finite numbers x, y, w, h, got {bbox!r}", field="bbox")
        mode = np.asarray(self.mode, dtype=np.float64)
        _check_pose("mode", mode, 1e-6, "")
        cov = np.asarray(self.covariance, dtype=np.float64)
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
            raise InputError(f"expected a finite (6, 6) matrix, got shape {cov.shape}", field="covariance")
        if not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
            raise InputError("must be symmetric", field="covariance")
        try:
            np.linalg.cholesky(0.5 * (cov + cov.T))
        except np.linalg.LinAlgError:
            raise InputError("must be symmetric positive definite", field="covariance") from None
        samples = np.asarray(self.samples)
        if samples.dtype not in (np.float32, np.float64):
            samples = samples.astype(np.float64)
        if samples.ndim != 3 or samples.shape[0] < 1:
            raise InputError(f"expected shape (K, 4, 4) with K >= 1, got {samples.shape}", field="samples")
        _check_pose("samples", samples, _ROT_ATOL[samples.dtype], "")
        k = samples.shape[0]
        logw = np.asarray(self.log_weights, dtype=np.float64)
        logd = np.asarray(self.log_density, dtype=np.float64)
        for name, arr in (("log_weights", logw), ("log_density", logd)):
            if arr.shape != (k,):
                raise InputError(f"expected shape ({k},) to match samples, got {arr.shape}", field=name)
            if np.any(np.isnan(arr)) or np.any(arr == np.inf):
                raise InputError("contains NaN or +inf", field=name)
        if not np.any(np.isfinite(logw)):
            raise InputError("all weights are zero", field="log_weights")
        total = float(logsumexp(logw))
        if abs(total) > _LOGW_ATOL:
            raise InputError(
                f"must be normalised (logsumexp = 0), got logsumexp = {total:.3g}", field="log_weights"
            )
        for name, value in (
            ("bbox", bbox),
            ("mode", mode),
            ("covariance", 0.5 * (cov + cov.T)),
            ("samples", samples),
            ("log_weights", logw),
            ("log_density", logd),
        ):
            set_(self, name, _readonly(value))

    @property
    def num_samples(self) -> int:
        return int(self.samples.shape[0])

    @property
    def weights(self) -> np.ndarray:
        """(K,) normalised importance weights."""
        return np.exp(self.log_weights)


@dataclass(frozen=True, eq=False)
class DetectionDistribution:
    """A pose distribution with the image it was detected in."""

    scene_id: int
    im_id: int
    distribution: PoseDistribution

    def __post_init__(self) -> None:
        object.__setattr__(self, "scene_id", int(self.scene_id))
        object.__setattr__(self, "im_id", int(self.im_id))


def mode_estimates(
    distributions: Sequence[DetectionDistribution], seconds: float | Mapping[int, float]
) -> list[PoseEstimate]:
    """Each distribution's mode as a BOP19 row of its own image. seconds: the image's time, one for
    all or per im_id (0 for an image it does not name)."""
    return [
        PoseEstimate(
            d.scene_id,
            d.im_id,
            d.distribution.obj_id,
            d.distribution.score,
            d.distribution.mode,
            float(seconds.get(d.im_id, 0.0)) if isinstance(seconds, Mapping) else float(seconds),
        )
        for d in distributions
    ]


def save_distributions(path: str | Path, detections: Sequence[DetectionDistribution]) -> None:
    """Write detections to one ``.npz`` distribution file (atomically), padding to a common K."""
    path = Path(path)
    d = len(detections)
    k = max((det.distribution.num_samples for det in detections), default=1)
    samples_dtype = (
        np.float32
        if all(det.distribution.samples.dtype == np.float32 for det in detections) and d
        else np.float64
    )
    arrays = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "scene_id": np.array([det.scene_id for det in detections], dtype=np.int64),
        "im_id": np.array([det.im_id for det in detections], dtype=np.int64),
        "obj_id": np.array([det.distribution.obj_id for det in detections], dtype=np.int64),
        "score": np.array([det.distribution.score for det in detections], dtype=np.float64),
        "bbox": np.zeros((d, 4)),
        "mode": np.zeros((d, 4, 4)),
        "covariance": np.zeros((d, 6, 6)),
        "samples": np.broadcast_to(np.eye(4, dtype=samples_dtype), (d, k, 4, 4)).copy(),
        "log_weights": np.full((d, k), -np.inf),
        "log_density": np.full((d, k), -np.inf),
        "cost_at_mode": np.array([det.distribution.cost_at_mode for det in detections], dtype=np.float64),
    }
    for i, det in enumerate(detections):
        dist = det.distribution
        n = dist.num_samples
        arrays["bbox"][i] = dist.bbox
        arrays["mode"][i] = dist.mode
        arrays["covariance"][i] = dist.covariance
        arrays["samples"][i, :n] = dist.samples
        arrays["log_weights"][i, :n] = dist.log_weights
        arrays["log_density"][i, :n] = dist.log_density
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


_FILE_SHAPES = {
    "scene_id": ("D",),
    "im_id": ("D",),
    "obj_id": ("D",),
    "score": ("D",),
    "bbox": ("D", 4),
    "mode": ("D", 4, 4),
    "covariance": ("D", 6, 6),
    "samples": ("D", "K", 4, 4),
    "log_weights": ("D", "K"),
    "log_density": ("D", "K"),
    "cost_at_mode": ("D",),
}


_ID_ARRAYS = ("scene_id", "im_id", "obj_id")


def load_distributions(path: str | Path) -> list[DetectionDistribution]:
    """Read and validate a distribution file; errors name the file, array and detection index."""
    path = Path(path)
    if not path.is_file():
        raise InputError("distribution file not found", path=path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except Exception as exc:  # zipfile/pickle/format errors from numpy
        raise InputError(f"not a readable .npz distribution file ({exc})", path=path) from None
    missing = [name for name in ("format_version", *_FILE_SHAPES) if name not in arrays]
    if missing:
        raise InputError(f"missing arrays {missing}", path=path)
    fv = arrays["format_version"]
    if fv.size != 1 or fv.dtype.kind not in "iu":
        raise InputError(
            f"expected one integer ({FORMAT_VERSION}), got dtype {fv.dtype} shape {fv.shape}",
            path=path,
            field="format_version",
        )
    version = int(fv.reshape(()))
    if version != FORMAT_VERSION:
        raise InputError(
            f"unsupported version {version}, expected {FORMAT_VERSION}", path=path, field="format_version"
        )
    d = arrays["scene_id"].shape[0] if arrays["scene_id"].ndim == 1 else -1
    k = arrays["samples"].shape[1] if arrays["samples"].ndim == 4 else -1
    for name, shape in _FILE_SHAPES.items():
        want = tuple(d if s == "D" else k if s == "K" else s for s in shape)
        if arrays[name].shape != want:
            raise InputError(f"expected shape {want}, got {arrays[name].shape}", path=path, field=name)
    for name in _FILE_SHAPES:
        kind = arrays[name].dtype.kind
        if name in _ID_ARRAYS:
            a = arrays[name]
            if kind == "f":
                bad = ~(np.isfinite(a) & (a == np.round(a)))
                if np.any(bad):
                    i = int(np.flatnonzero(bad)[0])
                    raise InputError(
                        f"detection {i}: expected an integer id, got {float(a[i])!r}", path=path, field=name
                    )
            elif kind not in "iu":
                raise InputError(f"expected integer ids, got dtype {a.dtype}", path=path, field=name)
        elif kind not in "iuf":
            raise InputError(f"expected numbers, got dtype {arrays[name].dtype}", path=path, field=name)
    bad_w = np.isnan(arrays["log_weights"]) | (arrays["log_weights"] == np.inf)
    if np.any(bad_w):
        i, j = (int(x) for x in np.argwhere(bad_w)[0])
        raise InputError(
            f"detection {i}: sample {j} has log weight {arrays['log_weights'][i, j]}; expected a finite "
            "number, or -inf for padding",
            path=path,
            field="log_weights",
        )
    out = []
    for i in range(d):
        logw = arrays["log_weights"][i]
        keep = np.isfinite(logw)
        try:
            dist = PoseDistribution(
                obj_id=int(arrays["obj_id"][i]),
                score=float(arrays["score"][i]),
                bbox=arrays["bbox"][i],
                mode=arrays["mode"][i],
                covariance=arrays["covariance"][i],
                samples=arrays["samples"][i][keep],
                log_weights=logw[keep],
                log_density=arrays["log_density"][i][keep],
                cost_at_mode=float(arrays["cost_at_mode"][i]),
            )
        except InputError as exc:
            raise InputError(f"detection {i}: {exc.detail}", path=path, field=exc.field) from None
        out.append(DetectionDistribution(int(arrays["scene_id"][i]), int(arrays["im_id"][i]), dist))
    return out
