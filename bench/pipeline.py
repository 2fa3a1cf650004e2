"""The whole job on held-out synthetic multi-view scenes: single-view vs fused AR in every cell (RGB /
RGB-D x known / unknown cameras x GT / detector boxes), detector recall, time per scene by stage.

    .venv/bin/python bench/pipeline.py [--dataset /work/data/heldout_fusion] [--boxes gt,detector]
        [--depth on,off] [--cameras known,unknown] [--estimator demo] [--detector demo]
        [--scenes 0,1,...] [--samples N] [--method max-sum] [--cache DIR] [--json OUT.json]

The held-out split is made by ``eprogdr synth /work/data/heldout_fusion --split test --scenes 4
--views 5 --seed 4242`` (640x480, all six built-in objects; a seed that no training data, demo or
earlier benchmark used); it is only read. For each box source (ground-truth boxes: every instance with
``visib_fract >= 0.1``, its amodal box clipped to the image; the detector's boxes) and each depth
setting (``on``: depth refinement where the image has depth; ``off``: RGB only), per scene, the stages
of ``sceneopt run`` are timed: detect, estimate (one batched ``Estimator.predict`` per image), optimize
with known and with unknown cameras (``sceneopt.optimize``: association or RANSAC, max-sum mixture
factors, re-association, the per-view agreement policy). Scores (``eprogdr.metrics``, pooled over every
target of the scenes run): BOP19 AR and AR(MSSD, MSPD), the mean of AR_MSSD and AR_MSPD (the fusion floor's
measure), of the single views (each distribution's mode in its own image) and of the fused scene's
``results.csv`` rows (``scene_to_pose_estimates``).

``--cache DIR`` keeps each (estimator file, box source, depth, scene)'s detections' distributions as a
distribution file, keyed by the sha256 of the estimator (and detector) checkpoint, the detector's flip
test, and the scene's ``scene_camera.json`` (another held-out split's scene 0 is another scene), so
re-running the fusion after a change to ``sceneopt`` does not re-run the network, and a new checkpoint
is estimated afresh. Targets (the fusion floor): fused AR >= single-view AR - 0.005 in every cell, on
both measures; no 5-view scene with unknown cameras over 30 s (the worst is printed); detector recall >=
0.90; a 5-view scene (detect + estimate + optimize, known cameras) <= 10 s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

# bench/sceneopt.py is named like the package: drop this folder from sys.path so that `sceneopt`
# is the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from eprogdr.bop.dataset import BopDataset  # noqa: E402
from eprogdr.bop.records import ImageRecord  # noqa: E402
from eprogdr.bop.results import PoseEstimate  # noqa: E402
from eprogdr.distribution import load_distributions, save_distributions  # noqa: E402
from eprogdr.hashing import sha256_file  # noqa: E402
from eprogdr.metrics.evaluate import evaluate  # noqa: E402
from sceneopt.inputs.images import load_image_set  # noqa: E402
from sceneopt.outputs.export import scene_to_pose_estimates  # noqa: E402
from sceneopt.pipeline import PipelineOptions  # noqa: E402
from sceneopt.runner import (  # noqa: E402
    detect_images,
    detector_path,
    estimate_images,
    estimator_path,
    ground_truth_boxes,
    load_detector,
    load_estimator,
    optimize,
)

CAMERAS = ("known", "unknown")
DEPTHS = ("on", "off")
#: The fusion floor: fusing may cost at most this much AR against the single views, in every cell.
TARGET_FLOOR = 0.005
TARGET_UNKNOWN_S = 30.0
TARGET_SCENE_S = 10.0
TARGET_RECALL = 0.95
TARGET_GAIN = {"known": 0.10, "unknown": 0.05}
"""The eyes issue's target for the whole job with detector boxes: fused AR − single-view AR."""


class ScenesOf:
    """The scenes run, as a dataset for ``evaluate``: targets from their ground truth (visib >= 0.1)."""

    def __init__(self, ds: BopDataset, split: str, scene_ids: list[int]):
        self.ds, self.split, self.scene_ids_ = ds, split, scene_ids
        self.root = ds.root / split  # no test_targets file here: targets come from the GT

    def images(self, split: str) -> Iterator[ImageRecord]:
        for sid in self.scene_ids_:
            yield from (r for _, r in sorted(self.ds.scene(split, sid).images.items()))

    def eval_models(self):
        return self.ds.eval_models()

    def image_size(self, record: ImageRecord) -> tuple[int, int]:
        return self.ds.image_size(record)


def _sha(path: Path) -> str:
    return sha256_file(path)[:12]


def scene_distributions(source, depth, sid, images, est, det, models, args, key) -> tuple:
    """(distributions, boxes, detect s, estimate s) of one scene, from the cache when it has them."""
    cached = None
    if args.cache is not None:
        # the scene's own camera file in the key: scene 0 of another split or dataset is another scene
        scene_key = _sha(args.dataset / args.split / f"{sid:06d}" / "scene_camera.json")
        cached = args.cache / f"{key}_{source}_depth-{depth}_scene{sid:06d}-{scene_key}"
        if (cached / "distributions.npz").is_file():
            meta = json.loads((cached / "meta.json").read_text())
            return load_distributions(cached / "distributions.npz"), meta["boxes"], *meta["seconds"]
    t0 = time.perf_counter()
    boxes = ground_truth_boxes(images, models) if source == "gt" else detect_images(det, images, models)[0]
    t_detect = time.perf_counter() - t0
    t0 = time.perf_counter()
    dists, _, _ = estimate_images(est, images, boxes, use_depth=depth == "on")
    t_estimate = time.perf_counter() - t0
    if cached is not None:
        cached.mkdir(parents=True, exist_ok=True)
        save_distributions(cached / "distributions.npz", dists)
        meta = {"boxes": len(boxes), "seconds": [t_detect, t_estimate]}
        (cached / "meta.json").write_text(json.dumps(meta) + "\n")
    return dists, len(boxes), t_detect, t_estimate


def _scores(target, split, rows) -> tuple[float, float]:
    """(BOP19 AR, mean of AR_MSSD and AR_MSPD) of a list of rows."""
    o = evaluate(target, split, rows, progress=False).overall
    return o.ar, 0.5 * (o.ar_mssd + o.ar_mspd)


def run_cell(source, depth, ds, split, scene_ids, est, det, models, args, key) -> dict:
    single: list[PoseEstimate] = []
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    fused: dict[str, list[PoseEstimate]] = {c: [] for c in cameras}
    seconds = {"detect": [], "estimate": [], **{f"optimize {c}": [] for c in cameras}}
    kept = {c: [0, 0] for c in cameras}  # detections whose view supports a fused object / all
    options = PipelineOptions()
    for sid in scene_ids:
        images = load_image_set(ds.root / split / f"{sid:06d}")
        dists, n_boxes, t_det, t_est = scene_distributions(
            source, depth, sid, images, est, det, models, args, key
        )
        seconds["detect"].append(t_det)
        seconds["estimate"].append(t_est)
        single += [
            PoseEstimate(
                d.scene_id, d.im_id, d.distribution.obj_id, d.distribution.score, d.distribution.mode
            )
            for d in dists
        ]
        for cams in cameras:
            t0 = time.perf_counter()
            solved = optimize(
                images.as_dataset(models),
                dists,
                split=split,
                cameras=cams,
                method=args.method,
                options=options,
            )
            seconds[f"optimize {cams}"].append(time.perf_counter() - t0)
            for s in solved:
                fused[cams] += scene_to_pose_estimates(s.estimate, s.problem)
                kept[cams][0] += sum(len(o.supporting_views) for o in s.estimate.objects if o.fused)
                kept[cams][1] += len(s.problem.detections)
        print(
            f"  {source} boxes, depth {depth}, scene {sid}: {n_boxes} boxes, {len(dists)} distributions, "
            + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in seconds.items()),
            flush=True,
        )
    target = ScenesOf(ds, split, scene_ids)
    row = {"boxes": source, "depth": depth, "scenes": len(scene_ids)}
    row["single"] = _scores(target, split, single)
    for cams in cameras:
        row[f"fused {cams}"] = _scores(target, split, fused[cams])
        row[f"fused detections {cams}"] = kept[cams]
    row["seconds per scene"] = {k: sum(v) / len(v) for k, v in seconds.items()}
    row["worst seconds"] = {k: max(v) for k, v in seconds.items()}
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("/work/data/heldout_fusion"))
    p.add_argument("--split", default="test")
    p.add_argument("--boxes", default="gt,detector")
    p.add_argument("--depth", default="on,off", help="on (RGB-D), off (RGB only), or both")
    p.add_argument("--no-depth", action="store_true", help="the same as --depth off")
    p.add_argument("--cameras", default="known,unknown")
    p.add_argument("--estimator", default="demo")
    p.add_argument("--detector", default="demo")
    p.add_argument("--scenes", default=None, help="comma-separated scene ids (default: all)")
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--method", default="max-sum")
    p.add_argument("--cache", type=Path, default=None, help="folder of cached distributions")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    ds = BopDataset(args.dataset)
    scene_ids = ds.scene_ids(args.split) if args.scenes is None else [int(s) for s in args.scenes.split(",")]
    models = ds.models()
    est = load_estimator(args.estimator, models, ds.models_dir, num_samples=args.samples)
    sources = [s.strip() for s in args.boxes.split(",") if s.strip()]
    depths = ["off"] if args.no_depth else [d.strip() for d in args.depth.split(",") if d.strip()]
    if any(d not in DEPTHS for d in depths):
        raise SystemExit(f"--depth: expected some of {', '.join(DEPTHS)}, got {args.depth!r}")
    det = load_detector(args.detector, models) if "detector" in sources else None
    key = f"est-{_sha(estimator_path(args.estimator))}-n{args.samples or 'default'}"
    det_key = key
    if det is not None:
        # the detector's boxes depend on its flip test as much as on its weights
        det_key = f"{key}-det-{_sha(detector_path(args.detector))}{'-flip' if det.options.flip_test else ''}"
    print(
        f"{args.dataset} ({args.split}): scenes {scene_ids}; estimator {args.estimator} ({key}), "
        f"depth {','.join(depths)}, {args.method}",
        flush=True,
    )
    rows = [
        run_cell(s, d, ds, args.split, scene_ids, est, det, models, args, det_key if s == "detector" else key)
        for s in sources
        for d in depths
    ]
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]

    table = Table(
        title="bench/pipeline.py: single view vs fused on held-out scenes (BOP19 AR | AR(MSSD,MSPD); "
        "seconds per scene)"
    )
    cols = ["boxes", "depth", "single AR", "single AR(M)"]
    for c in cameras:
        cols += [f"fused {c} AR", f"Δ {c}", f"fused {c} AR(M)", f"Δ(M) {c}", f"fused dets {c}"]
    cols += ["detect s", "estimate s", *[f"opt {c} s (worst)" for c in cameras]]
    for c in cols:
        table.add_column(c, justify="right")
    for r in rows:
        s, w = r["seconds per scene"], r["worst seconds"]
        sv, svm = r["single"]
        cells = [r["boxes"], r["depth"], f"{sv:.3f}", f"{svm:.3f}"]
        for c in cameras:
            fa, fm = r[f"fused {c}"]
            n, tot = r[f"fused detections {c}"]
            cells += [f"{fa:.3f}", f"{fa - sv:+.3f}", f"{fm:.3f}", f"{fm - svm:+.3f}", f"{n}/{tot}"]
        cells += [f"{s['detect']:.2f}", f"{s['estimate']:.2f}"]
        cells += [f"{s[f'optimize {c}']:.2f} ({w[f'optimize {c}']:.1f})" for c in cameras]
        table.add_row(*cells)
    Console(width=220).print(table)
    for r in rows:
        sv, svm = r["single"]
        for cams in cameras:
            fa, fm = r[f"fused {cams}"]
            worst = min(fa - sv, fm - svm)
            ok = "ok" if worst >= -TARGET_FLOOR else "MISSED"
            print(
                f"target {r['boxes']} boxes, depth {r['depth']}, {cams} cameras: fused - single-view AR = "
                f"{fa - sv:+.3f}, AR(MSSD,MSPD) {fm - svm:+.3f} >= -{TARGET_FLOOR}: {ok}"
            )
            if r["boxes"] == "detector" and cams in TARGET_GAIN:
                gain = "ok" if fa - sv >= TARGET_GAIN[cams] else "MISSED"
                print(
                    f"target whole job, detector boxes, depth {r['depth']}, {cams} cameras: fused - single"
                    f"-view AR = {fa - sv:+.3f} >= +{TARGET_GAIN[cams]:.2f}: {gain}"
                )
    if "unknown" in cameras:
        worst_u = max(r["worst seconds"]["optimize unknown"] for r in rows)
        ok = "ok" if worst_u <= TARGET_UNKNOWN_S else "MISSED"
        print(f"target unknown cameras: worst scene {worst_u:.1f} s <= {TARGET_UNKNOWN_S:.0f} s: {ok}")
    if "known" in cameras:
        for r in rows:
            s = r["seconds per scene"]
            total = s["detect"] + s["estimate"] + s["optimize known"]
            verdict = "ok" if total <= TARGET_SCENE_S else "MISSED"
            print(
                f"target {r['boxes']} boxes, depth {r['depth']}: 5-view scene {total:.1f} s <= "
                f"{TARGET_SCENE_S:.0f} s: {verdict}"
            )
    if det is not None:
        from eprogdr.detector import detection_recall

        all_boxes = []
        for sid in scene_ids:
            images = load_image_set(ds.root / args.split / f"{sid:06d}")
            all_boxes += detect_images(det, images, models)[0]
        keys = [(r.scene_id, r.im_id) for r in ScenesOf(ds, args.split, scene_ids).images(args.split)]
        recall = detection_recall(all_boxes, ds, args.split, iou=0.5, images=keys).recall
        ok = "ok" if recall >= TARGET_RECALL else "MISSED"
        print(f"target detector recall@IoU0.5 {recall:.3f} >= {TARGET_RECALL:.2f}: {ok}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
