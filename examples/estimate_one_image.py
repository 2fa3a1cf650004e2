"""Call the per-view estimator on one image: one pose distribution (mode, covariance, weighted samples)
per detection.

Run: .venv/bin/python examples/estimate_one_image.py [OUT_DIR] [--estimator CKPT|demo]

It renders one image of the built-in objects the estimator knows, takes the ground-truth boxes as the
detections (``Detector.detect(image)`` gives the same ``Detection`` list from pixels alone), calls
``Estimator.predict(image, K, detections)`` and compares each mode with the ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from eprogdr.bop.dataset import load_rgb
from eprogdr.distribution import DetectionDistribution, save_distributions
from eprogdr.estimator import Estimator, EstimatorOptions
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.synth.objects import demo_object
from sceneopt.demo import render_demo_scene
from sceneopt.inputs.images import load_image_set


def main(out: Path, estimator: str, samples: int, width: int, height: int) -> None:
    models = {o: demo_object(o) for o in range(1, 7)}
    est = Estimator.from_checkpoint(estimator, options=EstimatorOptions(num_samples=samples), models=models)
    scene = render_demo_scene(
        out / "dataset", tuple(sorted(est.obj_ids)), seed=3, views=1, width=width, height=height
    )
    rec = load_image_set(scene).records[0]
    image, K = load_rgb(rec), rec.camera.K
    detections = ground_truth_detections(rec, est.obj_ids)
    dists = est.predict(image, K, detections)  # batched over the detections; None: no valid pose
    kept = []
    for det, dist in zip(detections, dists, strict=True):
        if dist is None:
            print(f"obj {det.obj_id} box {np.round(det.bbox).tolist()}: no valid pose")
            continue
        gt = min(
            (g for g in rec.gt if g.obj_id == det.obj_id),
            key=lambda g: np.linalg.norm(g.T_cam_obj[:3, 3] - dist.mode[:3, 3]),
        )
        err_cm = 100 * np.linalg.norm(gt.T_cam_obj[:3, 3] - dist.mode[:3, 3])
        sigma_cm = 100 * np.sqrt(np.diag(dist.covariance)[3:])
        print(
            f"obj {det.obj_id}: mode t = {np.round(dist.mode[:3, 3], 3).tolist()} m, "
            f"{err_cm:.1f} cm from the ground truth; 1σ (body frame) {np.round(sigma_cm, 1).tolist()} cm; "
            f"{dist.num_samples} samples"
        )
        kept.append(DetectionDistribution(rec.scene_id, rec.im_id, dist))
    save_distributions(out / "one_image.npz", kept)
    print(f"wrote {len(kept)} distributions to {out / 'one_image.npz'}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=Path("estimate_one_image_out"))
    p.add_argument("--estimator", default="demo", help="estimator checkpoint, or 'demo'")
    p.add_argument("--samples", type=int, default=512)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    a = p.parse_args()
    main(a.out, a.estimator, a.samples, a.width, a.height)
