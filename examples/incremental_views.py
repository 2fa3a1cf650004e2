"""Add views one at a time with the incremental solver (iSAM2): estimate each new view, associate its
detections to the objects found so far, update the scene.

Run: .venv/bin/python examples/incremental_views.py [OUT_DIR] [--estimator CKPT|demo]

Known cameras (each view's ``T_world_cam`` from the rendered scene). A new detection joins the object of
its label whose current pose is within ``--gate`` metres (symmetric mean corner distance, so a rotated
copy of a symmetric object matches) of the detection's top component in the world frame; otherwise it
starts a new object. The scene after each view is printed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from eprogdr.bop.dataset import load_rgb
from eprogdr.estimator import Estimator, EstimatorOptions
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.synth.objects import demo_object
from sceneopt.demo import render_demo_scene
from sceneopt.frontend.components import make_detection
from sceneopt.frontend.problems import object_geometry
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.graph.incremental import IncrementalScene
from sceneopt.inputs.images import load_image_set
from sceneopt.problem import View


def main(out: Path, estimator: str, samples: int, gate: float) -> None:
    models = {o: demo_object(o) for o in range(1, 7)}
    est = Estimator.from_checkpoint(estimator, options=EstimatorOptions(num_samples=samples), models=models)
    obj_ids = tuple(sorted(est.obj_ids))
    images = load_image_set(
        render_demo_scene(out / "dataset", obj_ids, seed=5, views=4, width=320, height=240)
    )
    symmetries, corners = object_geometry({o: models[o] for o in obj_ids})
    scene = IncrementalScene(images.scene_id, "max-sum", symmetries, corners)
    objects: dict[int, tuple[int, np.ndarray]] = {}  # object id -> (label, T_world_obj now)
    index = 0
    for im_id in images.im_ids:
        rec = images.records[im_id]
        T_world_cam = rec.camera.T_world_cam
        boxes = ground_truth_detections(rec, obj_ids)  # or Detector.detect(image)
        dists = est.predict(load_rgb(rec), rec.camera.K, boxes)
        dets, owners = [], []
        for dist in dists:
            if dist is None:
                continue
            det = make_detection(index, im_id, dist, symmetries[dist.obj_id], corners[dist.obj_id])
            index += 1
            T_world = T_world_cam @ det.components[0].T_cam_obj
            best, best_d = None, gate
            for oid, (label, T) in objects.items():
                if label == det.obj_id and oid not in owners:
                    d = float(symmetric_distance(T_world, T, corners[label], symmetries[label])[0])
                    if d < best_d:
                        best, best_d = oid, d
            if best is None:
                best = len(objects)
                objects[best] = (det.obj_id, T_world)
            dets.append(det)
            owners.append(best)
        w, h = images.as_dataset(models).image_size(rec)
        view = View(im_id, rec.camera.K, w, h, T_world_cam_prior=T_world_cam, image_path=rec.rgb_path)
        estimate = scene.add_view(view, dets, owners, T_world_cam_init=T_world_cam)
        for o in estimate.objects:
            objects[o.object_index] = (o.obj_id, o.T_world_obj)
        print(
            f"after view {im_id}: {len(dets)} detections, {len(estimate.objects)} objects, "
            f"error {estimate.final_error:.3g}"
        )
    for o in estimate.objects:
        print(
            f"  object {o.object_index}: obj {o.obj_id} at {np.round(o.T_world_obj[:3, 3], 3).tolist()} m, "
            f"{len(o.support)} detections"
        )


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=Path("incremental_views_out"))
    p.add_argument("--estimator", default="demo")
    p.add_argument("--samples", type=int, default=512)
    p.add_argument("--gate", type=float, default=0.05, help="association gate (metres)")
    a = p.parse_args()
    main(a.out, a.estimator, a.samples, a.gate)
