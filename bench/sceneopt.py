"""sceneopt benchmark: accuracy of the multi-view methods against single-view, and solver scaling.

    .venv/bin/python bench/sceneopt.py [--scenes 6] [--width 640 --height 480] [--dataset DIR]
        [--scenarios independent,view-dependent]
        [--methods robust-gaussian,max,max-sum,hybrid] [--cameras known,unknown]
        [--scaling-views 25,50,100,200] [--scaling-objects 20] [--skip-accuracy] [--skip-scaling]
        [--pipeline-views 10,20,40,80] [--skip-pipeline-scaling]

Accuracy (one run, side by side): a synthetic multi-view test split (5 views, 5-10 demo objects per
scene, rendered by ``eprogdr.synth``) and two scenarios of simulated distributions on it:

- ``independent``: the simulator's "ambiguous" error model (30 % of detections weight a wrong mode
  highest, independently per view; 10 % outlier detections). A wrong top mode in one view is
  outvoted by the other views' right ones, so a good front-end makes robust-gaussian tie with
  max-sum here: the check is that max-sum loses nothing (≥ robust-gaussian − 0.02), the honest tie.
- ``view-dependent``: every instance is clear from one view only (its most visible one: one mode)
  and ambiguous from all the others, where the wrong mode (the object's most confusable transform,
  the same in every view) is slightly favoured (weight 0.55-0.6); 10 % outlier detections. The top
  components now outvote the right pose, which only the mixtures keep: the check is max-sum AR ≥
  robust-gaussian AR + 0.05 (and ≥ cosypose-like AR + 0.05).

For best-single-view (each detection's mode, in its own image) and every method x camera mode, per
scenario, prints the BOP19 AR (with its VSD/MSSD/MSPD parts, by ``eprogdr.metrics``), the fraction of
targets with MSSD < 0.1 d, the median camera errors after aligning each view group to the ground truth
(unknown cameras) and the time per scene (front-end + solve + re-association), then checks the
targets: the scenario's check above, max-sum AR ≥ best-single-view AR + 0.10 in both, camera medians
< 1° and < 1 cm. Two robust-gaussian baselines: "cosypose-like" (association, RANSAC and
initialisation on each detection's top component only, no re-association: CosyPose's pipeline with a
Cauchy kernel) and "robust-gaussian" (this project's front-end over all components, top component +
Cauchy in the solve).

Scaling: synthetic SceneProblems built directly (no rendering): V views x O objects, every object in
every view, 4 components per detection (one right, 30 % with a wrong one weighted highest) plus the
outlier component, unknown cameras started 1.7 cm / 1.7° off and objects 1.7 cm / 1° (the RMS of
1 cm / 1° per axis, in random directions but with the same norm for every pose, so that the
per-detection difficulty, not only its mean, is the same at every size). Prints the max-sum
solve time per size, the LM iterations, the worst camera's rotation error against the ground
truth (a solve that ends in a wrong minimum is not a valid timing), the ratio for each doubling
of the detections (target ≤ 2.3, on wall time; the process CPU time is shown beside it because the
machine is shared) and whether 100 x 20 is ≤ 2 s. Times are the best of ``--repeats`` runs, the
repeats interleaved over the sizes.

Camera-mode scaling (``--pipeline-views``): one rendered scene of V ring views x 8 objects
(``--pipeline-width`` x ``--pipeline-height``, ambiguous distributions) per size, timed end to end
(front-end + max-sum solve + re-association) with known and with unknown cameras, with AR of both.
Unknown cameras add pairwise RANSAC and the spanning-tree initialisation; the checks are the
issue-10 targets: unknown ≤ 4 x known at 40 views, and the unknown time ratio per doubling of the
views ≤ 2.5.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

# This script is named like the package: drop its own folder from sys.path so that
# ``import sceneopt`` below finds the package, not this file.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from eprogdr.bop.dataset import BopDataset  # noqa: E402
from eprogdr.bop.results import PoseEstimate  # noqa: E402
from eprogdr.distribution import DetectionDistribution  # noqa: E402
from eprogdr.geometry import (  # noqa: E402
    bbox_corners,  # noqa: E402
    invert_pose,
    look_at,
    make_pose,
    rotation_angle,
    se3_exp,
    so3_exp,
)
from eprogdr.metrics.evaluate import evaluate  # noqa: E402
from eprogdr.simulate import Simulator, SimulatorConfig, simulate_distributions  # noqa: E402
from eprogdr.synth import SynthConfig, generate_dataset  # noqa: E402
from sceneopt.frontend.initialization import align_to_priors  # noqa: E402
from sceneopt.graph.solver import SceneSolverOptions, solve_scene  # noqa: E402
from sceneopt.outputs.export import scene_to_pose_estimates  # noqa: E402
from sceneopt.pipeline import PipelineOptions, build_problems, optimize_scenes  # noqa: E402
from sceneopt.problem import MixtureComponent, ObjectHypothesis, SceneDetection, SceneProblem, View  # noqa: E402

console = Console(width=190)

TARGET_GAIN_VS_ROBUST = 0.05  # view-dependent scenario
TARGET_TIE_TOLERANCE = 0.02  # independent scenario: max-sum may not lose more than this
SCENARIOS = ("independent", "view-dependent")
# The wrong mode's weight in a view-dependent instance's ambiguous views: slightly favoured.
VIEW_DEPENDENT_WRONG_WEIGHT = (0.55, 0.6)
TARGET_GAIN_VS_SINGLE = 0.10
TARGET_CAM_DEG = 1.0
TARGET_CAM_M = 0.01
TARGET_SCALING_S = 2.0
TARGET_DOUBLING = 2.3
TARGET_UNKNOWN_VS_KNOWN = 4.0  # at TARGET_UNKNOWN_VIEWS views
TARGET_UNKNOWN_VIEWS = 40
TARGET_UNKNOWN_DOUBLING = 2.5


# ----------------------------------------------------------------------------- accuracy


def _mssd_01(scores) -> float:
    th = list(scores.thresholds.mssd)
    i = min(range(len(th)), key=lambda k: abs(th[k] - 0.1))
    return float(scores.overall.recall_mssd[i])


def _camera_errors(solved, ds: BopDataset) -> tuple[list[float], list[float], int]:
    """Rotation (deg) and translation (m) errors of every camera in a view group of >= 2 views,
    after the rigid alignment of the group to the ground truth; and the number of such cameras."""
    rot, trans = [], []
    for s in solved:
        scene = ds.scene("test", s.estimate.scene_id)
        est = {c.view_id: c.T_world_cam for c in s.estimate.cameras}
        for g in s.estimate.view_groups:
            if len(g) < 2:
                continue
            gt = {v: scene.images[v].camera.T_world_cam for v in g}
            A = align_to_priors({v: est[v] for v in g}, gt)
            for v in g:
                E = invert_pose(gt[v]) @ A @ est[v]
                rot.append(math.degrees(float(rotation_angle(E[:3, :3]))))
                trans.append(float(np.linalg.norm(E[:3, 3])))
    return rot, trans, len(rot)


def _instance_ids(records) -> list[list[int]]:
    """An instance id per ground-truth entry of each record of a static scene, the same from every
    view: entries of one label whose world positions agree within 5 mm (float error between the
    cameras' compositions; the instances of a scene never stand that close) are one instance."""
    seen: list[tuple[int, np.ndarray]] = []
    out = []
    for rec in records:
        ids = []
        for g in rec.gt:
            t = (rec.camera.T_world_cam @ g.T_cam_obj)[:3, 3]
            i = next(
                (k for k, (o, u) in enumerate(seen) if o == g.obj_id and np.linalg.norm(u - t) < 5e-3), None
            )
            if i is None:
                seen.append((g.obj_id, t))
                i = len(seen) - 1
            ids.append(i)
        out.append(ids)
    return out


def view_dependent_distributions(ds: BopDataset, split: str, seed: int = 0) -> list[DetectionDistribution]:
    """The view-dependent scenario: each instance is clear (one mode) in its most visible view and
    ambiguous in every other view where it is visible, with its most confusable wrong mode weighted
    ``VIEW_DEPENDENT_WRONG_WEIGHT``; 10 % outlier detections, drawn with the ambiguous views.

    Built from the simulator, image by image: the image's ground truth is split into the instances
    clear in this view and the rest, and each part goes through a simulator of its error model."""
    base = SimulatorConfig.preset("ambiguous")
    clear_cfg = dataclasses.replace(base, wrong_mode_prob=0.0, wrong_mode_highest_prob=0.0, outlier_prob=0.0)
    ambiguous_cfg = dataclasses.replace(
        base,
        wrong_mode_prob=1.0,
        wrong_mode_highest_prob=1.0,
        major_weight_range=VIEW_DEPENDENT_WRONG_WEIGHT,
    )
    models = ds.models()
    # Different seeds: the two simulators draw from generators seeded by (seed, scene, image).
    clear_src = Simulator(models, clear_cfg, seed=seed, image_size=ds.image_size)
    ambiguous_src = Simulator(models, ambiguous_cfg, seed=seed + 1, image_size=ds.image_size)
    out: list[DetectionDistribution] = []
    for sid in ds.scene_ids(split):
        scene = ds.scene(split, sid)
        records = [scene.images[i] for i in sorted(scene.images)]
        ids = _instance_ids(records)
        # The clear view of each instance: where it is most visible (ties: the first view).
        best: dict[int, tuple[float, int]] = {}
        for rec, rec_ids in zip(records, ids, strict=True):
            for g, i in zip(rec.gt, rec_ids, strict=True):
                if g.info is None:
                    raise SystemExit(f"scene {sid} im {rec.im_id}: the scenario needs scene_gt_info.json")
                if g.info.visib_fract > best.get(i, (-1.0, -1))[0]:
                    best[i] = (g.info.visib_fract, rec.im_id)
        for rec, rec_ids in zip(records, ids, strict=True):
            clear = tuple(g for g, i in zip(rec.gt, rec_ids, strict=True) if best[i][1] == rec.im_id)
            rest = tuple(g for g, i in zip(rec.gt, rec_ids, strict=True) if best[i][1] != rec.im_id)
            for src, gt in ((clear_src, clear), (ambiguous_src, rest)):
                if gt:
                    out.extend(src.distributions_for_image(dataclasses.replace(rec, gt=gt), None))
    return out


def accuracy(args) -> list[dict]:
    root = Path(args.dataset) if args.dataset else Path(tempfile.mkdtemp(prefix="bench_sceneopt_"))
    cfg = SynthConfig(
        split="test",
        n_scenes=args.scenes,
        views=5,
        width=args.width,
        height=args.height,
        seed=args.seed,
        objects_per_scene=(5, 10),
        workers=args.workers,
    )
    t0 = time.perf_counter()
    generate_dataset(root, cfg, show_progress=True)
    console.print(
        f"dataset: {root} ({args.scenes} scenes x 5 views, {args.width}x{args.height}, "
        f"{time.perf_counter() - t0:.1f} s)"
    )
    ds = BopDataset(root)
    rows = []
    for scenario in args.scenarios.split(","):
        if scenario not in SCENARIOS:
            raise SystemExit(f"unknown scenario {scenario!r}; expected some of {', '.join(SCENARIOS)}")
        t0 = time.perf_counter()
        if scenario == "independent":
            dets = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=args.seed)
        else:
            dets = view_dependent_distributions(ds, "test", seed=args.seed)
        console.print(f"{scenario}: simulated {len(dets)} distributions in {time.perf_counter() - t0:.1f} s")
        rows += [{"scenario": scenario, **r} for r in _accuracy_rows(ds, dets, args, scenario)]
    return rows


def _accuracy_rows(ds: BopDataset, dets: list[DetectionDistribution], args, scenario: str) -> list[dict]:
    rows = []
    single = [
        PoseEstimate(d.scene_id, d.im_id, d.distribution.obj_id, d.distribution.score, d.distribution.mode)
        for d in dets
    ]
    sc = evaluate(ds, "test", single, progress=False)
    rows.append(
        {
            "method": "best-single-view",
            "cameras": "-",
            "scores": sc,
            "mssd01": _mssd_01(sc),
            "rot": [],
            "trans": [],
            "n_cams": 0,
            "time": float("nan"),
            "n_objects": len(dets),
        }
    )
    console.print(f"{scenario} best-single-view: AR {sc.overall.ar:.4f}")
    cosy = PipelineOptions(front_end="top", reassociate=False)
    for cams in args.cameras.split(","):
        built = {}
        for front, opts in (("all", PipelineOptions()), ("top", cosy)):
            t0 = time.perf_counter()
            problems, reports = build_problems(ds, "test", dets, cameras=cams, options=opts)
            built[front] = (problems, reports, (time.perf_counter() - t0) / max(1, len(problems)), opts)
        runs = [("cosypose-like", "robust-gaussian", "top")] + [
            (m, m, "all") for m in args.methods.split(",")
        ]
        for label, method, front in runs:
            problems, reports, t_build, opts = built[front]
            t0 = time.perf_counter()
            solved = optimize_scenes(problems, reports, method=method, options=opts)
            t_solve = (time.perf_counter() - t0) / max(1, len(problems))
            est = [e for s in solved for e in scene_to_pose_estimates(s.estimate, s.problem)]
            sc = evaluate(ds, "test", est, progress=False)
            rot, trans, n_cams = _camera_errors(solved, ds) if cams == "unknown" else ([], [], 0)
            rows.append(
                {
                    "method": label,
                    "cameras": cams,
                    "scores": sc,
                    "mssd01": _mssd_01(sc),
                    "rot": rot,
                    "trans": trans,
                    "n_cams": n_cams,
                    "time": t_build + t_solve,
                    "n_objects": sum(len(s.estimate.objects) for s in solved),
                }
            )
            console.print(
                f"{scenario} {label} ({cams}): AR {sc.overall.ar:.4f}, {t_build + t_solve:.2f} s/scene"
            )
    return rows


def print_accuracy(rows: list[dict], n_cams_total: int) -> None:
    table = Table(
        title="sceneopt accuracy. independent: the 'ambiguous' error model (30 % wrong mode highest, "
        "per view; 10 % outliers); view-dependent: each instance clear in one view, the wrong mode "
        "slightly favoured in the others (10 % outliers)"
    )
    for col in (
        "scenario",
        "method",
        "cameras",
        "AR",
        "AR_VSD",
        "AR_MSSD",
        "AR_MSPD",
        "MSSD<0.1d",
        "cam rot med (°)",
        "cam trans med (cm)",
        "linked cams",
        "objects",
        "time/scene (s)",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        o = r["scores"].overall
        med_r = f"{statistics.median(r['rot']):.3f}" if r["rot"] else "-"
        med_t = f"{100 * statistics.median(r['trans']):.3f}" if r["trans"] else "-"
        linked = f"{r['n_cams']}/{n_cams_total}" if r["cameras"] == "unknown" else "-"
        tm = "-" if math.isnan(r["time"]) else f"{r['time']:.2f}"
        table.add_row(
            r["scenario"],
            r["method"],
            r["cameras"],
            f"{o.ar:.4f}",
            f"{o.ar_vsd:.4f}",
            f"{o.ar_mssd:.4f}",
            f"{o.ar_mspd:.4f}",
            f"{r['mssd01']:.4f}",
            med_r,
            med_t,
            linked,
            str(r["n_objects"]),
            tm,
        )
    console.print(table)
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        _print_checks(scenario, [r for r in rows if r["scenario"] == scenario])


def _print_checks(scenario: str, rows: list[dict]) -> None:
    """The scenario's targets: independent flips tie (max-sum loses at most TARGET_TIE_TOLERANCE to
    either robust-gaussian baseline), view-dependent ambiguity is where max-sum must gain
    TARGET_GAIN_VS_ROBUST; both must gain TARGET_GAIN_VS_SINGLE over the best single view."""
    single = next(r for r in rows if r["method"] == "best-single-view")["scores"].overall.ar
    for cams in sorted({r["cameras"] for r in rows} - {"-"}):
        by = {r["method"]: r for r in rows if r["cameras"] == cams}
        if "max-sum" not in by:
            continue
        ms = by["max-sum"]["scores"].overall.ar
        checks = []
        for base in ("cosypose-like", "robust-gaussian"):
            if base in by:
                gain = ms - by[base]["scores"].overall.ar
                if scenario == "independent":
                    checks.append(
                        (
                            f"max-sum AR - {base} AR >= -{TARGET_TIE_TOLERANCE} (tie)",
                            gain,
                            -TARGET_TIE_TOLERANCE,
                        )
                    )
                else:
                    checks.append(
                        (f"max-sum AR - {base} AR >= {TARGET_GAIN_VS_ROBUST}", gain, TARGET_GAIN_VS_ROBUST)
                    )
        checks.append(
            (
                f"max-sum AR - best-single-view AR >= {TARGET_GAIN_VS_SINGLE}",
                ms - single,
                TARGET_GAIN_VS_SINGLE,
            )
        )
        for text, value, target in checks:
            ok = value >= target
            console.print(
                f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] ({scenario}, {cams} cameras) "
                f"{text}: {value:+.4f} (gap {value - target:+.4f})"
            )
        r = by["max-sum"]
        if cams == "unknown" and r["rot"]:
            mr, mt = statistics.median(r["rot"]), statistics.median(r["trans"])
            for text, value, target in (
                ("camera median rotation error < 1°", mr, TARGET_CAM_DEG),
                ("camera median translation error < 1 cm", mt, TARGET_CAM_M),
            ):
                ok = value < target
                unit = "°" if target == TARGET_CAM_DEG else " m"
                console.print(
                    f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] ({scenario}, max-sum) "
                    f"{text}: {value:.4f}{unit}"
                )


# ----------------------------------------------------------------------------- scaling


def _fixed_norm_offset(rng: np.random.Generator, rot: float, trans: float) -> np.ndarray:
    """A tangent offset [ω, v] with ‖ω‖ = √3·rot and ‖v‖ = √3·trans (the RMS norms of N(0, rot²) and
    N(0, trans²) per axis) in a random direction. Every camera and object starts exactly this far
    from the truth, so the per-detection difficulty is the same at every size: with i.i.d. Gaussian
    offsets the worst of V cameras starts further out as V grows (≈ 2.8° of 24 cameras, ≈ 3.6° of
    199), and the LM iteration count follows the worst camera, not the typical detection."""
    w, v = rng.normal(size=3), rng.normal(size=3)
    return np.r_[math.sqrt(3) * rot * w / np.linalg.norm(w), math.sqrt(3) * trans * v / np.linalg.norm(v)]


def scaling_problem(
    n_views: int, n_objects: int, seed: int = 0
) -> tuple[SceneProblem, dict[int, np.ndarray]]:
    """A synthetic unknown-camera SceneProblem (every object in every view, 4 components each)."""
    rng = np.random.default_rng(seed)
    size = np.array([0.10, 0.07, 0.05])
    corners = bbox_corners(-size / 2, size)
    T_wo = [
        make_pose(so3_exp(rng.uniform(-math.pi, math.pi, 3)), rng.uniform(-0.3, 0.3, 3))
        for _ in range(n_objects)
    ]
    golden = math.pi * (3 - math.sqrt(5))
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    views, T_wc = [], {}
    for v in range(n_views):
        z = 0.2 + 0.7 * (v + 0.5) / n_views  # upper hemisphere (spiral), radius 1.2 m
        r = math.sqrt(1 - z * z)
        eye = 1.2 * np.array([r * math.cos(golden * v), r * math.sin(golden * v), z])
        T_wc[v] = look_at(eye, np.zeros(3))
        views.append(View(view_id=v, K=K, width=640, height=480))
    cov = np.diag([0.02**2] * 3 + [0.005**2] * 3)
    out_cov = np.diag([0.5**2] * 3 + [0.2**2] * 3)
    flips = [
        make_pose(so3_exp(np.array(a) * math.pi), np.zeros(3)) for a in ([0, 0, 1], [1, 0, 0], [0, 1, 0])
    ]
    dets, objects = [], []
    for o in range(n_objects):
        members = []
        for v in range(n_views):
            T_true = invert_pose(T_wc[v]) @ T_wo[o]
            right = T_true @ se3_exp(rng.multivariate_normal(np.zeros(6), cov))
            poses = [right] + [right @ F for F in flips]
            w = np.array([0.6, 0.2, 0.1, 0.1]) * 0.95
            if rng.random() < 0.3:
                w[[0, 1]] = w[[1, 0]]
            order = np.argsort(-w)
            comps = tuple(MixtureComponent(poses[k], cov, float(w[k])) for k in order)
            dets.append(SceneDetection(len(dets), v, 1, 0.9, comps, 0.05, out_cov))
            members.append(len(dets) - 1)
        objects.append(
            ObjectHypothesis(1, tuple(members), T_wo[o] @ se3_exp(_fixed_norm_offset(rng, 0.01, 0.01)))
        )
    T_init = {
        v: T_wc[v] @ se3_exp(_fixed_norm_offset(rng, math.radians(1), 0.01)) if v else T_wc[v]
        for v in range(n_views)
    }
    problem = SceneProblem(
        scene_id=0,
        views=tuple(views),
        detections=tuple(dets),
        objects=tuple(objects),
        T_world_cam_init=T_init,
        view_groups=(tuple(range(n_views)),),
        symmetries={1: np.eye(4)[None]},
        corners={1: corners},
        cameras_known=False,
    )
    return problem, T_wc


def scaling(args) -> list[dict]:
    sizes = [int(x) for x in args.scaling_views.split(",")]
    problems = {v: scaling_problem(v, args.scaling_objects, seed=args.seed) for v in sizes}
    configs = (
        ("solve", SceneSolverOptions(compute_covariances=False, record_iterations=False)),
        ("solve + marginals", SceneSolverOptions()),
    )
    best = {(v, label): (math.inf, math.inf) for v in sizes for label, _ in configs}
    # Repeats interleave the sizes, so a burst of load from another process on this shared machine
    # spreads over all sizes instead of inflating every repeat of one size (best of --repeats).
    for _ in range(args.repeats):
        for v in sizes:
            for label, opts in configs:
                t0, c0 = time.perf_counter(), time.process_time()
                solve_scene(problems[v][0], method="max-sum", options=opts)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                old = best[(v, label)]
                best[(v, label)] = (min(old[0], wall), min(old[1], cpu))
    rows = []
    for v in sizes:
        problem, T_wc = problems[v]
        est = solve_scene(problem, method="max-sum", options=SceneSolverOptions())
        # A solve that converged to a wrong minimum (cameras thrown into their outliers' basin)
        # is not a valid timing: report the worst camera against the ground truth.
        cam_err = max(
            math.degrees(float(rotation_angle((invert_pose(T_wc[c.view_id]) @ c.T_world_cam)[:3, :3])))
            for c in est.cameras
        )
        rows.append(
            {
                "views": v,
                "objects": args.scaling_objects,
                "cam_err": cam_err,
                "detections": len(problem.detections),
                "components": sum(len(d.components) for d in problem.detections),
                **{label: best[(v, label)][0] for label, _ in configs},
                "solve cpu": best[(v, "solve")][1],
                "error": est.final_error,
                # Every iteration is recorded (default options): history = initial + iterations.
                "iterations": max(0, len(est.history) - 1),
            }
        )
        console.print(f"{v} views: { {k: round(x[0], 3) for k, x in best.items() if k[0] == v} }")
    return rows


def print_scaling(rows: list[dict]) -> None:
    table = Table(title="max-sum scaling (unknown cameras, 4 components + outlier per detection)")
    for col in (
        "views",
        "objects",
        "detections",
        "components",
        "LM iterations",
        "ms / iteration",
        "solve (s)",
        "ratio",
        "solve cpu (s)",
        "ratio  ",
        "solve + marginals (s)",
        "ratio ",
        "worst cam err (°)",
    ):
        table.add_column(col, justify="right")
    prev = None
    for r in rows:
        ratio = "-" if prev is None else f"{r['solve'] / prev['solve']:.2f}"
        ratio_m = "-" if prev is None else f"{r['solve + marginals'] / prev['solve + marginals']:.2f}"
        ratio_c = "-" if prev is None else f"{r['solve cpu'] / prev['solve cpu']:.2f}"
        table.add_row(
            str(r["views"]),
            str(r["objects"]),
            str(r["detections"]),
            str(r["components"]),
            str(r["iterations"]),
            f"{1000 * r['solve'] / max(1, r['iterations']):.1f}",
            f"{r['solve']:.3f}",
            ratio,
            f"{r['solve cpu']:.3f}",
            ratio_c,
            f"{r['solve + marginals']:.3f}",
            ratio_m,
            f"{r['cam_err']:.2f}",
        )
        prev = r
    console.print(table)
    at = [r for r in rows if r["detections"] == 2000]
    if at:
        for key in ("solve", "solve + marginals"):
            ok = at[0][key] <= TARGET_SCALING_S
            console.print(
                f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] 100 views x 20 objects ({key}) "
                f"<= {TARGET_SCALING_S} s: {at[0][key]:.3f} s"
            )
    for key in ("solve", "solve cpu", "solve + marginals"):
        ratios = [
            b[key] / a[key]
            for a, b in zip(rows, rows[1:], strict=False)
            if b["detections"] == 2 * a["detections"]
        ]
        if ratios:
            ok = max(ratios) <= TARGET_DOUBLING
            console.print(
                f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] time ratio per doubling ({key}) "
                f"<= {TARGET_DOUBLING}: max {max(ratios):.2f} ({', '.join(f'{x:.2f}' for x in ratios)})"
            )


# ----------------------------------------------------------------------------- camera-mode scaling


def pipeline_scaling(args) -> list[dict]:
    """End-to-end time and AR per view count, known vs unknown cameras (best of --repeats)."""
    with tempfile.TemporaryDirectory(prefix="bench_sceneopt_views_") as tmp:
        return [_pipeline_size(Path(tmp), int(v), args) for v in args.pipeline_views.split(",")]


def _pipeline_size(root: Path, v: int, args) -> dict:
    opts = PipelineOptions()
    cfg = SynthConfig(
        split="test",
        n_scenes=1,
        views=v,
        width=args.pipeline_width,
        height=args.pipeline_height,
        seed=args.seed,
        objects_per_scene=(8, 8),
    )
    generate_dataset(root / f"views_{v}", cfg, show_progress=False)
    ds = BopDataset(root / f"views_{v}")
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=args.seed)
    row: dict = {"views": v, "detections": len(dets)}
    for cams in ("known", "unknown"):
        best = math.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            problems, reports = build_problems(ds, "test", dets, cameras=cams, options=opts)
            solved = optimize_scenes(problems, reports, method="max-sum", options=opts)
            best = min(best, time.perf_counter() - t0)
        est = [e for s in solved for e in scene_to_pose_estimates(s.estimate, s.problem)]
        row[cams] = best
        row[f"ar {cams}"] = evaluate(ds, "test", est, progress=False).overall.ar
        row[f"groups {cams}"] = len(reports[0].view_groups)
    console.print(
        f"{v} views: known {row['known']:.2f} s (AR {row['ar known']:.4f}), "
        f"unknown {row['unknown']:.2f} s (AR {row['ar unknown']:.4f})"
    )
    return row


def print_pipeline_scaling(rows: list[dict]) -> None:
    table = Table(
        title="known vs unknown cameras: front-end + max-sum solve + re-association, one scene x 8 objects"
    )
    for col in (
        "views",
        "detections",
        "known (s)",
        "unknown (s)",
        "unknown / known",
        "doubling ratio (unknown)",
        "doubling ratio (known)",
        "AR known",
        "AR unknown",
        "view groups (unknown)",
    ):
        table.add_column(col, justify="right")
    prev = None
    doubling = []
    for r in rows:
        dbl_u = dbl_k = "-"
        if prev is not None and r["views"] == 2 * prev["views"]:
            doubling.append((r["views"], r["unknown"] / prev["unknown"]))
            dbl_u = f"{r['unknown'] / prev['unknown']:.2f}"
            dbl_k = f"{r['known'] / prev['known']:.2f}"
        table.add_row(
            str(r["views"]),
            str(r["detections"]),
            f"{r['known']:.2f}",
            f"{r['unknown']:.2f}",
            f"{r['unknown'] / r['known']:.2f}",
            dbl_u,
            dbl_k,
            f"{r['ar known']:.4f}",
            f"{r['ar unknown']:.4f}",
            str(r["groups unknown"]),
        )
        prev = r
    console.print(table)
    at = [r for r in rows if r["views"] == TARGET_UNKNOWN_VIEWS]
    if at:
        ratio = at[0]["unknown"] / at[0]["known"]
        ok = ratio <= TARGET_UNKNOWN_VS_KNOWN
        console.print(
            f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] unknown / known cameras at "
            f"{TARGET_UNKNOWN_VIEWS} views <= {TARGET_UNKNOWN_VS_KNOWN}: {ratio:.2f}"
        )
    if doubling:
        worst = max(x for _, x in doubling)
        ok = worst <= TARGET_UNKNOWN_DOUBLING
        console.print(
            f"[{'green' if ok else 'red'}]{'PASS' if ok else 'FAIL'}[/] unknown-camera time ratio per "
            f"doubling of the views <= {TARGET_UNKNOWN_DOUBLING}: max {worst:.2f} "
            f"({', '.join(f'{v // 2}->{v}: {x:.2f}' for v, x in doubling)})"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=6)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--dataset", default=None, help="Dataset folder (reused if already generated).")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--scenarios", default=",".join(SCENARIOS), help="Accuracy scenarios (independent, view-dependent)."
    )
    p.add_argument("--methods", default="robust-gaussian,max,max-sum,hybrid")
    p.add_argument("--cameras", default="known,unknown")
    p.add_argument("--scaling-views", default="25,50,100,200")
    p.add_argument("--scaling-objects", type=int, default=20)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--skip-scaling", action="store_true")
    p.add_argument("--pipeline-views", default="10,20,40,80", help="View counts of the camera-mode scaling.")
    p.add_argument("--pipeline-width", type=int, default=320)
    p.add_argument("--pipeline-height", type=int, default=240)
    p.add_argument("--skip-pipeline-scaling", action="store_true")
    args = p.parse_args()
    acc = None if args.skip_accuracy else accuracy(args)
    sca = None if args.skip_scaling else scaling(args)
    pipe = None if args.skip_pipeline_scaling else pipeline_scaling(args)
    if acc is not None:
        print_accuracy(acc, args.scenes * 5)
    if sca is not None:
        print_scaling(sca)
    if pipe is not None:
        print_pipeline_scaling(pipe)


if __name__ == "__main__":
    main()
