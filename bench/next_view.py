"""bench/next_view.py: where to take the next picture, in a closed loop on held-out scenes.

Usage: python bench/next_view.py [--source both] [--scenes 4] [--add 6] [--candidates 32] [--seed 808]
       [--estimator demo] [--detector demo] [--no-depth] [--threads 1] [--json OUT]

Held-out synthetic scenes of the demo objects (``eprogdr.synth``, a seed nothing was trained or tuned
on), each seen by 2 starting views. Views are then added one at a time, chosen among the candidate
cameras (``sceneopt.nbv.default_candidates`` around the current fused scene, the same set for every
policy at each step) by

- ``nbv``: the candidate ``sceneopt.nbv.next_best_views`` ranks first;
- ``random``: a random candidate (the scene's own generator);
- ``farthest``: the candidate farthest from the cameras so far.

After each added view the scene is fused again (max-sum, known cameras) and scored: BOP19 AR of the
fused scene reprojected into the two starting views (fixed targets, so that every policy and view
count is scored on the same ground truth). Two sources of a view's distributions (``--source``; both
by default, each with its own table and targets):

**simulated** — the policy judged apart from the estimator's quality. The whole scene is fused again
after each view (``sceneopt.job.fuse.optimize``). The distributions of a view come from the
simulated-distribution source (``eprogdr.simulate``) in its **view-dependent** scenario, from ground
truth at the chosen camera: an instance is *clear* (one
mode) from a camera where its true pose and its most confusable wrong pose
(``eprogdr.simulate.confusable_transform``) project apart — their model points lie farther apart on
average, relative to the object's image size and symmetry-aware, than from half the directions
around the object (``CLEAR_QUANTILE``) — and *ambiguous* elsewhere, with the wrong mode weighted
slightly higher (as in ``bench/sceneopt.py``'s view-dependent scenario). Visibility at a candidate is
rendered (``eprogdr.render``), so an occluded instance is missed. Images of 320x240.

**estimator** — the whole job. The image (RGB and depth) at the chosen camera is rendered by
``eprogdr.synth`` from the scene's own plan (its layout, table, distractors and light: the starting
views are the bytes on disk), and added to a ``sceneopt.live.LiveScene`` with the shipped detector and
estimator (``--estimator``, ``--detector``; depth unless ``--no-depth``), which detects, estimates,
associates and updates iSAM2. Images of 640x480, the size the shipped models were trained on.

It prints AR against the number of added views per policy (mean over scenes, and the spread between
scenes), the seconds per added view by stage, and the targets: NBV reaches, with at most half the
added views, the AR random choice reaches after all of them; and NBV is never below random by more
than the spread between scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

# This folder holds a script named like the package (bench/sceneopt.py): drop it from sys.path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from eprogdr.bop.dataset import BopDataset  # noqa: E402
from eprogdr.bop.records import Camera, GTInfo, GTInstance, ImageRecord, Scene  # noqa: E402
from eprogdr.geometry import invert_pose  # noqa: E402
from eprogdr.metrics.evaluate import evaluate  # noqa: E402
from eprogdr.render import RenderInstance, render_scene  # noqa: E402
from eprogdr.simulate import Simulator, SimulatorConfig, confusable_transform  # noqa: E402
from eprogdr.synth import SynthConfig, generate_dataset  # noqa: E402
from eprogdr.synth.object_set import build_catalog, load_object_set  # noqa: E402
from eprogdr.synth.scene import RenderedImage, SceneContext, plan_scene, render_image  # noqa: E402
from sceneopt.frontend.problems import object_geometry  # noqa: E402
from sceneopt.job.fuse import optimize  # noqa: E402
from sceneopt.job.inputs import load_detector, load_estimator  # noqa: E402
from sceneopt.live import LiveScene  # noqa: E402
from sceneopt.nbv import default_candidates, next_best_views  # noqa: E402
from sceneopt.outputs.export import scene_to_pose_estimates  # noqa: E402
from sceneopt.pipeline import PipelineOptions, SupportPolicy  # noqa: E402

POLICIES = ("nbv", "random", "farthest")
SOURCES = ("simulated", "estimator")
IMAGE_SIZE = {"simulated": (320, 240), "estimator": (640, 480)}
CLEAR_QUANTILE = 0.5
"""An instance is clear from a camera where its true and confusable poses' model points lie farther
apart on average (relative to its image size) than they do from this fraction of all view directions
(the object's own distribution over a sphere of directions): half the directions tell the modes apart."""
WRONG_WEIGHT = (0.55, 0.6)
"""The wrong mode's weight in an ambiguous view (bench/sceneopt.py's view-dependent scenario)."""
RENDER_SCALE = 0.5
console = Console()


class _Views:
    """One scene as the pipeline and the metrics read a dataset: the starting views from disk plus the
    views added at chosen cameras (records built from the ground truth), with their image size."""

    def __init__(self, ds: BopDataset, scene_id: int, size: tuple[int, int]):
        self.root = Path(tempfile.mkdtemp(prefix="nbv_targets_"))  # no targets file: GT visib >= 0.1
        self._ds, self.scene_id, self.size = ds, scene_id, size
        self.records = dict(ds.scene("test", scene_id).images)

    def splits(self):
        return ["test"]

    def scene_ids(self, split):
        return [self.scene_id]

    def scene(self, split, scene_id):
        return Scene(split="test", scene_id=self.scene_id, images=dict(self.records))

    def images(self, split):
        return iter([self.records[i] for i in sorted(self.records)])

    def models(self):
        return self._ds.models()

    def eval_models(self):
        return self._ds.eval_models()

    def image_size(self, record):
        return self.size


def _world_objects(records) -> list[tuple[int, np.ndarray]]:
    """(obj_id, T_world_obj) of every instance of a static scene, once (from the views' ground truth)."""
    seen: list[tuple[int, np.ndarray]] = []
    for rec in records:
        for g in rec.gt:
            T = rec.camera.T_world_cam @ g.T_cam_obj
            if not any(o == g.obj_id and np.linalg.norm(T[:3, 3] - U[:3, 3]) < 5e-3 for o, U in seen):
                seen.append((int(g.obj_id), T))
    return seen


def _record_at(scene_id: int, im_id: int, T_world_cam, K, size, objects, models) -> ImageRecord:
    """The ground truth a camera at ``T_world_cam`` sees: each instance's pose and its visibility
    (rendered at ``RENDER_SCALE``, the other instances occluding it)."""
    W, H = size
    w, h = int(W * RENDER_SCALE), int(H * RENDER_SCALE)
    Ks = np.diag([RENDER_SCALE, RENDER_SCALE, 1.0]) @ K
    T_cam_world = invert_pose(T_world_cam)
    poses = [T_cam_world @ T for _, T in objects]
    front = [i for i, T in enumerate(poses) if T[2, 3] > 0.05]
    out = render_scene([RenderInstance(models[objects[i][0]].mesh, poses[i], i) for i in front], Ks, w, h)
    gts = []
    for k, i in enumerate(front):
        amodal = out.amodal_masks[k]
        visible = out.instance_index == k
        n_all, n_vis = int(amodal.sum()), int(visible.sum())
        if n_all == 0:
            continue
        ys, xs = np.nonzero(amodal)
        box = tuple(
            int(v / RENDER_SCALE)
            for v in (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        )
        if n_vis:
            vy, vx = np.nonzero(visible)
            vbox = tuple(
                int(v / RENDER_SCALE)
                for v in (vx.min(), vy.min(), vx.max() - vx.min() + 1, vy.max() - vy.min() + 1)
            )
        else:
            vbox = (0, 0, 0, 0)
        info = GTInfo(box, vbox, n_all, n_all, n_vis, n_vis / n_all)
        gts.append(GTInstance(len(gts), objects[i][0], poses[i], info))
    return ImageRecord(scene_id, im_id, Camera(K=K, T_world_cam=T_world_cam), tuple(gts), None)


def _apart(
    T_cam_obj: np.ndarray, K, confusable: np.ndarray, symmetries: np.ndarray, points: np.ndarray
) -> float:
    """Mean image distance between the model points under the true pose and under its confusable one
    (the nearest symmetric copy), over the size of the points' image (the square root of their box)."""

    def project(T):
        p = points @ T[:3, :3].T + T[:3, 3]
        return p[:, :2] / np.maximum(p[:, 2:3], 1e-6) * [K[0, 0], K[1, 1]] + K[:2, 2]

    truth = project(T_cam_obj)
    apart = min(
        float(np.linalg.norm(project(T_cam_obj @ confusable @ S) - truth, axis=1).mean()) for S in symmetries
    )
    extent = truth.max(axis=0) - truth.min(axis=0)
    return apart / float(np.sqrt(max(extent[0] * extent[1], 1.0)))


def _directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _look_at(direction: np.ndarray, distance: float) -> np.ndarray:
    """T_cam_obj of a camera ``distance`` from the object's origin along ``direction``, looking at it."""
    z = -direction / np.linalg.norm(direction)  # the optical axis, towards the object
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R_obj_cam = np.stack([x, np.cross(z, x), z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_obj_cam.T
    T[:3, 3] = R_obj_cam.T @ (-distance * direction)
    return T


class ViewSource:
    """Simulated distributions of a view in the view-dependent scenario (module docstring)."""

    def __init__(self, models, seed: int, size: tuple[int, int]):
        base = SimulatorConfig.preset("ambiguous")
        clear = dataclasses.replace(base, wrong_mode_prob=0.0, wrong_mode_highest_prob=0.0, outlier_prob=0.0)
        ambiguous = dataclasses.replace(
            base, wrong_mode_prob=1.0, wrong_mode_highest_prob=1.0, major_weight_range=WRONG_WEIGHT
        )
        self.clear = Simulator(models, clear, seed=seed, image_size=lambda r: size)
        self.ambiguous = Simulator(models, ambiguous, seed=seed + 1, image_size=lambda r: size)
        self.symmetries, _ = object_geometry(models)
        self.confusable = {o: confusable_transform(m, self.symmetries[o]) for o, m in models.items()}
        self.points = {o: np.asarray(m.mesh.sample(300, seed=0)) for o, m in models.items()}
        self.models = models
        # Each object's own threshold: the CLEAR_QUANTILE of how far apart its modes look from 64
        # directions around it (0.7 m away, a 320-px-wide camera): clear views are its better half.
        K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
        self.threshold = {
            o: float(
                np.quantile(
                    [
                        _apart(_look_at(d, 0.7), K, self.confusable[o], self.symmetries[o], self.points[o])
                        for d in _directions(64)
                    ],
                    CLEAR_QUANTILE,
                )
            )
            for o in models
        }

    def __call__(self, rec: ImageRecord):
        clear, rest = [], []
        for g in rec.gt:
            o = g.obj_id
            apart = _apart(g.T_cam_obj, rec.camera.K, self.confusable[o], self.symmetries[o], self.points[o])
            (clear if apart > self.threshold[o] else rest).append(g)
        out = []
        for src, gt in ((self.clear, clear), (self.ambiguous, rest)):
            if gt:
                out += src.distributions_for_image(dataclasses.replace(rec, gt=tuple(gt)), None)
        return out


def _fuse(views: _Views, dists):
    options = PipelineOptions(support=SupportPolicy(min_views=2))
    solved = optimize(views, dists, split="test", cameras="known", options=options)[0]
    return solved.estimate, solved.problem


def _score(views: _Views, estimate, problem, start: tuple[int, ...]) -> float:
    """AR of the fused scene in the starting views (their ground truth only)."""
    fixed = _Views(views._ds, views.scene_id, views.size)
    fixed.records = {i: views.records[i] for i in start}
    rows = [e for e in scene_to_pose_estimates(estimate, problem) if e.im_id in start]
    return float(evaluate(fixed, "test", rows, progress=False).overall.ar)


def _choose(policy: str, cands, estimate, problem, models, rng, cams) -> int:
    if policy == "random":
        return int(rng.integers(len(cands)))
    if policy == "farthest":
        d = [min(np.linalg.norm(c.position - p) for p in cams) for c in cands]
        return int(np.argmax(d))
    best = next_best_views(estimate, problem, models, cands, k=1)[0]
    return next(i for i, c in enumerate(cands) if np.allclose(c.T_world_cam, best.T_world_cam))


class SimulatedLoop:
    """The simulated source: distributions from ground truth at the camera, the scene fused in batch."""

    stages = ("simulate", "fuse", "choose", "score")

    def __init__(self, ds: BopDataset, sid: int, args, size):
        self.views = _Views(ds, sid, size)
        self.objects = _world_objects(self.views.records.values())
        self.models = ds.models()
        self.source = ViewSource(self.models, seed=args.seed + 17 * sid, size=size)
        self.size = size
        self.dists: list = []

    def start(self, seconds: dict[str, float]):
        t0 = time.perf_counter()
        self.dists = [d for i in sorted(self.views.records) for d in self.source(self.views.records[i])]
        seconds["simulate"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        fused = _fuse(self.views, self.dists)
        seconds["fuse"] += time.perf_counter() - t0
        return fused

    def add(self, im_id: int, T_world_cam: np.ndarray, seconds: dict[str, float]):
        t0 = time.perf_counter()
        K = self.views.records[min(self.views.records)].camera.K
        rec = _record_at(self.views.scene_id, im_id, T_world_cam, K, self.size, self.objects, self.models)
        self.views.records[im_id] = rec
        self.dists += self.source(rec)
        seconds["simulate"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        fused = _fuse(self.views, self.dists)
        seconds["fuse"] += time.perf_counter() - t0
        return fused


class SceneRenderer:
    """Images of one held-out scene at any camera, from the scene's own plan (``eprogdr.synth``): its
    layout, table, distractors and light; an image id's noise and backdrop streams as synth draws
    them, so the starting views come out as the bytes on disk."""

    def __init__(self, config: SynthConfig, scene_id: int):
        models = load_object_set(config)
        self.ctx = SceneContext.build(config, models, build_catalog(models, demo=config.models_path is None))
        self.plan = plan_scene(self.ctx, scene_id)
        self.scene_id = scene_id

    def render(self, im_id: int, T_world_cam: np.ndarray | None = None) -> RenderedImage:
        """Image ``im_id`` at ``T_world_cam`` (None: the scene's own camera of that image)."""
        plan = self.plan
        if T_world_cam is not None:
            n = max(im_id + 1, len(plan.T_world_cams))
            cams = np.repeat(np.asarray(T_world_cam, dtype=np.float64)[None], n, axis=0)
            light = np.repeat(plan.light_world[:1], n, axis=0)  # one light: a static scene
            plan = dataclasses.replace(plan, T_world_cams=cams, light_world=light)
        return render_image(self.ctx, plan, self.scene_id, im_id)

    def depth_m(self, img: RenderedImage) -> np.ndarray:
        """(H, W) metres of an image's raw depth (0: none)."""
        return img.depth_raw.astype(np.float64) * self.ctx.config.depth_scale / 1000.0


class EstimatorLoop:
    """The estimator source: images rendered at the camera, the whole job in a LiveScene."""

    stages = ("render", "detect", "estimate", "fuse", "choose", "score")

    def __init__(self, ds: BopDataset, sid: int, args, size, config: SynthConfig, estimator, detector):
        self.views = _Views(ds, sid, size)
        self.models = ds.models()
        self.renderer = SceneRenderer(config, sid)
        self.use_depth = args.depth
        self.live = LiveScene(self.models, estimator, detector, cameras="known", scene_id=sid)

    def _add(self, im_id: int, T_world_cam: np.ndarray | None, seconds: dict[str, float]):
        t0 = time.perf_counter()
        img = self.renderer.render(im_id, T_world_cam)
        T = self.renderer.plan.T_world_cams[im_id] if T_world_cam is None else T_world_cam
        K = self.renderer.ctx.K
        seconds["render"] += time.perf_counter() - t0
        if im_id not in self.views.records:
            self.views.records[im_id] = ImageRecord(
                self.views.scene_id, im_id, Camera(K=K, T_world_cam=T), img.gt, None
            )
        depth = self.renderer.depth_m(img) if self.use_depth else None
        self.live.add_view(img.rgb, K, T, depth, view_id=im_id)
        for stage, secs in self.live.reports[-1].seconds.items():
            seconds[stage] += secs
        return self.live.estimate, self.live.problem

    def start(self, seconds: dict[str, float]):
        for im_id in sorted(self.views.records):
            fused = self._add(im_id, None, seconds)
        return fused

    def add(self, im_id: int, T_world_cam: np.ndarray, seconds: dict[str, float]):
        return self._add(im_id, T_world_cam, seconds)


def run_scene(loop, policy: str, args, seed: int) -> tuple[list[float], dict[str, float]]:
    """AR after 0..args.add added views of one scene under one policy, and seconds per added view."""
    views = loop.views
    start = tuple(sorted(views.records))
    rng = np.random.default_rng(seed)
    seconds = dict.fromkeys(loop.stages, 0.0)
    estimate, problem = loop.start(seconds)
    seconds = dict.fromkeys(loop.stages, 0.0)  # per added view: the start is not counted
    ars = [_score(views, estimate, problem, start)]
    for _ in range(args.add):
        t0 = time.perf_counter()
        cands = default_candidates(estimate, problem.views, args.candidates)
        cams = [views.records[i].camera.T_world_cam[:3, 3] for i in views.records]
        pick = cands[_choose(policy, cands, estimate, problem, loop.models, rng, cams)]
        seconds["choose"] += time.perf_counter() - t0
        estimate, problem = loop.add(max(views.records) + 1, pick.T_world_cam, seconds)
        t0 = time.perf_counter()
        ars.append(_score(views, estimate, problem, start))
        seconds["score"] += time.perf_counter() - t0
    return ars, {k: v / max(args.add, 1) for k, v in seconds.items()}


def synth_config(n_scenes: int, seed: int, size: tuple[int, int]) -> SynthConfig:
    """The held-out scenes: 2 starting views each, 4-6 of the demo objects."""
    return SynthConfig(
        split="test",
        n_scenes=n_scenes,
        views=2,
        width=size[0],
        height=size[1],
        seed=seed,
        objects_per_scene=(4, 6),
    )


def _dataset(root: Path, args, size) -> tuple[BopDataset, SynthConfig]:
    config = synth_config(args.scenes, args.seed, size)
    if not (root / "test").is_dir():
        generate_dataset(root, config, show_progress=False)
    return BopDataset(root), config


def run_source(source: str, args, root: Path) -> dict:
    """Every policy on every scene with one source: prints the tables and targets, returns the figures."""
    size = IMAGE_SIZE[source]
    ds, config = _dataset(root / f"{size[0]}x{size[1]}", args, size)
    sids = ds.scene_ids("test")[: args.scenes]
    estimator = detector = None
    if source == "estimator":
        models = ds.models()
        estimator = load_estimator(args.estimator, models, device="cpu")
        detector = load_detector(args.detector, models, device="cpu")
    ar = {pol: [] for pol in POLICIES}
    secs = {pol: [] for pol in POLICIES}
    for pol in POLICIES:
        for sid in sids:
            if source == "simulated":
                loop = SimulatedLoop(ds, sid, args, size)
            else:
                loop = EstimatorLoop(ds, sid, args, size, config, estimator, detector)
            a, s = run_scene(loop, pol, args, seed=args.seed + sid)
            ar[pol].append(a)
            secs[pol].append(s)
            console.print(
                f"{source} {pol:8s} scene {sid}: AR " + " ".join(f"{x:.3f}" for x in a), highlight=False
            )
    mean = {pol: np.mean(ar[pol], axis=0) for pol in POLICIES}
    spread = {pol: np.std(ar[pol], axis=0) for pol in POLICIES}
    what = (
        "simulated, view-dependent"
        if source == "simulated"
        else (f"estimator {args.estimator}, detector {args.detector}, {'RGB-D' if args.depth else 'RGB'}")
    )
    table = Table(title=f"bench/next_view.py: AR against added views ({len(sids)} scenes, {what})")
    table.add_column("added views", justify="right")
    for pol in POLICIES:
        table.add_column(f"{pol} AR (±spread)", justify="right")
    for n in range(args.add + 1):
        table.add_row(str(n), *(f"{mean[pol][n]:.3f} ±{spread[pol][n]:.3f}" for pol in POLICIES))
    console.print(table)
    stages = Table(title=f"{source}: seconds per added view, by stage (mean over scenes)")
    stages.add_column("policy")
    for k in secs["nbv"][0]:
        stages.add_column(k, justify="right")
    for pol in POLICIES:
        stages.add_row(pol, *(f"{np.mean([s[k] for s in secs[pol]]):.2f}" for k in secs[pol][0]))
    console.print(stages)
    half = (args.add + 1) // 2
    reach = mean["nbv"][half] >= mean["random"][args.add] - 1e-9
    floor = all(mean["nbv"][n] >= mean["random"][n] - spread["random"][n] - 1e-9 for n in range(args.add + 1))
    console.print(
        f"{source}: target NBV with {half} added views >= random with {args.add}: {mean['nbv'][half]:.3f} vs "
        f"{mean['random'][args.add]:.3f} {'PASS' if reach else 'MISS'}",
        highlight=False,
    )
    console.print(
        f"{source}: target NBV never below random by more than the spread: {'PASS' if floor else 'MISS'}",
        highlight=False,
    )
    return {"ar": ar, "seconds": secs}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--source", choices=(*SOURCES, "both"), default="both")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--add", type=int, default=6, help="views added after the 2 starting ones")
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--seed", type=int, default=808, help="held out: no dataset was trained or tuned on it")
    p.add_argument("--estimator", default="demo", help="estimator checkpoint (the estimator source)")
    p.add_argument("--detector", default="demo", help="detector checkpoint (the estimator source)")
    p.add_argument("--no-depth", dest="depth", action="store_false", help="RGB only (the estimator source)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the estimator source)")
    p.add_argument("--dataset", type=Path, help="reuse a dataset folder (made if missing)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = args.dataset or Path(tempfile.mkdtemp(prefix="bench_next_view_"))
    sources = SOURCES if args.source == "both" else (args.source,)
    out = {source: run_source(source, args, root) for source in sources}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
