"""Optimize a scene from a plain folder of images with a cameras.json, through the Python API.

Run: python examples/scene_from_images.py [OUT_DIR] [--estimator CKPT|demo]
         [--detector CKPT|demo | --gt-boxes] [--cameras known|unknown]

It renders a few views of the built-in objects, writes them as a user would have them (``view_00.png``,
... and ``cameras.json`` with each image's intrinsics and, for known cameras, its ``T_world_cam``), and
calls ``sceneopt.run``: detect, estimate every view, optimize, write the run folder. ``--gt-boxes``
writes the ground-truth boxes to a BOP/GDRNPP detections file and passes that instead.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

import sceneopt
from eprogdr.bop.detections import Detection, write_detections_json
from eprogdr.estimator import Estimator
from eprogdr.estimator.dataset_predict import ground_truth_detections
from sceneopt.demo import render_demo_scene
from sceneopt.inputs.images import load_image_set, write_cameras_json


def make_image_folder(out: Path, obj_ids, views: int, width: int, height: int, poses: bool):
    """A plain image folder with cameras.json, and the ground-truth boxes in its ids (scene 0)."""
    bop = load_image_set(
        render_demo_scene(out / "render", obj_ids, seed=5, views=views, width=width, height=height)
    )
    folder = out / "images"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    entries, boxes = {}, []
    for n, im_id in enumerate(bop.im_ids):  # sorted names give the im_ids 0, 1, ...
        rec = bop.records[im_id]
        name = f"view_{n:02d}.png"
        shutil.copy(rec.rgb_path, folder / name)
        entries[name] = {"K": rec.camera.K, **({"T_world_cam": rec.camera.T_world_cam} if poses else {})}
        boxes += [Detection(0, n, d.obj_id, d.bbox, d.score) for d in ground_truth_detections(rec, obj_ids)]
    write_cameras_json(folder / "cameras.json", entries)
    return folder, bop.dataset_root / "models", boxes


def main(out: Path, estimator: str, detector: str, gt_boxes: bool, cameras: str, samples: int) -> None:
    obj_ids = tuple(sorted(Estimator.from_checkpoint(estimator, device="cpu").obj_ids))
    folder, models, boxes = make_image_folder(out, obj_ids, 3, 320, 240, poses=cameras == "known")
    source = {"detector": detector}
    if gt_boxes:
        write_detections_json(out / "detections.json", boxes)
        source = {"detections": out / "detections.json"}
    result = sceneopt.run(
        folder,
        models=models,
        estimator=estimator,
        out=out / "run",
        overwrite=True,
        options=sceneopt.RunOptions(cameras=cameras, num_samples=samples, min_views=1),
        **source,
    )
    for s in result.solved:
        for o in s.estimate.objects:
            print(
                f"object {o.object_index}: obj {o.obj_id} at {np.round(o.T_world_obj[:3, 3], 3).tolist()} m, "
                f"{len(o.support)} detections"
            )
    print("seconds:", {k: round(v, 2) for k, v in result.seconds.items()})
    print(f"wrote {', '.join(result.files)} to {result.out}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=Path("scene_from_images_out"))
    p.add_argument("--estimator", default="demo")
    p.add_argument("--detector", default="demo", help="detector checkpoint, or 'demo'")
    p.add_argument("--gt-boxes", action="store_true", help="the ground-truth boxes instead of the detector")
    p.add_argument("--cameras", default="known", choices=["known", "unknown"])
    p.add_argument("--samples", type=int, default=512)
    a = p.parse_args()
    main(a.out, a.estimator, a.detector, a.gt_boxes, a.cameras, a.samples)
