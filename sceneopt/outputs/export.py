"""Saving scene estimates (JSON, full fidelity) and reprojecting them into BOP results.

``scene.json`` holds every field of :class:`~sceneopt.scene.SceneEstimate` (poses, covariances,
supports with component posteriors, the solver history); floats are written with Python's
round-trip repr, so a loaded estimate is bit-identical, and NaN/None become ``null``. Writes are
atomic. ``scene_to_pose_estimates`` turns a scene into BOP rows, by the support policy's rule
(``sceneopt.frontend.support``): a fused object in every view of its group where it projects into the
image (except where its own detection dissents), ``T_cam_obj =
T_world_cam⁻¹ T_world_obj``; in a view whose detection dissents, and in every view of an object that
is not fused, the detection's own single-view estimate at its ``own_score``. ``eprogdr eval`` scores
multi-view results exactly like single-view ones.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.atomic_io import atomic_write_text
from eprogdr.bop.results import PoseEstimate
from eprogdr.errors import InputError
from eprogdr.geometry import check_pose, invert_pose
from sceneopt.problem import SceneProblem
from sceneopt.scene import CameraEstimate, DetectionSupport, ObjectEstimate, SceneEstimate, SolverStep

FORMAT = "sceneopt.scene"
FORMAT_VERSION = 2
#: Version 1 had no per-view agreement: its objects read as fused and supported by every member.
READ_VERSIONS = (1, 2)


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _mat(a: np.ndarray | None) -> list[list[float]] | None:
    return None if a is None else [[float(v) for v in row] for row in np.asarray(a, dtype=np.float64)]


def estimate_to_json(est: SceneEstimate) -> dict[str, Any]:
    """A JSON-ready dict of one scene estimate (4x4 and 6x6 matrices as nested lists, metres)."""
    return {
        "scene_id": int(est.scene_id),
        "method": est.method,
        "final_error": _num(est.final_error),
        "view_groups": [[int(v) for v in g] for g in est.view_groups],
        "skipped_views": [int(v) for v in est.skipped_views],
        "notes": [str(n) for n in est.notes],
        "objects": [
            {
                "object_index": int(o.object_index),
                "obj_id": int(o.obj_id),
                "score": _num(o.score),
                "view_group": int(o.view_group),
                "T_world_obj": _mat(o.T_world_obj),
                "covariance": _mat(o.covariance),
                "fused": bool(o.fused),
                "supporting_views": [int(v) for v in o.supporting_views],
                "dissenting_views": [int(v) for v in o.dissenting_views],
                "support": [
                    {
                        "detection_index": int(s.detection_index),
                        "view_id": int(s.view_id),
                        "component_posteriors": [float(p) for p in s.component_posteriors],
                        "selected_component": int(s.selected_component),
                        "supports": bool(s.supports),
                        "agreement": None if s.agreement is None else _num(s.agreement),
                        "own_score": None if s.own_score is None else _num(s.own_score),
                    }
                    for s in o.support
                ],
            }
            for o in est.objects
        ],
        "cameras": [
            {
                "view_id": int(c.view_id),
                "view_group": int(c.view_group),
                "T_world_cam": _mat(c.T_world_cam),
                "covariance": _mat(c.covariance),
            }
            for c in est.cameras
        ],
        "history": [
            {
                "iteration": int(h.iteration),
                "error": _num(h.error),
                "T_world_obj": [_mat(T) for T in h.T_world_obj],
                "T_world_cam": [[int(v), _mat(T)] for v, T in h.T_world_cam],
            }
            for h in est.history
        ],
    }


def save_scene_json(path: str | Path, estimates: Sequence[SceneEstimate]) -> None:
    """Write ``estimates`` to one JSON file, atomically."""
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "scenes": [estimate_to_json(e) for e in estimates],
    }
    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")


class _Reader:
    """Typed field access that names the file and the JSON path on error."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, where: str, msg: str) -> InputError:
        return InputError(msg, path=self.path, field=where)

    def get(self, obj: Any, key: str, where: str) -> Any:
        if not isinstance(obj, dict) or key not in obj:
            raise self.fail(f"{where}.{key}", "missing")
        return obj[key]

    def number(self, value: Any, where: str, allow_null: bool = False) -> float:
        if value is None and allow_null:
            return float("nan")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(where, f"expected a finite number, got {value!r}")
        return float(value)

    def integer(self, value: Any, where: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected an integer, got {value!r}")
        return value

    def matrix(
        self, value: Any, shape: tuple[int, int], where: str, allow_null: bool = False
    ) -> np.ndarray | None:
        if value is None and allow_null:
            return None
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(where, f"expected a {shape[0]}x{shape[1]} matrix of numbers") from None
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise self.fail(where, f"expected a finite {shape[0]}x{shape[1]} matrix, got shape {a.shape}")
        return a

    def pose(self, value: Any, where: str) -> np.ndarray:
        T = self.matrix(value, (4, 4), where)
        try:
            return check_pose(T, field=where)
        except InputError as e:
            raise self.fail(where, e.detail) from None

    def boolean(self, obj: Any, key: str, where: str, default: bool | None) -> bool:
        """``obj[key]`` as a bool; ``default`` when the key is absent (None: required)."""
        if default is not None and isinstance(obj, dict) and key not in obj:
            return default
        value = self.get(obj, key, where)
        if not isinstance(value, bool):
            raise self.fail(f"{where}.{key}", f"expected true or false, got {value!r}")
        return value

    def optional_number(self, obj: Any, key: str, where: str) -> float | None:
        """``obj[key]`` as a number, None when absent or null (version-1 files have none)."""
        if not isinstance(obj, dict) or obj.get(key) is None:
            return None
        return self.number(obj[key], f"{where}.{key}")

    def ints(self, value: Any, where: str) -> tuple[int, ...]:
        if not isinstance(value, list):
            raise self.fail(where, f"expected a list of integers, got {value!r}")
        return tuple(self.integer(v, f"{where}[{i}]") for i, v in enumerate(value))


def _estimate_from_json(r: _Reader, d: Any, where: str) -> SceneEstimate:
    objects = []
    for i, o in enumerate(r.get(d, "objects", where)):
        w = f"{where}.objects[{i}]"
        support = tuple(
            DetectionSupport(
                detection_index=r.integer(
                    r.get(s, "detection_index", f"{w}.support[{j}]"), f"{w}.support[{j}]"
                ),
                view_id=r.integer(r.get(s, "view_id", f"{w}.support[{j}]"), f"{w}.support[{j}].view_id"),
                component_posteriors=tuple(
                    r.number(p, f"{w}.support[{j}].component_posteriors")
                    for p in r.get(s, "component_posteriors", f"{w}.support[{j}]")
                ),
                selected_component=r.integer(
                    r.get(s, "selected_component", f"{w}.support[{j}]"),
                    f"{w}.support[{j}].selected_component",
                ),
                supports=r.boolean(s, "supports", f"{w}.support[{j}]", True),
                agreement=r.optional_number(s, "agreement", f"{w}.support[{j}]"),
                own_score=r.optional_number(s, "own_score", f"{w}.support[{j}]"),
            )
            for j, s in enumerate(r.get(o, "support", w))
        )
        objects.append(
            ObjectEstimate(
                object_index=r.integer(r.get(o, "object_index", w), f"{w}.object_index"),
                obj_id=r.integer(r.get(o, "obj_id", w), f"{w}.obj_id"),
                T_world_obj=r.pose(r.get(o, "T_world_obj", w), f"{w}.T_world_obj"),
                covariance=r.matrix(r.get(o, "covariance", w), (6, 6), f"{w}.covariance", allow_null=True),
                score=r.number(r.get(o, "score", w), f"{w}.score", allow_null=True),
                support=support,
                view_group=r.integer(r.get(o, "view_group", w), f"{w}.view_group"),
                fused=r.boolean(o, "fused", w, True),
            )
        )
    cameras = []
    for i, c in enumerate(r.get(d, "cameras", where)):
        w = f"{where}.cameras[{i}]"
        cameras.append(
            CameraEstimate(
                view_id=r.integer(r.get(c, "view_id", w), f"{w}.view_id"),
                T_world_cam=r.pose(r.get(c, "T_world_cam", w), f"{w}.T_world_cam"),
                covariance=r.matrix(r.get(c, "covariance", w), (6, 6), f"{w}.covariance", allow_null=True),
                view_group=r.integer(r.get(c, "view_group", w), f"{w}.view_group"),
            )
        )
    history = []
    for i, h in enumerate(r.get(d, "history", where)):
        w = f"{where}.history[{i}]"
        history.append(
            SolverStep(
                iteration=r.integer(r.get(h, "iteration", w), f"{w}.iteration"),
                error=r.number(r.get(h, "error", w), f"{w}.error", allow_null=True),
                T_world_obj=tuple(
                    r.pose(T, f"{w}.T_world_obj[{k}]") for k, T in enumerate(r.get(h, "T_world_obj", w))
                ),
                T_world_cam=tuple(
                    (r.integer(vt[0], f"{w}.T_world_cam[{k}]"), r.pose(vt[1], f"{w}.T_world_cam[{k}]"))
                    for k, vt in enumerate(r.get(h, "T_world_cam", w))
                ),
            )
        )
    method = r.get(d, "method", where)
    if not isinstance(method, str):
        raise r.fail(f"{where}.method", f"expected a string, got {method!r}")
    return SceneEstimate(
        scene_id=r.integer(r.get(d, "scene_id", where), f"{where}.scene_id"),
        method=method,
        objects=tuple(objects),
        cameras=tuple(cameras),
        view_groups=tuple(
            r.ints(g, f"{where}.view_groups[{k}]") for k, g in enumerate(r.get(d, "view_groups", where))
        ),
        skipped_views=r.ints(r.get(d, "skipped_views", where), f"{where}.skipped_views"),
        history=tuple(history),
        final_error=r.number(r.get(d, "final_error", where), f"{where}.final_error", allow_null=True),
        notes=tuple(str(n) for n in r.get(d, "notes", where)),
    )


def load_scene_json(path: str | Path) -> list[SceneEstimate]:
    """Read a file written by :func:`save_scene_json`; errors name the file and the JSON path."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("scene file not found", path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not a readable JSON scene file ({exc})", path=path) from None
    r = _Reader(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise r.fail("format", f"expected {FORMAT!r}")
    if doc.get("format_version") not in READ_VERSIONS:
        raise r.fail(
            "format_version",
            f"unsupported {doc.get('format_version')!r}, expected one of {list(READ_VERSIONS)}",
        )
    scenes = r.get(doc, "scenes", "")
    if not isinstance(scenes, list):
        raise r.fail("scenes", "expected a list")
    return [_estimate_from_json(r, d, f"scenes[{i}]") for i, d in enumerate(scenes)]


def projects_into_image(T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int) -> bool:
    """True if the object's origin (box centre) is in front of the camera and inside the image."""
    t = T_cam_obj[:3, 3]
    if t[2] <= 1e-6:
        return False
    u, v, _ = K @ (t / t[2])
    return -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5


def scene_to_pose_estimates(
    estimate: SceneEstimate, problem: SceneProblem, time: float = -1.0
) -> list[PoseEstimate]:
    """The BOP rows of a scene (see the module docstring).

    A fused object goes into every view of its group where it projects into the image (the views
    that did not detect it included), at the object's score (objects
    supported by more views rank higher within an image). Views that keep their own estimate
    (``DetectionSupport.keeps_own``), and every view of an object that is not fused, get the
    detection's own single-view estimate at its ``own_score``.
    time: seconds per image written in every row (BOP: the same for all rows of an image).
    """
    views = {v.view_id: v for v in problem.views}
    cams = {c.view_id: c for c in estimate.cameras}
    dets = {d.index: d for d in problem.detections}
    out = []
    for obj in estimate.objects:
        own = [s for s in obj.support if s.keeps_own or not obj.fused]
        own_views = {s.view_id for s in own}
        if obj.fused:
            group = estimate.view_groups[obj.view_group] if obj.view_group < len(estimate.view_groups) else ()
            score = obj.score if math.isfinite(obj.score) else 0.0
            for vid in sorted(group):
                if vid not in cams or vid not in views or vid in own_views:
                    continue
                view = views[vid]
                T_cam_obj = invert_pose(cams[vid].T_world_cam) @ obj.T_world_obj
                if not projects_into_image(T_cam_obj, view.K, view.width, view.height):
                    continue
                out.append(
                    PoseEstimate(problem.scene_id, vid, obj.obj_id, float(score), T_cam_obj, float(time))
                )
        for s in own:
            det = dets[s.detection_index]
            score = s.own_score if s.own_score is not None and math.isfinite(s.own_score) else det.score
            out.append(
                PoseEstimate(
                    problem.scene_id, s.view_id, det.obj_id, float(score), det.own_estimate, float(time)
                )
            )
    return out
