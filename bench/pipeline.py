"""The whole job on held-out synthetic multi-view scenes: single-view vs multi-view AR, detector recall,
time per scene by stage.

    .venv/bin/python bench/pipeline.py [--dataset /work/data/heldout] [--boxes gt,detector]
        [--estimator demo] [--detector demo] [--scenes 0,1,...] [--samples N] [--no-depth]
        [--method max-sum] [--min-views 2] [--json OUT.json]

The held-out split was made by ``eprogdr synth /work/data/heldout --split test --scenes 6 --views 5
--seed 9001`` (640x480, all six built-in objects; a seed neither the training data (100) nor the demo
(14) used); it is only read. For each box source (ground-truth boxes: every instance with ``visib_fract
>= 0.1``, its amodal box clipped to the image; the detector's boxes), per scene, the stages of
``sceneopt run`` are timed: detect, estimate (one batched ``Estimator.predict`` per image, depth
refinement where there is depth, unless ``--no-depth``), optimize with known and with unknown cameras
(``sceneopt.optimize``: association or RANSAC, max-sum mixture factors, re-association, support policy
``--min-views``, 2 as ``sceneopt run``). Scores (``eprogdr.metrics``, BOP19 AR pooled over every target
of the scenes run): single-view (each distribution's mode in its own image) and the fused scene
reprojected into every view. Detector recall: ``eprogdr.detector.detection_recall`` at IoU 0.5 (visible
boxes, ``visib_fract >= 0.1``). One table, then the targets: multi-view AR >= single-view AR + 0.10
(known and unknown cameras), recall >= 0.90, a 5-view scene (detect + estimate + optimize, known
cameras) <= 10 s.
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
from eprogdr.metrics.evaluate import evaluate  # noqa: E402
from sceneopt.inputs.images import load_image_set  # noqa: E402
from sceneopt.outputs.export import scene_to_pose_estimates  # noqa: E402
from sceneopt.pipeline import PipelineOptions, SupportPolicy  # noqa: E402
from sceneopt.runner import (  # noqa: E402
    detect_images,
    estimate_images,
    ground_truth_boxes,
    load_detector,
    load_estimator,
    optimize,
)

CAMERAS = ("known", "unknown")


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


def run_source(source, ds, split, scene_ids, est, det, models, args) -> dict:
    single: list[PoseEstimate] = []
    fused: dict[str, list[PoseEstimate]] = {c: [] for c in CAMERAS}
    seconds = {"detect": [], "estimate": [], **{f"optimize {c}": [] for c in CAMERAS}}
    all_dets = []
    options = PipelineOptions(support=SupportPolicy(min_views=args.min_views))
    for sid in scene_ids:
        images = load_image_set(ds.root / split / f"{sid:06d}")
        t0 = time.perf_counter()
        dets = ground_truth_boxes(images, models) if source == "gt" else detect_images(det, images, models)[0]
        seconds["detect"].append(time.perf_counter() - t0)
        all_dets += dets
        t0 = time.perf_counter()
        dists, invalid, _ = estimate_images(est, images, dets, use_depth=not args.no_depth)
        seconds["estimate"].append(time.perf_counter() - t0)
        single += [
            PoseEstimate(
                d.scene_id, d.im_id, d.distribution.obj_id, d.distribution.score, d.distribution.mode
            )
            for d in dists
        ]
        for cams in CAMERAS:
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
        print(
            f"  {source} boxes, scene {sid}: {len(dets)} boxes, {len(dists)} distributions "
            f"({len(invalid)} invalid), {sum(seconds[k][-1] for k in seconds):.1f} s",
            flush=True,
        )
    target = ScenesOf(ds, split, scene_ids)
    row = {"boxes": source, "scenes": len(scene_ids)}
    row["single-view AR"] = evaluate(target, split, single, progress=False).overall.ar
    for cams in CAMERAS:
        row[f"multi-view AR {cams}"] = evaluate(target, split, fused[cams], progress=False).overall.ar
    row["recall@0.5"] = None
    if source == "detector":
        from eprogdr.detector import detection_recall

        keys = [(r.scene_id, r.im_id) for r in target.images(split)]
        row["recall@0.5"] = detection_recall(all_dets, ds, split, iou=0.5, images=keys).recall
    row["seconds per scene"] = {k: sum(v) / len(v) for k, v in seconds.items()}
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("/work/data/heldout"))
    p.add_argument("--split", default="test")
    p.add_argument("--boxes", default="gt,detector")
    p.add_argument("--estimator", default="demo")
    p.add_argument("--detector", default="demo")
    p.add_argument("--scenes", default=None, help="comma-separated scene ids (default: all)")
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--no-depth", action="store_true")
    p.add_argument("--method", default="max-sum")
    p.add_argument("--min-views", type=int, default=2, help="support policy (sceneopt run's --min-views)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    ds = BopDataset(args.dataset)
    scene_ids = ds.scene_ids(args.split) if args.scenes is None else [int(s) for s in args.scenes.split(",")]
    models = ds.models()
    est = load_estimator(args.estimator, models, ds.models_dir, num_samples=args.samples)
    sources = [s.strip() for s in args.boxes.split(",") if s.strip()]
    det = load_detector(args.detector, models) if "detector" in sources else None
    print(
        f"{args.dataset} ({args.split}): scenes {scene_ids}; estimator {args.estimator}, "
        f"depth {'off' if args.no_depth else 'on'}, {args.method}, --min-views {args.min_views}",
        flush=True,
    )
    rows = [run_source(s, ds, args.split, scene_ids, est, det, models, args) for s in sources]

    table = Table(title="bench/pipeline.py: the whole job on held-out scenes (BOP19 AR, seconds per scene)")
    cols = [
        "boxes",
        "single AR",
        "MV known",
        "Δ known",
        "MV unknown",
        "Δ unknown",
        "recall@0.5",
        "detect s",
        "estimate s",
        "opt known s",
        "opt unknown s",
        "total s (known)",
    ]
    for c in cols:
        table.add_column(c, justify="right")
    for r in rows:
        s = r["seconds per scene"]
        sv = r["single-view AR"]
        total = s["detect"] + s["estimate"] + s["optimize known"]
        table.add_row(
            r["boxes"],
            f"{sv:.3f}",
            f"{r['multi-view AR known']:.3f}",
            f"{r['multi-view AR known'] - sv:+.3f}",
            f"{r['multi-view AR unknown']:.3f}",
            f"{r['multi-view AR unknown'] - sv:+.3f}",
            "-" if r["recall@0.5"] is None else f"{r['recall@0.5']:.3f}",
            f"{s['detect']:.2f}",
            f"{s['estimate']:.2f}",
            f"{s['optimize known']:.2f}",
            f"{s['optimize unknown']:.2f}",
            f"{total:.2f}",
        )
    console = Console(width=160)
    console.print(table)
    for r in rows:
        sv = r["single-view AR"]
        for cams in CAMERAS:
            gain = r[f"multi-view AR {cams}"] - sv
            ok = "ok" if gain >= 0.10 else "MISSED"
            print(
                f"target {r['boxes']} boxes, {cams} cameras: multi-view AR - single-view AR = {gain:+.3f} "
                f">= 0.10: {ok}"
            )
        s = r["seconds per scene"]
        total = s["detect"] + s["estimate"] + s["optimize known"]
        verdict = "ok" if total <= 10 else "MISSED"
        print(f"target {r['boxes']} boxes: 5-view scene {total:.1f} s <= 10 s: {verdict}")
        if r["recall@0.5"] is not None:
            print(
                f"target detector recall@IoU0.5 {r['recall@0.5']:.3f} >= 0.90: "
                f"{'ok' if r['recall@0.5'] >= 0.90 else 'MISSED'}"
            )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
