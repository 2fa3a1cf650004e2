"""EPRO-GDR estimator benchmark: phase 1 (Patch-PnP pose) vs phase 2 (EPro-PnP mode) on a held-out split,
the calibration of the phase-2 distributions, training and inference speed. One run, one table.

    .venv/bin/python bench/estimator.py --dataset HELDOUT --phase1 RUN1/best.pt --phase2 RUN2/best.pt|demo
                                        [--split test] [--num-samples 512] [--threads 2] [--json OUT]

- Boxes: ground truth (each instance with visib_fract >= 0.1, amodal box clipped to the image), so the
  scores measure the pose estimator alone. Scores: ``eprogdr.metrics.evaluate`` (BOP19 AR, AR_VSD/MSSD/
  MSPD, ADD(-S) 0.1d), per object and overall. "AR(MSSD, MSPD)" is their mean (the RGB-only AR).
- Calibration, over detections whose phase-2 mode is right (ADD(-S) < 0.1 d) and over all: the fraction
  of ground truths (the symmetric member nearest the mode) inside the 50 % / 90 % Laplace ellipsoid
  (Mahalanobis distance of Log(mode⁻¹ T_gt) in GTSAM's [ω, v] against χ²₆) and inside the 50 % / 90 %
  highest-density regions of the AMIS samples (``eprogdr.pnp.hdr_levels``).
- Speed: training images/s per phase (recorded in each checkpoint); inference ms per RoI of
  ``Estimator.predict`` (crops, network, initial pose, LM, ``--num-samples`` AMIS samples), image loading
  excluded, at ``--threads`` torch threads.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from scipy.stats import chi2

from eprogdr.bop.dataset import BopDataset, load_rgb
from eprogdr.bop.results import PoseEstimate
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.estimator import Estimator, EstimatorOptions, resolve_checkpoint
from eprogdr.estimator.dataset_predict import GT_MIN_VISIB_FRACT, ground_truth_detections
from eprogdr.geometry import invert_pose, se3_log
from eprogdr.metrics.evaluate import evaluate
from eprogdr.metrics.pose_errors import add, adi
from eprogdr.pnp.distribution import hdr_levels
from eprogdr.train.checkpoint import load_checkpoint

TARGET_AR_MSSD_MSPD = 0.70
TARGET_ADD_S = 0.85
TARGET_ELLIPSOID_90 = (0.75, 0.98)
TARGET_MS_PER_ROI = 50.0


def _closest_symmetric(T_ref: np.ndarray, T_gt: np.ndarray, syms: np.ndarray) -> np.ndarray:
    cand = T_gt[None] @ syms
    return cand[int(np.argmax(np.einsum("ij,sij->s", T_ref[:3, :3], cand[:, :3, :3])))]


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    ds = BopDataset(args.dataset)
    models = ds.models()
    # BOP's dense evaluation models (a coarse mesh, e.g. a box's 8 corners, would make ADI meaningless)
    eval_pts = {o: m.vertices[:: max(len(m.vertices) // 2000, 1)] for o, m in ds.eval_models().items()}
    syms = {o: symmetry_transforms(m) for o, m in models.items()}
    opts = EstimatorOptions(num_samples=args.num_samples)
    est1 = Estimator.from_checkpoint(args.phase1, device="cpu", options=opts, models=models)
    est2 = Estimator.from_checkpoint(args.phase2, device="cpu", options=opts, models=models)
    for est in (est1, est2):
        est.check_models(models, ds.models_dir)
    p1, p2 = [], []
    seconds, n_rois = 0.0, 0
    ell, hdr, right = [], [], []
    for rec in ds.images(args.split):
        dets = ground_truth_detections(rec, est2.obj_ids)
        if not dets:
            continue
        img = load_rgb(rec)
        # the instances ground_truth_detections made the boxes of, in the same order
        gts = [g for g in rec.gt if g.info.visib_fract >= GT_MIN_VISIB_FRACT and g.obj_id in est2.obj_ids]
        out1, _, _ = est1.forward(img, rec.camera.K, dets)
        for d, R, t in zip(dets, out1.R.double().numpy(), out1.t.double().numpy(), strict=True):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            p1.append(PoseEstimate(rec.scene_id, rec.im_id, d.obj_id, d.score, T))
        t0 = time.perf_counter()
        dists = est2.predict(img, rec.camera.K, dets)
        seconds += time.perf_counter() - t0
        n_rois += len(dets)
        keep = [i for i, dist in enumerate(dists) if dist is not None]
        for i in keep:
            p2.append(PoseEstimate(rec.scene_id, rec.im_id, dets[i].obj_id, dets[i].score, dists[i].mode))
        T_true = []
        for i in keep:
            g, dist = gts[i], dists[i]
            Tg = _closest_symmetric(dist.mode, g.T_cam_obj, syms[g.obj_id])
            T_true.append(Tg)
            xi = se3_log(invert_pose(dist.mode) @ Tg)
            ell.append(float(xi @ np.linalg.solve(dist.covariance, xi)))
            err_fn = adi if len(syms[g.obj_id]) > 1 else add
            right.append(float(err_fn(dist.mode, Tg, eval_pts[g.obj_id])) < 0.1 * models[g.obj_id].diameter)
        if keep:
            out2, batch, _ = est2.forward(img, rec.camera.K, [dets[i] for i in keep])
            hdr.extend(hdr_levels([dists[i] for i in keep], np.stack(T_true), out2.x3d, out2.x2d, out2.w2d,
                                  batch["K"], n_train_points=est2.n_train_points).tolist())
    s1 = evaluate(ds, args.split, p1, progress=False)
    s2 = evaluate(ds, args.split, p2, progress=False)
    ell, hdr, right = np.array(ell), np.array(hdr), np.array(right, dtype=bool)
    q50, q90 = chi2.ppf(0.5, 6), chi2.ppf(0.9, 6)

    def frac(mask):
        return float(np.mean(mask)) if len(mask) else float("nan")

    calib = {
        "n": int(len(ell)), "n_mode_right": int(right.sum()),
        "ellipsoid_50_right": frac(ell[right] <= q50), "ellipsoid_90_right": frac(ell[right] <= q90),
        "hdr_50_right": frac(hdr[right] <= 0.5), "hdr_90_right": frac(hdr[right] <= 0.9),
        "ellipsoid_50_all": frac(ell <= q50), "ellipsoid_90_all": frac(ell <= q90),
        "hdr_50_all": frac(hdr <= 0.5), "hdr_90_all": frac(hdr <= 0.9),
    }
    speed = {
        "train_images_per_s_phase1": float(load_checkpoint(resolve_checkpoint(args.phase1)).get(
            "train_images_per_s", float("nan"))),
        "train_images_per_s_phase2": float(load_checkpoint(resolve_checkpoint(args.phase2)).get(
            "train_images_per_s", float("nan"))),
        "ms_per_roi": 1000.0 * seconds / max(n_rois, 1), "rois": n_rois, "threads": args.threads,
    }
    return {"phase1": s1, "phase2": s2, "calibration": calib, "speed": speed}


def _row(r) -> dict:
    return {"obj_id": r.obj_id, "n": r.n_targets, "ar": r.ar, "ar_vsd": r.ar_vsd, "ar_mssd": r.ar_mssd,
            "ar_mspd": r.ar_mspd, "add_s_0.1d": r.add_s_01d}


def report(res: dict, console: Console) -> dict:
    t = Table(title="EPRO-GDR on held-out scenes, ground-truth boxes",
              caption="phase 1: Patch-PnP pose; phase 2: EPro-PnP mode; AR_MM = (AR_MSSD + AR_MSPD) / 2")
    for c in ("obj", "phase", "n", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR_MM", "ADD(-S)"):
        t.add_column(c, justify="right")
    s1, s2 = res["phase1"], res["phase2"]
    rows = list(zip(s1.per_object, s2.per_object, strict=True)) + [(s1.overall, s2.overall)]
    for a, b in rows:
        for name, r in (("1", a), ("2", b)):
            t.add_row("all" if r.obj_id is None else str(r.obj_id), name, str(r.n_targets), f"{r.ar:.3f}",
                      f"{r.ar_vsd:.3f}", f"{r.ar_mssd:.3f}", f"{r.ar_mspd:.3f}",
                      f"{(r.ar_mssd + r.ar_mspd) / 2:.3f}", f"{r.add_s_01d:.3f}")
    console.print(t)
    c, sp = res["calibration"], res["speed"]
    t2 = Table(title="phase-2 calibration (fraction of ground truths inside)")
    for col in ("set", "n", "50% ellipsoid", "90% ellipsoid", "50% HDR", "90% HDR"):
        t2.add_column(col, justify="right")
    t2.add_row("mode right", str(c["n_mode_right"]), f"{c['ellipsoid_50_right']:.3f}",
               f"{c['ellipsoid_90_right']:.3f}", f"{c['hdr_50_right']:.3f}", f"{c['hdr_90_right']:.3f}")
    t2.add_row("all", str(c["n"]), f"{c['ellipsoid_50_all']:.3f}", f"{c['ellipsoid_90_all']:.3f}",
               f"{c['hdr_50_all']:.3f}", f"{c['hdr_90_all']:.3f}")
    console.print(t2)
    o1, o2 = s1.overall, s2.overall
    mm = (o2.ar_mssd + o2.ar_mspd) / 2
    checks = [
        ("phase-2 AR >= phase-1 AR", o2.ar >= o1.ar, f"{o2.ar:.3f} vs {o1.ar:.3f}"),
        (f"AR(MSSD, MSPD) >= {TARGET_AR_MSSD_MSPD}", mm >= TARGET_AR_MSSD_MSPD, f"{mm:.3f}"),
        (f"ADD(-S) 0.1d >= {TARGET_ADD_S}", o2.add_s_01d >= TARGET_ADD_S, f"{o2.add_s_01d:.3f}"),
        (f"90% ellipsoid (mode right) in {TARGET_ELLIPSOID_90}",
         TARGET_ELLIPSOID_90[0] <= c["ellipsoid_90_right"] <= TARGET_ELLIPSOID_90[1],
         f"{c['ellipsoid_90_right']:.3f}"),
        (f"inference <= {TARGET_MS_PER_ROI} ms/RoI ({sp['threads']} threads)",
         sp["ms_per_roi"] <= TARGET_MS_PER_ROI, f"{sp['ms_per_roi']:.1f} ms over {sp['rois']} RoIs"),
    ]
    t3 = Table(title="speed and targets")
    t3.add_column("check")
    t3.add_column("value", justify="right")
    t3.add_column("", justify="center")
    t3.add_row("training images/s, phase 1", f"{sp['train_images_per_s_phase1']:.1f}", "")
    t3.add_row("training images/s, phase 2", f"{sp['train_images_per_s_phase2']:.1f}", "")
    for name, ok, val in checks:
        t3.add_row(name, val, "PASS" if ok else "FAIL")
    console.print(t3)
    return {"phase1": [_row(r) for r in (*s1.per_object, s1.overall)],
            "phase2": [_row(r) for r in (*s2.per_object, s2.overall)],
            "calibration": c, "speed": sp, "checks": {n: bool(ok) for n, ok, _ in checks}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--phase1", required=True, help="phase-1 checkpoint")
    p.add_argument("--phase2", required=True, help="phase-2 checkpoint, or 'demo'")
    p.add_argument("--num-samples", type=int, default=512)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = p.parse_args()
    console = Console()
    out = report(run(args), console)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
