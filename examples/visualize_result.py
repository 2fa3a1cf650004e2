"""Visualize a run: the images with the detections' boxes, every detection's pose samples, the fused
meshes with their covariance ellipsoids, the ground truth beside them, the solver's steps.

Run: python examples/visualize_result.py [OUT_DIR] [--estimator CKPT|demo]
         [--detector CKPT|demo | --gt-boxes] [--samples-shown N] [--open]

It renders a BOP scene of the built-in objects, runs ``sceneopt.run`` on it without an output folder,
and writes the recording with more samples per detection than ``sceneopt run`` draws
(``sceneopt.visualize``). ``--open`` opens it in the rerun viewer (``sceneopt view FILE`` does too).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import sceneopt
from eprogdr.estimator import Estimator
from sceneopt.demo import render_demo_scene
from sceneopt.outputs.viewer import open_viewer
from sceneopt.outputs.viz import VizOptions


def main(
    out: Path, estimator: str, detector: str, gt_boxes: bool, shown: int, samples: int, show: bool
) -> None:
    obj_ids = tuple(sorted(Estimator.from_checkpoint(estimator, device="cpu").obj_ids))
    scene = render_demo_scene(out / "dataset", obj_ids, seed=5, views=3, width=320, height=240)
    source = {"gt_boxes": True} if gt_boxes else {"detector": detector}
    result = sceneopt.run(
        scene, estimator=estimator, options=sceneopt.RunOptions(num_samples=samples), **source
    )
    notes: list[str] = []
    path = sceneopt.visualize(
        result, out / "scene.rrd", viz_options=VizOptions(max_samples=shown), notes=notes
    )
    for n in notes:
        print("note:", n)
    print(
        f"wrote {path}: {len(result.solved[0].estimate.objects) if result.solved else 0} fused objects, "
        f"{len(result.detections)} boxes; open it with: .venv/bin/sceneopt view {path}"
    )
    if show:
        open_viewer(path)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=Path("visualize_result_out"))
    p.add_argument("--estimator", default="demo")
    p.add_argument("--detector", default="demo", help="detector checkpoint, or 'demo'")
    p.add_argument("--gt-boxes", action="store_true", help="the ground-truth boxes instead of the detector")
    p.add_argument("--samples-shown", type=int, default=256, help="pose samples drawn per detection")
    p.add_argument("--samples", type=int, default=512, help="pose samples estimated per detection")
    p.add_argument("--open", action="store_true")
    a = p.parse_args()
    main(a.out, a.estimator, a.detector, a.gt_boxes, a.samples_shown, a.samples, a.open)
