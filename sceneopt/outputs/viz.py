"""Rerun logging of a fused scene: cameras, images, detections' samples, objects, covariances, GT.

Entity layout, per scene (``root = scene_{scene_id:06d}``), world frame Z up:

- ``{root}/world/cameras/view_{id}``: ``Transform3D`` = ``T_world_cam`` (per solver step); under it
  ``pinhole`` (a static ``Pinhole``, OpenCV RDF) with the view's RGB ``pinhole/image``.
- ``{root}/world/cameras/view_{id}/detections/det_{i}``: the detection's pose samples (object origins
  in the camera frame), coloured by label, sized by weight; component means as labelled points.
  They sit beside the pinhole, not under it: 3D content under a pinhole is drawn by no 3D view.
  The detections' 2D boxes go on the image, at ``.../view_{id}/pinhole/boxes``.
- ``{root}/world/objects/obj_{k}``: ``Transform3D`` = ``T_world_obj`` (per solver step), with a static
  ``mesh`` child (model frame), a labelled ``box`` and a ``covariance`` child: the translation
  ellipsoid at ``VizOptions.ellipsoid_sigma`` σ in the object (body) frame, where GTSAM's ``v``
  block of the 6x6 covariance lives; an ellipsoid smaller than ``ellipsoid_min_size`` is magnified
  by a power of ten, and its label states the σ level and the magnification.
- ``{root}/world/ground_truth/gt_{k}``: the dataset's ground-truth objects (grey boxes), when given,
  in the estimate's world frame.
- ``{root}/summary``: a markdown text document with the scene's objects and cameras.

The recording carries a blueprint, sent active: one tab per scene with its 3D view (starting near the
first camera, looking at the objects) and one image view per camera, so scenes never overlap; the
time panel opens on ``solver_step``. Only the objects' labels (label, index, score and the
ellipsoids' σ level) are drawn; the components', the boxes' and the ground truth's show on hover.
Each recording has its own id, so a second run opened in a running viewer does not merge into the first.
The solver history goes on the ``solver_step`` sequence timeline (0 = initial state), so the
optimization can be scrubbed. Files are written atomically.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.bop.records import ObjectModel, Scene
from eprogdr.geometry import invert_pose
from sceneopt.problem import SceneProblem
from sceneopt.scene import SceneEstimate

TIMELINE = "solver_step"
#: The 3D view's starting eye (``_scene_eye``): this far behind the first camera, this far above it.
EYE_BACK = 1.4
EYE_LIFT = 0.3

# Tableau-like palette; label colours repeat every 10 objects.
_PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def label_color(obj_id: int) -> np.ndarray:
    """(3,) uint8 colour of an object label."""
    return _PALETTE[(int(obj_id) - 1) % len(_PALETTE)]


@dataclass(frozen=True)
class VizOptions:
    """What to log. ``max_samples``: pose samples logged per detection (highest weight first).
    ``ellipsoid_sigma``: σ level of the covariance ellipsoids; ``ellipsoid_min_size`` (m): smaller
    ellipsoids are magnified by a power of ten (stated in their label) so that they can be seen."""

    max_samples: int = 64
    log_images: bool = True
    log_samples: bool = True
    ellipsoid_sigma: float = 3.0
    ellipsoid_min_size: float = 0.01
    app_id: str = "sceneopt"


def scene_root(scene_id: int) -> str:
    return f"scene_{int(scene_id):06d}"


def _log_transform(rec: rr.RecordingStream, path: str, T: np.ndarray) -> None:
    T = np.asarray(T, dtype=np.float64)
    rec.log(path, rr.Transform3D(translation=T[:3, 3].ravel(), mat3x3=T[:3, :3]))


def _covariance_ellipsoid(cov_vv: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (3,) and rotation quaternion xyzw (4,) of the σ-ellipsoid of a 3x3 covariance."""
    from scipy.spatial.transform import Rotation

    vals, vecs = np.linalg.eigh(0.5 * (cov_vv + cov_vv.T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    return sigma * np.sqrt(np.clip(vals, 0.0, None)), Rotation.from_matrix(vecs).as_quat()


def visible_ellipsoid(
    cov_vv: np.ndarray, sigma: float, min_size: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """(half sizes, quaternion xyzw, magnification): the σ-ellipsoid, scaled by the smallest power
    of ten that makes its largest half axis at least ``min_size`` (1 if it already is)."""
    halves, quat = _covariance_ellipsoid(cov_vv, sigma)
    big = float(halves.max())
    mag = 1
    if big > 0:
        while big * mag < min_size and mag < 10**6:
            mag *= 10
    return halves * mag, quat, mag


def _mesh_archetype(model: ObjectModel, color: np.ndarray) -> rr.Mesh3D:
    mesh = model.mesh
    colors = None
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3]
    return rr.Mesh3D(
        vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
        triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
        vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
        vertex_colors=colors,
        albedo_factor=None if colors is not None else np.append(color, 255),
    )


def log_scene(
    rec: rr.RecordingStream,
    problem: SceneProblem,
    estimate: SceneEstimate,
    *,
    models: Mapping[int, ObjectModel] | None = None,
    images: Mapping[int, np.ndarray] | None = None,
    options: VizOptions | None = None,
    ground_truth: Sequence[tuple[int, np.ndarray]] | None = None,
    boxes: Sequence[tuple[int, int, Sequence[float], float]] | None = None,
) -> list[str]:
    """Log one scene (problem + solution) to ``rec``; returns notes on what could not be logged.

    boxes: the 2D detections, (view_id, obj_id, (x, y, w, h) px, score), drawn on the images at
    ``{cam}/pinhole/boxes``; when None, the boxes of the problem's distributions are drawn.

    models: obj_id -> model for meshes (bounding boxes are logged when a model is missing).
    images: view_id -> (H, W, 3) uint8 RGB; when None and ``options.log_images``, the views'
    ``image_path`` files are read (a missing file is a note). ground_truth: (obj_id, T_world_obj)
    in the estimate's world frame (``ground_truth_in_estimate_frame``).
    """
    options = options or VizOptions()
    models = models or {}
    notes: list[str] = []
    root = scene_root(problem.scene_id)
    world = f"{root}/world"
    rec.log(world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    views = {v.view_id: v for v in problem.views}

    for view in problem.views:
        cam = f"{world}/cameras/view_{view.view_id:06d}"
        rec.log(
            f"{cam}/pinhole",
            rr.Pinhole(
                image_from_camera=np.asarray(view.K, dtype=np.float64),
                resolution=[view.width, view.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.1,
            ),
            static=True,
        )
        image = None if images is None else images.get(view.view_id)
        if image is not None:
            rec.log(f"{cam}/pinhole/image", rr.Image(np.asarray(image, dtype=np.uint8)), static=True)
        elif options.log_images and view.image_path is not None:
            if Path(view.image_path).is_file():
                rec.log(f"{cam}/pinhole/image", rr.EncodedImage(path=view.image_path), static=True)
            else:
                notes.append(
                    f"scene {problem.scene_id} view {view.view_id}: image {view.image_path} not found"
                )

    if boxes is None:
        boxes = [
            (d.view_id, d.obj_id, d.distribution.bbox, d.score)
            for d in problem.detections
            if d.distribution is not None and d.distribution.bbox is not None
        ]
    by_view: dict[int, list[tuple[int, Sequence[float], float]]] = {}
    for view_id, obj_id, bbox, score in boxes:
        by_view.setdefault(int(view_id), []).append((int(obj_id), bbox, float(score)))
    for view_id, items in by_view.items():
        if view_id not in views:
            continue
        rec.log(
            f"{world}/cameras/view_{view_id:06d}/pinhole/boxes",
            rr.Boxes2D(
                array=np.array([b for _, b, _ in items], dtype=np.float32).reshape(-1, 4),
                array_format=rr.Box2DFormat.XYWH,
                colors=[label_color(o) for o, _, _ in items],
                labels=[f"obj {o} ({sc:.2f})" for o, _, sc in items],
                # On hover only: drawn, the labels of a view's boxes covered its image (the colour
                # already says the label).
                show_labels=False,
            ),
            static=True,
        )

    if options.log_samples:
        for det in problem.detections:
            if det.view_id not in views:
                continue
            path = f"{world}/cameras/view_{det.view_id:06d}/detections/det_{det.index:05d}"
            color = label_color(det.obj_id)
            means = np.array([c.T_cam_obj[:3, 3] for c in det.components])
            rec.log(
                f"{path}/components",
                rr.Points3D(
                    means,
                    colors=np.tile(color, (len(means), 1)),
                    radii=0.006,
                    labels=[f"obj {det.obj_id} w={c.weight:.2f}" for c in det.components],
                    # Shown on hover: drawn, one label per component of every detection buried the
                    # scene's objects (a headless screenshot of the web viewer).
                    show_labels=False,
                ),
                static=True,
            )
            if det.distribution is not None:
                dist = det.distribution
                order = np.argsort(-dist.log_weights)[: options.max_samples]
                w = dist.weights[order]
                rec.log(
                    f"{path}/samples",
                    rr.Points3D(
                        np.asarray(dist.samples[order, :3, 3], dtype=np.float32),
                        colors=np.tile(color, (len(order), 1)),
                        # Small: the samples of every detection around an object buried its mesh at 1-5 mm.
                        radii=(0.0005 + 0.002 * w / max(float(w.max()), 1e-12)).astype(np.float32),
                    ),
                    static=True,
                )

    for est in estimate.objects:
        obj = f"{world}/objects/obj_{est.object_index:04d}"
        color = label_color(est.obj_id)
        model = models.get(est.obj_id)
        if model is not None:
            rec.log(f"{obj}/mesh", _mesh_archetype(model, color), static=True)
            half = 0.5 * np.asarray(model.bbox_size, dtype=np.float64)
            center = np.asarray(model.bbox_min, dtype=np.float64) + half
        else:
            half, center = np.full(3, 0.02), np.zeros(3)
        ellipsoid = None
        label = f"obj {est.obj_id} #{est.object_index} ({est.score:.2f})"
        # Which views the fused pose stands for (the support policy): said on the drawn label.
        label += f" views {list(est.supporting_views)}" if est.fused else " not fused: views keep their own"
        if est.covariance is not None:
            halves, quat, mag = visible_ellipsoid(
                np.asarray(est.covariance)[3:, 3:], options.ellipsoid_sigma, options.ellipsoid_min_size
            )
            level = f"{options.ellipsoid_sigma:g}σ translation" + (f" ×{mag}" if mag > 1 else "")
            ellipsoid = (halves, quat, level)
            # The σ level (and the magnification) is stated in the label that is drawn: the box's.
            label += f" {options.ellipsoid_sigma:g}σ" + (f" ×{mag}" if mag > 1 else "")
        rec.log(
            f"{obj}/box",
            rr.Boxes3D(centers=[center], half_sizes=[half], colors=[color], labels=[label]),
            static=True,
        )
        if ellipsoid is not None:
            halves, quat, level = ellipsoid
            rec.log(
                f"{obj}/covariance",
                rr.Ellipsoids3D(
                    half_sizes=[halves],
                    quaternions=[rr.Quaternion(xyzw=quat)],
                    colors=[color],
                    labels=[level],
                    # A wireframe: a solid ellipsoid magnified past the object's size hid its mesh.
                    fill_mode=rr.components.FillMode.MajorWireframe,
                    show_labels=False,
                ),
                static=True,
            )

    for k, (obj_id, T) in enumerate(ground_truth or ()):
        gt = f"{world}/ground_truth/gt_{k:04d}"
        _log_transform(rec, gt, T)
        model = models.get(obj_id)
        if model is not None:
            half = 0.5 * np.asarray(model.bbox_size, dtype=np.float64)
            center = np.asarray(model.bbox_min, dtype=np.float64) + half
        else:
            half, center = np.full(3, 0.02), np.zeros(3)
        rec.log(
            f"{gt}/box",
            # Grey and unlabelled in the view (the label shows on hover): a drawn label per instance
            # beside each estimate's doubled the labels over the objects.
            rr.Boxes3D(
                centers=[center],
                half_sizes=[half],
                colors=[[160, 160, 160]],
                labels=[f"GT obj {obj_id}"],
                show_labels=False,
            ),
            static=True,
        )

    history = list(estimate.history)
    for step in history:
        rec.set_time(TIMELINE, sequence=int(step.iteration))
        for k, T in enumerate(step.T_world_obj):
            if k < len(estimate.objects):
                _log_transform(rec, f"{world}/objects/obj_{estimate.objects[k].object_index:04d}", T)
        for view_id, T in step.T_world_cam:
            _log_transform(rec, f"{world}/cameras/view_{int(view_id):06d}", T)
        rec.log(f"{root}/error", rr.Scalars(float(step.error)))
    # The final state always goes last, so the end of the timeline is the estimate itself.
    rec.set_time(TIMELINE, sequence=(max((s.iteration for s in history), default=-1) + 1))
    for est in estimate.objects:
        _log_transform(rec, f"{world}/objects/obj_{est.object_index:04d}", est.T_world_obj)
    for cam_est in estimate.cameras:
        _log_transform(rec, f"{world}/cameras/view_{cam_est.view_id:06d}", cam_est.T_world_cam)
    rec.reset_time()
    rec.log(
        f"{root}/summary",
        rr.TextDocument(_summary_markdown(estimate), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    return notes


def _summary_markdown(estimate: SceneEstimate) -> str:
    lines = [
        f"# Scene {estimate.scene_id} ({estimate.method})",
        "",
        "| object | label | score | detections | fused | supporting views | dissenting views |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for o in estimate.objects:
        lines.append(
            f"| {o.object_index} | {o.obj_id} | {o.score:.3f} | {len(o.support)} | "
            f"{'yes' if o.fused else 'no'} | {list(o.supporting_views)} | {list(o.dissenting_views)} |"
        )
    lines += ["", f"view groups: {[list(g) for g in estimate.view_groups]}"]
    if estimate.skipped_views:
        lines.append(f"skipped views (no detections): {list(estimate.skipped_views)}")
    return "\n".join(lines)


def _scene_eye(estimate: SceneEstimate) -> rrb.EyeControls3D | None:
    """The 3D view's starting eye: behind the first camera and above it, on the line from the objects'
    centroid through that camera (``EYE_BACK`` times its distance, lifted by ``EYE_LIFT`` times it along
    the camera's up), looking at the centroid with that camera's up. The camera's frustum then lies
    between the eye and the objects, in view, and the objects still fill a good part of it.

    The viewer's own framing takes in every camera frustum, and the objects (a few cm each, a metre
    away) end up a small cluster in the middle of the view (a headless screenshot of the web viewer);
    an eye inside the first camera's frustum hid every camera.
    """
    objs = [np.asarray(o.T_world_obj, dtype=np.float64)[:3, 3] for o in estimate.objects]
    if not estimate.cameras or not objs:
        return None
    T = np.asarray(min(estimate.cameras, key=lambda c: c.view_id).T_world_cam, dtype=np.float64)
    target = np.mean(objs, axis=0)
    distance = float(np.linalg.norm(T[:3, 3] - target))
    if distance < 1e-6:
        return None
    up = -T[:3, 1]  # camera frames are RDF: the camera's y axis points down its image
    eye = target + EYE_BACK * (T[:3, 3] - target) + EYE_LIFT * distance * up
    return rrb.EyeControls3D(position=eye, look_target=target, eye_up=up)


def scene_blueprint(
    scenes: Sequence[tuple[SceneProblem, SceneEstimate]], timeline: str = TIMELINE
) -> rrb.Blueprint:
    """One tab per scene: its 3D view beside a grid of its cameras' image views; the time panel opens
    on ``timeline`` (a live recording's is the view timeline)."""
    tabs = []
    for problem, estimate in scenes:
        root = scene_root(problem.scene_id)
        images = [
            rrb.Spatial2DView(
                origin=f"/{root}/world/cameras/view_{v.view_id:06d}/pinhole", name=f"view {v.view_id}"
            )
            for v in problem.views
        ]
        tabs.append(
            rrb.Horizontal(
                rrb.Spatial3DView(
                    origin=f"/{root}/world",
                    name=f"scene {problem.scene_id}",
                    eye_controls=_scene_eye(estimate),
                ),
                rrb.Grid(*images, name=f"scene {problem.scene_id} images") if images else rrb.Grid(),
                column_shares=[3, 2],
                name=f"scene {problem.scene_id}",
            )
        )
    # The time panel opens on the solver timeline: every pose is logged on it (per solver step), so
    # on any other timeline (the viewer picks log_time first) objects and cameras sit at the origin.
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=timeline), collapse_panels=False)


def ground_truth_in_estimate_frame(scene: Scene, estimate: SceneEstimate) -> list[tuple[int, np.ndarray]]:
    """The dataset's objects, (obj_id, T_world_obj), moved into the estimate's world frame.

    The frames are tied at the first view of the first view group that has a camera pose in the
    dataset (known cameras: the same frame; unknown: the gauge). Instances are collected over the
    images with a camera pose and merged when they coincide (within 1 cm), as in a static scene.
    Empty when the dataset has no camera poses or no ground truth.
    """
    cams = {c.view_id: c.T_world_cam for c in estimate.cameras}
    tie = None
    for group in estimate.view_groups[:1]:
        for v in group:
            rec = scene.images.get(v)
            if v in cams and rec is not None and rec.camera.T_world_cam is not None:
                tie = cams[v] @ invert_pose(rec.camera.T_world_cam)
                break
    if tie is None:
        return []
    out: list[tuple[int, np.ndarray]] = []
    for im_id in sorted(scene.images):
        rec = scene.images[im_id]
        if rec.camera.T_world_cam is None:
            continue
        for g in rec.gt:
            T = tie @ rec.camera.T_world_cam @ g.T_cam_obj
            if not any(o == g.obj_id and np.linalg.norm(T[:3, 3] - U[:3, 3]) < 0.01 for o, U in out):
                out.append((int(g.obj_id), T))
    return out


def save_scenes_rrd(
    path: str | Path,
    scenes: Sequence[tuple[SceneProblem, SceneEstimate]],
    *,
    models: Mapping[int, ObjectModel] | None = None,
    options: VizOptions | None = None,
    recording_id: str | None = None,
    ground_truth: Mapping[int, Sequence[tuple[int, np.ndarray]]] | None = None,
    notes: list[str] | None = None,
    boxes: Mapping[int, Sequence[tuple[int, int, Sequence[float], float]]] | None = None,
) -> Path:
    """Log every (problem, estimate) pair into one ``.rrd`` file with its blueprint, written atomically.

    recording_id: None gives a fresh random id per call (a run never merges into another in an open
    viewer). ground_truth: scene_id -> (obj_id, T_world_obj) in the estimate's frame. notes: if
    given, receives what could not be logged (missing image files). boxes: scene_id -> the 2D
    detections (``log_scene``), e.g. a detector's boxes, those without a pose included.
    """
    options = options or VizOptions()
    path = Path(path)
    recording_id = recording_id or uuid.uuid4().hex
    # Built in memory and written by this process: rerun's own file sink can hang (ignoring SIGINT)
    # when the disk fills up; here a full disk is a plain OSError naming ``path``.
    rec = rr.RecordingStream(options.app_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    memory = rec.memory_recording()
    # Active, not only the default: a viewer that already shows this app keeps its active layout and
    # would lay out the new scenes by its heuristics (one 3D view holding every scene, the boxes apart
    # from their image), as a headless screenshot of the web viewer showed.
    rec.send_blueprint(scene_blueprint(scenes), make_active=True, make_default=True)
    for problem, estimate in scenes:
        gt = None if ground_truth is None else ground_truth.get(problem.scene_id)
        bx = None if boxes is None else boxes.get(problem.scene_id, [])
        got = log_scene(rec, problem, estimate, models=models, options=options, ground_truth=gt, boxes=bx)
        if notes is not None:
            notes.extend(got)
    rec.flush()
    data = memory.drain_as_bytes()
    rec.disconnect()
    atomic_write_bytes(path, data)
    return path
