"""A live scene: views arrive one at a time, each is detected, estimated, associated and fused.

:class:`LiveScene` wraps the incremental solver (``sceneopt.graph.incremental.IncrementalScene``,
iSAM2). For each view :meth:`LiveScene.add_view`

1. finds the 2D boxes (a ``Detector``, or boxes given by the caller: ground truth, a file);
2. estimates a pose distribution per box (``Estimator.predict``) and compresses it to a mixture
   (``sceneopt.frontend.components.make_detection``, as the batch front-end does);
3. places the camera: known cameras use the view's ``T_world_cam``; an unknown camera is placed from
   the objects it sees (:func:`place_camera`, a consensus over every ``T_world_obj · S · Z⁻¹``);
4. associates each detection with an existing object of its label (:func:`associate_view`) or
   starts a new object;
5. updates iSAM2 and returns the scene so far (a ``SceneEstimate``).

What is approximated (``docs/live.md``): association is decided once, when a view arrives, against the
fused objects (the batch front-end groups all detections at once and re-associates after solving);
a camera is placed from the objects fused so far, not from view pairs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import check_intrinsics, check_pose, invert_pose
from sceneopt.frontend.association import (
    AssociationOptions,
    centre_radius,
    component_poses,
    component_sigmas,
    pairwise_component_distances,
    widened_gate,
)
from sceneopt.frontend.components import ComponentOptions, corner_sigma, make_detection
from sceneopt.frontend.problems import object_geometry
from sceneopt.frontend.ransac import RansacOptions
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.graph.incremental import IncrementalOptions, IncrementalScene
from sceneopt.methods import INCREMENTAL_METHODS, Method, check_method
from sceneopt.problem import SceneDetection, SceneProblem, View
from sceneopt.scene import SceneEstimate

CameraMode = Literal["known", "unknown"]
CAMERA_MODES = ("known", "unknown")


@dataclass(frozen=True)
class LiveOptions:
    """Settings of :class:`LiveScene`.

    association: the gate for a detection to join an existing object (metres of symmetric mean
    corner distance, widened by ``gate_sigmas`` x the combined RMS corner uncertainty of the
    detection's component and of the fused object), the batch front-end's
    (``associate_known_cameras``). placement: the gate for a detection to agree with a camera
    hypothesis: the batch RANSAC's (threshold, gate_sigmas and the cap ``max_gate``), because placing
    a camera from a fused object is the same question as linking two views through it.
    min_camera_inliers: detections that must agree with a placed camera; 2, because one detection
    always agrees with the hypothesis made from it, so 1 checks nothing. component: how a
    distribution becomes a mixture (the batch front-end's). incremental: iSAM2's settings.
    n_continuous: samples per continuous symmetry axis. min_score: boxes below it are not estimated.
    use_depth: give the depth image to the estimator when there is one.
    """

    association: AssociationOptions = field(default_factory=AssociationOptions)
    placement: RansacOptions = field(default_factory=RansacOptions)
    min_camera_inliers: int = 2
    component: ComponentOptions = field(default_factory=ComponentOptions)
    incremental: IncrementalOptions = field(default_factory=IncrementalOptions)
    n_continuous: int = 64
    min_score: float = 0.0
    use_depth: bool = True

    def __post_init__(self) -> None:
        k = self.min_camera_inliers
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InputError(f"expected an integer >= 1, got {k!r}", field="min_camera_inliers")
        if not 0.0 <= float(self.min_score) <= 1.0:
            raise InputError(f"expected a number in [0, 1], got {self.min_score!r}", field="min_score")


@dataclass(frozen=True)
class ViewReport:
    """What happened to one view: ``added`` (False: it was skipped, ``note`` says why), its
    boxes and the detections with a pose, the objects it started, and the seconds per stage
    (``detect``, ``estimate``, ``fuse``; the recording adds ``log``)."""

    view_id: int
    name: str
    added: bool
    n_boxes: int
    n_detections: int
    n_new_objects: int
    n_objects: int
    seconds: Mapping[str, float]
    note: str | None = None


@dataclass(frozen=True)
class CameraPlacement:
    """An unknown camera placed from the objects it sees: T_world_cam (4, 4), the inlier detections
    (positions in the view's list) and the object each one matches, and their distances (m)."""

    T_world_cam: np.ndarray
    inliers: tuple[int, ...]
    objects: tuple[int, ...]
    distances: tuple[float, ...]


@dataclass(frozen=True)
class _Object:
    """The state of a fused object the association compares with (from the latest estimate)."""

    obj_id: int
    T_world_obj: np.ndarray
    sigma: float  # RMS corner uncertainty of its covariance (m), 0 when unknown


def _object_sigma(cov: np.ndarray | None, corners: np.ndarray) -> float:
    if cov is None or not np.all(np.isfinite(cov)):
        return 0.0
    return corner_sigma(cov, corners)


def _distances_to(
    det: SceneDetection, T_world_cam: np.ndarray, obj: _Object, symmetries: np.ndarray, corners: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(C,) symmetric distances of the detection's components (in the world frame) to the object,
    and (C,) their RMS corner uncertainties."""
    world = T_world_cam[None] @ component_poses(det)
    d, _ = symmetric_distance(world, obj.T_world_obj[None], corners, symmetries)
    return d, component_sigmas(det, corners)


def associate_view(
    detections: Sequence[SceneDetection],
    T_world_cam: np.ndarray,
    objects: Mapping[int, _Object],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: AssociationOptions,
    members: Mapping[int, Sequence[tuple[SceneDetection, np.ndarray]]] | None = None,
) -> list[int | None]:
    """The object each detection of one view joins (None: a new object).

    A detection may join an object of its label when one of its components, in the world frame, is
    within the gate of the fused pose (``widened_gate`` of the component's and the object's RMS
    corner uncertainty), or within the gate of a component of one of the object's detections
    (``members``: object -> (detection, its view's T_world_cam now)): the batch association's
    single-linkage rule (``associate_known_cameras``), so that the live and the batch front-ends
    group the same detections. Pairs are taken in increasing distance / gate, one detection per
    object (two detections of one view are two instances): the batch grouping's view exclusivity.
    """
    members = members or {}
    pairs: list[tuple[float, int, int]] = []
    for i, det in enumerate(detections):
        S, P = symmetries[det.obj_id], corners[det.obj_id]
        world = T_world_cam[None] @ component_poses(det)  # (C, 4, 4)
        sig = component_sigmas(det, P)
        for o, obj in objects.items():
            if obj.obj_id != det.obj_id:
                continue
            d, _ = symmetric_distance(world, obj.T_world_obj[None], P, S)
            gate = widened_gate(sig, np.full_like(sig, obj.sigma), options.threshold, options.gate_sigmas)
            ratio = float(np.min(d / gate))
            for m, T_wc in members.get(o, ()):
                other = T_wc[None] @ component_poses(m)  # (M, 4, 4)
                dm = pairwise_component_distances(world, P, S, other)  # (C, M)
                gm = widened_gate(
                    sig[:, None], component_sigmas(m, P)[None], options.threshold, options.gate_sigmas
                )
                ratio = min(ratio, float(np.min(dm / gm)))
            if ratio < 1.0:
                pairs.append((ratio, i, o))
    out: list[int | None] = [None] * len(detections)
    used: set[int] = set()
    for _, i, o in sorted(pairs):
        if out[i] is None and o not in used:
            out[i] = o
            used.add(o)
    return out


def place_camera(
    detections: Sequence[SceneDetection],
    objects: Mapping[int, _Object],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: RansacOptions,
    min_inliers: int = 2,
) -> CameraPlacement | None:
    """T_world_cam of a view from the fused objects it sees, or None when fewer than ``min_inliers``
    detections agree.

    Hypotheses: for every detection, every object of its label, every component Z and every
    symmetry S of the label, T_world_cam = T_world_obj · S · Z⁻¹ (all of them, as the batch RANSAC
    enumerates every (match, symmetry) instead of drawing seeds). A detection is an inlier of a
    hypothesis when one of its components lands within the gate (``RansacOptions``: threshold
    widened by the uncertainties, capped at ``max_gate``) of an object of its label; inliers are made
    one-to-one greedily (an object explains one detection per view). Score: (inliers, −Σ distance).
    The box centres screen the pairs first (a symmetry moves the centre by at most
    ``centre_radius``), so the full symmetric distance is computed for few.
    """
    hyps: list[np.ndarray] = []
    for det in detections:
        Z_inv = invert_pose(component_poses(det))  # (C, 4, 4)
        S = symmetries[det.obj_id]
        for obj in objects.values():
            if obj.obj_id == det.obj_id:
                H = np.einsum("ij,sjk,ckl->csil", obj.T_world_obj, S, Z_inv)
                hyps.append(H.reshape(-1, 4, 4))
    if not hyps:
        return None
    H = np.concatenate(hyps)  # (n_h, 4, 4)
    n_h = len(H)
    # Every (hypothesis, detection, object) triple: the best component's distance, or inf.
    rows: list[tuple[int, int, np.ndarray]] = []  # (detection, object, (n_h,) distance)
    for i, det in enumerate(detections):
        c_model = corners[det.obj_id].mean(0)
        slack = centre_radius(corners[det.obj_id], symmetries[det.obj_id])
        Z = component_poses(det)
        sig = component_sigmas(det, corners[det.obj_id])
        centre_cam = Z[:, :3, :3] @ c_model + Z[:, :3, 3]  # (C, 3)
        for o, obj in objects.items():
            if obj.obj_id != det.obj_id:
                continue
            gate = widened_gate(
                sig, np.full_like(sig, obj.sigma), options.threshold, options.gate_sigmas, options.max_gate
            )  # (C,)
            centre_obj = obj.T_world_obj[:3, :3] @ c_model + obj.T_world_obj[:3, 3]
            moved = np.einsum("hij,cj->hci", H[:, :3, :3], centre_cam) + H[:, None, :3, 3]
            lower = np.linalg.norm(moved - centre_obj, axis=-1) - slack  # (n_h, C)
            hh, cc = np.nonzero(lower <= gate[None])
            best = np.full(n_h, np.inf)
            if len(hh):
                d, _ = symmetric_distance(
                    H[hh] @ Z[cc], obj.T_world_obj[None], corners[det.obj_id], symmetries[det.obj_id]
                )
                ok = d <= gate[cc]
                np.minimum.at(best, hh[ok], d[ok])
            rows.append((i, o, best))
    if not rows:
        return None
    D = np.stack([r[2] for r in rows])  # (n_rows, n_h)
    det_of = np.array([r[0] for r in rows])
    # Upper bound on the one-to-one inliers: the distinct detections with any match.
    finite = np.isfinite(D)
    per_det = np.zeros((len(detections), n_h), dtype=bool)
    np.logical_or.at(per_det, det_of, finite)
    upper = per_det.sum(0)
    dsum = np.where(finite, D, 0.0).sum(0)
    order = np.lexsort((dsum, -upper))[: options.n_exact]
    best_key, best = None, None
    for h in order:
        if upper[h] < min_inliers or (best_key is not None and upper[h] < best_key[0]):
            continue
        cand = sorted((float(D[r, h]), rows[r][0], rows[r][1]) for r in range(len(rows)) if finite[r, h])
        used_d: set[int] = set()
        used_o: set[int] = set()
        matches = []
        for dist, i, o in cand:
            if i in used_d or o in used_o:
                continue
            used_d.add(i)
            used_o.add(o)
            matches.append((i, o, dist))
        key = (len(matches), -sum(m[2] for m in matches))
        if best_key is None or key > best_key:
            best_key, best = key, (int(h), matches)
    if best is None or best_key is None or best_key[0] < min_inliers:
        return None
    h, matches = best
    matches.sort()
    return CameraPlacement(
        T_world_cam=H[h],
        inliers=tuple(m[0] for m in matches),
        objects=tuple(m[1] for m in matches),
        distances=tuple(m[2] for m in matches),
    )


def _empty_estimate(scene_id: int, method: str, notes: Sequence[str]) -> SceneEstimate:
    return SceneEstimate(scene_id, method, (), (), (), notes=tuple(notes))


def _as_image(image: Any) -> tuple[np.ndarray, Path | None]:
    """(H, W, 3) uint8 RGB and its file (None for an array)."""
    if isinstance(image, (str, Path)):
        from eprogdr.bop.images import read_rgb

        path = Path(image)
        if not path.is_file():
            raise InputError("image file not found", path=path, field="image")
        return read_rgb(path), path
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise InputError(f"expected an (H, W, 3) uint8 RGB image, got {arr.dtype} {arr.shape}", field="image")
    return arr, None


class LiveScene:
    """A scene that grows one view at a time (see the module docstring).

    models: obj_id -> ObjectModel (symmetries and box corners come from them). estimator: an
    ``eprogdr.estimator.Estimator``. detector: an ``eprogdr.detector.Detector``, or None when every
    view comes with its boxes (``add_view(..., detections=...)``). cameras: ``"known"`` (each view
    gives ``T_world_cam``, fixed) or ``"unknown"`` (placed from the objects; the first view is the
    world frame; a ``T_world_cam`` given then is not used). method: ``max-sum``, ``max`` or
    ``robust-gaussian`` (iSAM2 cannot take ``hybrid``). on_view: called with ``(scene, report)``
    after each view (the recording hooks in here).
    """

    def __init__(
        self,
        models: Mapping[int, ObjectModel],
        estimator: Any,
        detector: Any = None,
        *,
        cameras: CameraMode = "known",
        method: Method = "max-sum",
        options: LiveOptions | None = None,
        scene_id: int = 0,
        on_view: Any = None,
    ):
        if cameras not in CAMERA_MODES:
            raise InputError(f"expected one of {list(CAMERA_MODES)}, got {cameras!r}", field="cameras")
        if not models:
            raise InputError("expected at least one object model", field="models")
        self.models = dict(models)
        self.estimator = estimator
        self.detector = detector
        self.cameras = cameras
        self.method = check_method(method, INCREMENTAL_METHODS, field="method")
        self.options = options or LiveOptions()
        self.scene_id = int(scene_id)
        self.on_view = on_view
        self.symmetries, self.corners = object_geometry(self.models, self.options.n_continuous)
        self._inc = IncrementalScene(
            self.scene_id, self.method, self.symmetries, self.corners, self.options.incremental
        )
        self._views: list[View] = []
        self._images: dict[int, np.ndarray] = {}
        self._boxes: list[tuple[int, int, tuple[float, float, float, float], float]] = []
        self._notes: list[str] = []
        self._reports: list[ViewReport] = []
        self._next_index = 0
        self._next_object = 0
        self._members: dict[int, list[SceneDetection]] = {}
        self._distributions: list[DetectionDistribution] = []
        self._estimate = _empty_estimate(self.scene_id, self.method, ())

    # -- state ---------------------------------------------------------------------------------
    @property
    def estimate(self) -> SceneEstimate:
        """The scene after the latest view (its notes include every skipped view's)."""
        return self._estimate

    @property
    def problem(self) -> SceneProblem:
        """The views and detections fused so far, as a batch problem (for ``solve_scene``, rerun)."""
        return self._inc.problem

    @property
    def views(self) -> tuple[View, ...]:
        """The views fused so far, in the order they were added."""
        return tuple(self._views)

    @property
    def distributions(self) -> tuple[DetectionDistribution, ...]:
        """The distributions of the fused detections, in their index order (``problem.detections``),
        each with its view id as ``im_id``: what ``sceneopt.outputs`` writes as distributions.npz."""
        return tuple(self._distributions)

    @property
    def reports(self) -> tuple[ViewReport, ...]:
        """One report per ``add_view`` call, skipped views included."""
        return tuple(self._reports)

    def next_best_views(self, candidates=None, k: int = 3, **options):
        """The k candidate cameras a picture from which is expected to add the most to the scene so
        far (``sceneopt.nbv.next_best_views``; candidates: a list of ``sceneopt.nbv.Candidate``, None:
        poses on the sphere around the objects at the cameras' distance)."""
        from sceneopt.nbv import next_best_views

        return next_best_views(self.estimate, self.problem, self.models, candidates, k, **options)

    @property
    def images(self) -> Mapping[int, np.ndarray]:
        """view_id -> the RGB image of every fused view (for the recording)."""
        return self._images

    @property
    def boxes(self) -> list[tuple[int, int, tuple[float, float, float, float], float]]:
        """Every 2D box seen, (view_id, obj_id, (x, y, w, h), score), those without a pose included."""
        return list(self._boxes)

    def _objects(self) -> dict[int, _Object]:
        return {
            o.object_index: _Object(
                o.obj_id, o.T_world_obj, _object_sigma(o.covariance, self.corners[o.obj_id])
            )
            for o in self._estimate.objects
        }

    def _skip(self, report: ViewReport) -> SceneEstimate:
        self._notes.append(f"view {report.view_id} ({report.name}): {report.note}")
        self._estimate = dataclasses.replace(self._estimate, notes=self._note_tuple(self._estimate))
        return self._finish(report)

    def _note_tuple(self, estimate: SceneEstimate) -> tuple[str, ...]:
        own = tuple(n for n in estimate.notes if n not in self._notes)
        return own + tuple(self._notes)

    def _finish(self, report: ViewReport) -> SceneEstimate:
        self._reports.append(report)
        if self.on_view is not None:
            self.on_view(self, report)
        return self._estimate

    # -- update --------------------------------------------------------------------------------
    def add_view(
        self,
        image: np.ndarray | str | Path,
        K: np.ndarray,
        T_world_cam: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        *,
        view_id: int | None = None,
        name: str | None = None,
        detections: Sequence[Detection] | None = None,
        image_path: str | Path | None = None,
    ) -> SceneEstimate:
        """Detect, estimate, associate, fuse one view; returns the scene so far.

        image: (H, W, 3) uint8 RGB or its file. K: (3, 3) intrinsics of that image. T_world_cam: (4, 4)
        (needed with known cameras). depth: (H, W) metres, or None. view_id: default the next free id.
        name: how notes name the view (default its file name or ``view <id>``). detections: the boxes
        of this image (then the detector is not run). image_path: the file of an image given as an
        array (the recording logs the file, not the pixels). A view that cannot be used (no detection with a
        pose, an unknown camera no object places) is not fused: the returned estimate's notes say why.
        Bad input (K that does not fit the image, a non-rigid pose, a repeated view id) raises
        InputError.
        """
        t0 = time.perf_counter()
        rgb, path = _as_image(image)
        path = path if image_path is None else Path(image_path)
        used_ids = {v.view_id for v in self._views} | {r.view_id for r in self._reports}
        v = (max(used_ids) + 1 if used_ids else 0) if view_id is None else int(view_id)
        label = name or (path.name if path is not None else f"view {v}")
        if v in used_ids:
            raise InputError(f"{label}: view {v} was already added", field="view_id")
        H, W = rgb.shape[:2]
        K = np.asarray(K, dtype=np.float64)
        check_intrinsics(K, (W, H), path=path, field="K", where=label)
        if self.cameras == "known":
            if T_world_cam is None:
                raise InputError(
                    f"{label}: known cameras need each view's T_world_cam (or use cameras='unknown')",
                    field="T_world_cam",
                )
            T_world_cam = check_pose(T_world_cam, field="T_world_cam", where=label)
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float64)
            if depth.shape != (H, W):
                raise InputError(f"{label}: depth is {depth.shape[::-1]}, the image {W}x{H}", field="depth")

        if detections is None:
            if self.detector is None:
                raise InputError(
                    f"{label}: no detector and no boxes: give LiveScene a detector or add_view detections=",
                    field="detections",
                )
            boxes = list(self.detector.detect(rgb, scene_id=self.scene_id, im_id=v))
        else:
            boxes = [dataclasses.replace(d, scene_id=self.scene_id, im_id=v) for d in detections]
        boxes = [b for b in boxes if b.score >= self.options.min_score]
        t_detect = time.perf_counter()
        dists = (
            self.estimator.predict(rgb, K, boxes, depth if self.options.use_depth else None, image_path=path)
            if boxes
            else []
        )
        t_est = time.perf_counter()
        dets: list[SceneDetection] = []
        kept: list[DetectionDistribution] = []
        for dist in dists:
            if dist is None:
                continue
            kept.append(DetectionDistribution(self.scene_id, v, dist))
            if dist.obj_id not in self.models:
                raise InputError(
                    f"{label}: obj_id {dist.obj_id} has no model (models: {sorted(self.models)})",
                    field="obj_id",
                )
            dets.append(
                make_detection(
                    self._next_index + len(dets),
                    v,
                    dist,
                    self.symmetries[dist.obj_id],
                    self.corners[dist.obj_id],
                    self.options.component,
                )
            )
        seconds = {"detect": t_detect - t0, "estimate": t_est - t_detect}

        def report(added: bool, new: int, note: str | None) -> ViewReport:
            return ViewReport(
                v,
                label,
                added,
                len(boxes),
                len(dets),
                new,
                len(self._estimate.objects),
                {**seconds, "fuse": time.perf_counter() - t_est},
                note,
            )

        if not dets:
            return self._skip(report(False, 0, f"no detection with a pose ({len(boxes)} boxes); not fused"))

        objects = self._objects()
        if self.cameras == "unknown":
            if not self._views:
                T_init = np.eye(4)  # the first placed view is the world frame
            else:
                placed = place_camera(
                    dets,
                    objects,
                    self.symmetries,
                    self.corners,
                    self.options.placement,
                    self.options.min_camera_inliers,
                )
                if placed is None:
                    return self._skip(
                        report(
                            False,
                            0,
                            f"its camera cannot be placed: fewer than {self.options.min_camera_inliers} of "
                            f"its {len(dets)} detections agree on a pose with the objects so far; not fused",
                        )
                    )
                T_init = placed.T_world_cam
            view = View(v, K, int(W), int(H), image_path=path)
        else:
            T_init = T_world_cam
            view = View(v, K, int(W), int(H), T_world_cam_prior=T_world_cam, image_path=path)

        cams = {c.view_id: c.T_world_cam for c in self._estimate.cameras}
        members = {
            o: [(m, cams[m.view_id]) for m in ms if m.view_id in cams] for o, ms in self._members.items()
        }
        owners = associate_view(
            dets, T_init, objects, self.symmetries, self.corners, self.options.association, members
        )
        ids: list[int] = []
        new = 0
        for o in owners:
            if o is None:
                ids.append(self._next_object)
                self._next_object += 1
                new += 1
            else:
                ids.append(o)
        estimate = self._inc.add_view(view, dets, ids, T_world_cam_init=T_init)
        self._next_index += len(dets)
        self._distributions.extend(kept)
        for d, o in zip(dets, ids, strict=True):
            self._members.setdefault(o, []).append(d)
        self._views.append(view)
        self._images[v] = rgb
        self._boxes.extend((v, b.obj_id, tuple(b.bbox), float(b.score)) for b in boxes)
        self._estimate = dataclasses.replace(estimate, notes=self._note_tuple(estimate))
        return self._finish(report(True, new, None))
