"""EPRO-GDR estimator benchmark: phase 1 (Patch-PnP pose) vs phase 2 (EPro-PnP mode) on a held-out split,
the calibration of the phase-2 distributions, training and inference speed. One run, one table.

    .venv/bin/python bench/estimator.py --dataset HELDOUT --phase1 RUN1/best.pt --phase2 RUN2/best.pt|demo
                                        [--split test] [--num-samples 512] [--threads 2] [--json OUT]
                                        [--temperature T] [--depth-sigma-scale S]

- Boxes: ground truth (each instance with visib_fract >= 0.1, amodal box clipped to the image), so the
  scores measure the pose estimator alone. Scores: ``eprogdr.metrics.evaluate`` (BOP19 AR, AR_VSD/MSSD/
  MSPD, ADD(-S) 0.1d), per object and overall. "AR(MSSD, MSPD)" is their mean (the RGB-only AR).
- Calibration, over detections whose phase-2 mode is right (ADD(-S) < 0.1 d) and over all: the fraction
  of ground truths (the symmetric member nearest the mode) inside the 50 % / 90 % Laplace ellipsoid
  (Mahalanobis distance of Log(mode⁻¹ T_gt) in GTSAM's [ω, v] against χ²₆) and inside the 50 % / 90 %
  highest-density regions of the AMIS samples (``eprogdr.pnp.hdr_levels``).
- Calibration of the mode's own confidence (RGB only and RGB-D): the distribution's probability that its
  mode is right — the weight of its samples within MSSD < 0.1 d of the mode — against whether it is
  (MSSD to the ground truth < 0.1 d), over every detection: expected calibration error over 10 bins.
- Depth along the ray (RGB only and RGB-D): the mean share of sample weight behind the camera
  (t_z <= 0) and at more than 3 m, the median distance of the heaviest sample from the mode, and the
  share of detections whose weighted median depth lies within the samples' own depth spread (weighted
  standard deviation) of the mode's depth, and the median ratio of the mode's distance from the camera
  to the truth's (below 1: the modes lie too near, as shrunk coordinates put them; ``Calibration.
  coordinate_scale``).
- Rotations (RGB only and RGB-D), medians over detections, up to symmetry: the mode's error against the
  median error its Laplace covariance predicts and the samples' weighted median angle from the mode, and
  the share of right modes inside the 90 % ellipsoid (right by ADD(-S), and by MSSD < 0.1 d as the
  confidence counts it): whether the core or the samples are off when the confidence is. Phase 2 runs at
  its checkpoint's temperatures and depth σ scale (``eprogdr calibrate``); ``--temperature`` and
  ``--depth-sigma-scale`` override them (``EstimatorOptions``).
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

from eprogdr.bop.dataset import BopDataset, load_depth, load_rgb
from eprogdr.bop.results import PoseEstimate
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.checkpoints.io import load_checkpoint
from eprogdr.estimator import Estimator, EstimatorOptions, resolve_checkpoint
from eprogdr.estimator.dataset_predict import ground_truth_detections, ground_truth_instances
from eprogdr.metrics.calibration import (
    ConfidenceSet,
    closest_symmetric,
    confidence_sets,
    distance_ratio,
    ellipsoid_distance2,
    expected_calibration_error,
    inside_ellipsoid,
    mode_confidence,
    mode_correct,
)
from eprogdr.metrics.evaluate import evaluate
from eprogdr.metrics.pose_errors import add, adi
from eprogdr.pnp.distribution import DistributionOptions, hdr_levels

TARGET_AR_MSSD_MSPD = 0.60
TARGET_ADD_S = 0.60
TARGET_PHASE2_GAIN = 0.02
TARGET_ECE = 0.10
TARGET_ELLIPSOID_90 = (0.75, 0.98)
TARGET_MS_PER_ROI = 30.0
MAXWELL_MEDIAN = 1.5382


def _rotation_deg(R_a: np.ndarray, R_b: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """Angle (degrees) from R_a (3, 3) to each R_b (M, 3, 3) up to the symmetries (S, 4, 4) -> (M,)."""
    cos = (np.einsum("ij,mik,skj->ms", R_a, R_b, syms[:, :3, :3]) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos.max(axis=1), -1.0, 1.0)))


def _depth_and_confidence(dist, T_gt, geom: ConfidenceSet) -> dict:
    """Per detection: the mode's own confidence and correctness, where its weight lies in depth, and the
    rotation error against the spread of the Laplace core and of the samples."""
    w, z = np.exp(dist.log_weights), dist.samples[:, 2, 3]
    syms = geom.symmetries
    dev = _rotation_deg(dist.mode[:3, :3], dist.samples[:, :3, :3], syms)
    order_dev = np.argsort(dev)
    order = np.argsort(z)
    z_med = z[order][np.searchsorted(np.cumsum(w[order]), 0.5)]
    spread = float(np.sqrt(np.sum(w * (z - np.sum(w * z)) ** 2)))
    heavy = dist.samples[int(np.argmax(w))]
    return {
        "confidence": mode_confidence(dist.samples, dist.log_weights, dist.mode, geom),
        "correct": mode_correct(dist.mode, T_gt, geom),
        "w_behind": float(np.sum(w[z <= 0])),
        "w_far": float(np.sum(w[z > 3.0])),
        "heavy_dist": float(np.linalg.norm(heavy[:3, 3] - dist.mode[:3, 3])),
        "median_agrees": bool(abs(z_med - dist.mode[2, 3]) <= spread),
        "distance_ratio": distance_ratio(dist.mode, T_gt),
        "rot_error": float(_rotation_deg(dist.mode[:3, :3], T_gt[None, :3, :3], syms)[0]),
        # the median angle of an isotropic Gaussian rotation of σ per axis is 1.538 σ (Maxwell)
        "rot_core": float(MAXWELL_MEDIAN * np.degrees(np.sqrt(np.trace(dist.covariance[:3, :3]) / 3.0))),
        "rot_samples": float(dev[order_dev][np.searchsorted(np.cumsum(w[order_dev]), 0.5)]),
    }


def _inside_90(rows: list[dict], key: str) -> float:
    """The share of the rows flagged ``key`` whose ground truth lies inside the 90 % ellipsoid (NaN: none)."""
    d2 = [r["ell"] for r in rows if r[key]]
    return float(np.mean(inside_ellipsoid(d2))) if d2 else float("nan")


def _summary(rows: list[dict]) -> dict:
    conf = np.array([r["confidence"] for r in rows])
    correct = np.array([r["correct"] for r in rows], dtype=float)
    return {
        "n": len(rows),
        "ece": expected_calibration_error(conf, correct) if rows else float("nan"),
        "mean_confidence": float(conf.mean()) if rows else float("nan"),
        "accuracy": float(correct.mean()) if rows else float("nan"),
        "w_behind": float(np.mean([r["w_behind"] for r in rows])) if rows else float("nan"),
        "w_far": float(np.mean([r["w_far"] for r in rows])) if rows else float("nan"),
        "heavy_dist_median": float(np.median([r["heavy_dist"] for r in rows])) if rows else float("nan"),
        "median_agrees": float(np.mean([r["median_agrees"] for r in rows])) if rows else float("nan"),
        "distance_ratio_median": (
            float(np.median([r["distance_ratio"] for r in rows])) if rows else float("nan")
        ),
        **{
            f"{k}_median": float(np.median([r[k] for r in rows])) if rows else float("nan")
            for k in ("rot_error", "rot_core", "rot_samples")
        },
        "ellipsoid_90_right": _inside_90(rows, "right"),
        # the same over the modes right by MSSD < 0.1 d under the declared symmetries (the ECE's "right")
        "ellipsoid_90_correct": _inside_90(rows, "correct"),
    }


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    ds = BopDataset(args.dataset)
    models = ds.models()
    # BOP's dense evaluation models (a coarse mesh, e.g. a box's 8 corners, would make ADI meaningless)
    eval_pts = {o: m.vertices[:: max(len(m.vertices) // 2000, 1)] for o, m in ds.eval_models().items()}
    syms = {o: symmetry_transforms(m) for o, m in models.items()}
    # the confidence's MSSD between 512 samples and the mode: a coarser symmetry set and fewer points
    geoms = confidence_sets(models, ds.eval_models())
    depth_rows: dict[str, list[dict]] = {"rgb": [], "rgbd": []}
    p2d = []
    opts = EstimatorOptions(num_samples=args.num_samples)
    est1 = Estimator.from_checkpoint(args.phase1, device="cpu", options=opts, models=models)
    opts2 = EstimatorOptions(
        num_samples=args.num_samples, temperature=args.temperature, depth_sigma_scale=args.depth_sigma_scale
    )
    est2 = Estimator.from_checkpoint(args.phase2, device="cpu", options=opts2, models=models)
    for est in (est1, est2):
        est.check_models(models, ds.models_dir)
    p1, p2 = [], []
    seconds, n_rois = 0.0, 0
    hdr = []
    for rec in ds.images(args.split):
        dets = ground_truth_detections(rec, est2.obj_ids)
        if not dets:
            continue
        img = load_rgb(rec)
        # the instances ground_truth_detections made the boxes of, in the same order
        gts = ground_truth_instances(rec, est2.obj_ids)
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
        dists_d = est2.predict(img, rec.camera.K, dets, load_depth(rec)) if rec.depth_path else []
        for i, dist in enumerate(dists_d):
            if dist is not None:
                p2d.append(PoseEstimate(rec.scene_id, rec.im_id, dets[i].obj_id, dets[i].score, dist.mode))
        for name, ds_ in (("rgb", dists), ("rgbd", dists_d)):
            for i, dist in enumerate(ds_):
                if dist is None:
                    continue
                o = gts[i].obj_id
                row = _depth_and_confidence(dist, gts[i].T_cam_obj, geoms[o])
                # the ground truth's symmetric member nearest the mode, in its Laplace ellipsoid or not
                row["T_true"] = Tg = closest_symmetric(dist.mode, gts[i].T_cam_obj, syms[o])
                row["ell"] = ellipsoid_distance2(dist.mode, dist.covariance, gts[i].T_cam_obj, geoms[o])
                err_fn = adi if len(syms[o]) > 1 else add
                row["right"] = float(err_fn(dist.mode, Tg, eval_pts[o])) < 0.1 * models[o].diameter
                depth_rows[name].append(row)
        if keep:
            T_true = np.stack(
                [r["T_true"] for r in depth_rows["rgb"][-len(keep) :]]
            )  # this image's, in order
            out2, batch, _ = est2.forward(img, rec.camera.K, [dets[i] for i in keep])  # RGB's temperature
            hdr.extend(
                hdr_levels(
                    [dists[i] for i in keep],
                    T_true,
                    out2.x3d,
                    out2.x2d,
                    out2.w2d,
                    batch["K"],
                    n_train_points=est2.n_train_points,
                    options=DistributionOptions(solver=est2.solver),
                    depth_range=est2.depth_range([dets[i] for i in keep], batch["K"]),
                ).tolist()
            )
    s1 = evaluate(ds, args.split, p1, progress=False)
    s2 = evaluate(ds, args.split, p2, progress=False)
    s2d = evaluate(ds, args.split, p2d, progress=False) if p2d else None
    ell = np.array([r["ell"] for r in depth_rows["rgb"]])
    right = np.array([r["right"] for r in depth_rows["rgb"]], dtype=bool)
    hdr = np.array(hdr)
    q50, q90 = chi2.ppf(0.5, 6), chi2.ppf(0.9, 6)

    def frac(mask):
        return float(np.mean(mask)) if len(mask) else float("nan")

    calib = {
        "n": int(len(ell)),
        "n_mode_right": int(right.sum()),
        "ellipsoid_50_right": frac(ell[right] <= q50),
        "ellipsoid_90_right": frac(ell[right] <= q90),
        "hdr_50_right": frac(hdr[right] <= 0.5),
        "hdr_90_right": frac(hdr[right] <= 0.9),
        "ellipsoid_50_all": frac(ell <= q50),
        "ellipsoid_90_all": frac(ell <= q90),
        "hdr_50_all": frac(hdr <= 0.5),
        "hdr_90_all": frac(hdr <= 0.9),
    }
    speed = {
        "train_images_per_s_phase1": float(
            load_checkpoint(resolve_checkpoint(args.phase1)).get("train_images_per_s", float("nan"))
        ),
        "train_images_per_s_phase2": float(
            load_checkpoint(resolve_checkpoint(args.phase2)).get("train_images_per_s", float("nan"))
        ),
        "ms_per_roi": 1000.0 * seconds / max(n_rois, 1),
        "rois": n_rois,
        "threads": args.threads,
    }
    return {
        "phase1": s1,
        "phase2": s2,
        "phase2_rgbd": s2d,
        "calibration": calib,
        "speed": speed,
        "depth": {k: _summary(v) for k, v in depth_rows.items()},
        "temperature": {
            "rgb": est2.temperature(False),
            "rgbd": est2.temperature(True),
            "depth_sigma_scale": est2.depth_sigma_scale(),
            "coordinate_scale": est2.coordinate_scale(),
        },
    }


def _row(r) -> dict:
    return {
        "obj_id": r.obj_id,
        "n": r.n_targets,
        "ar": r.ar,
        "ar_vsd": r.ar_vsd,
        "ar_mssd": r.ar_mssd,
        "ar_mspd": r.ar_mspd,
        "add_s_0.1d": r.add_s_01d,
    }


def report(res: dict, console: Console) -> dict:
    t = Table(
        title="EPRO-GDR on held-out scenes, ground-truth boxes",
        caption="phase 1: Patch-PnP pose; phase 2: EPro-PnP mode; AR_MM = (AR_MSSD + AR_MSPD) / 2",
    )
    for c in ("obj", "phase", "n", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR_MM", "ADD(-S)"):
        t.add_column(c, justify="right")
    s1, s2, s2d = res["phase1"], res["phase2"], res["phase2_rgbd"]
    rows = list(zip(s1.per_object, s2.per_object, strict=True)) + [(s1.overall, s2.overall)]
    if s2d is not None:
        rows = [(*r, d) for r, d in zip(rows, [*s2d.per_object, s2d.overall], strict=True)]
    for row in rows:
        for name, r in zip(("1", "2", "2 RGB-D"), row, strict=False):
            t.add_row(
                "all" if r.obj_id is None else str(r.obj_id),
                name,
                str(r.n_targets),
                f"{r.ar:.3f}",
                f"{r.ar_vsd:.3f}",
                f"{r.ar_mssd:.3f}",
                f"{r.ar_mspd:.3f}",
                f"{(r.ar_mssd + r.ar_mspd) / 2:.3f}",
                f"{r.add_s_01d:.3f}",
            )
    console.print(t)
    c, sp = res["calibration"], res["speed"]
    t2 = Table(title="phase-2 calibration (fraction of ground truths inside)")
    for col in ("set", "n", "50% ellipsoid", "90% ellipsoid", "50% HDR", "90% HDR"):
        t2.add_column(col, justify="right")
    t2.add_row(
        "mode right",
        str(c["n_mode_right"]),
        f"{c['ellipsoid_50_right']:.3f}",
        f"{c['ellipsoid_90_right']:.3f}",
        f"{c['hdr_50_right']:.3f}",
        f"{c['hdr_90_right']:.3f}",
    )
    t2.add_row(
        "all",
        str(c["n"]),
        f"{c['ellipsoid_50_all']:.3f}",
        f"{c['ellipsoid_90_all']:.3f}",
        f"{c['hdr_50_all']:.3f}",
        f"{c['hdr_90_all']:.3f}",
    )
    console.print(t2)
    dep = res["depth"]
    t4 = Table(title="phase-2 distributions: the mode's own confidence, and their weight along the ray")
    t4.caption = (
        "conf: weight within MSSD < 0.1d of the mode; acc: mode within it of the truth; w z<=0, "
        "w z>3m: mean weight behind the camera, beyond 3 m; heavy: median m from the heaviest "
        "sample to the mode; median ok: weighted median depth within the depth spread of the mode; "
        "distance: median of the mode's distance from the camera over the truth's"
    )
    for col in ("input", "n", "ECE", "conf", "acc", "w z<=0", "w z>3m", "heavy", "median ok", "distance"):
        t4.add_column(col, justify="right")
    for name, d in (("RGB", dep["rgb"]), ("RGB-D", dep["rgbd"])):
        if d["n"]:
            t4.add_row(
                name,
                str(d["n"]),
                f"{d['ece']:.3f}",
                f"{d['mean_confidence']:.3f}",
                f"{d['accuracy']:.3f}",
                f"{d['w_behind']:.4f}",
                f"{d['w_far']:.4f}",
                f"{d['heavy_dist_median']:.3f}",
                f"{d['median_agrees']:.3f}",
                f"{d['distance_ratio_median']:.4f}",
            )
    console.print(t4)
    t5 = Table(
        title="phase-2 rotations: the Laplace core against the samples "
        f"(temperature RGB {res['temperature']['rgb']:g}, RGB-D {res['temperature']['rgbd']:g}, "
        f"depth sigma x {res['temperature']['depth_sigma_scale']:g}, coordinate scale "
        f"{res['temperature']['coordinate_scale']:.4f})"
    )
    t5.caption = (
        "medians over detections, degrees, up to symmetry: the mode's error; the median error the "
        "Laplace covariance predicts (1.538 σ per axis); the samples' weighted median angle from "
        "the mode. 90% ellipsoid: share of right modes (ADD(-S) < 0.1d; MSSD < 0.1d, the ECE's "
        "right) inside it"
    )
    for col in ("input", "mode error", "core predicts", "samples", "90% ellipsoid", "90% ell. (MSSD right)"):
        t5.add_column(col, justify="right")
    for name, d in (("RGB", dep["rgb"]), ("RGB-D", dep["rgbd"])):
        if d["n"]:
            t5.add_row(
                name,
                f"{d['rot_error_median']:.1f}",
                f"{d['rot_core_median']:.1f}",
                f"{d['rot_samples_median']:.1f}",
                f"{d['ellipsoid_90_right']:.3f}",
                f"{d['ellipsoid_90_correct']:.3f}",
            )
    console.print(t5)
    o1, o2 = s1.overall, s2.overall
    mm = (o2.ar_mssd + o2.ar_mspd) / 2
    checks = [
        (
            f"phase-2 AR >= phase-1 AR + {TARGET_PHASE2_GAIN}",
            o2.ar >= o1.ar + TARGET_PHASE2_GAIN,
            f"{o2.ar:.3f} vs {o1.ar:.3f}",
        ),
        (f"AR(MSSD, MSPD) >= {TARGET_AR_MSSD_MSPD}", mm >= TARGET_AR_MSSD_MSPD, f"{mm:.3f}"),
        (f"ADD(-S) 0.1d >= {TARGET_ADD_S}", o2.add_s_01d >= TARGET_ADD_S, f"{o2.add_s_01d:.3f}"),
        # right as the confidence's right (MSSD < 0.1 d); the ADD(-S)-right share is printed beside
        *[
            (
                f"90% ellipsoid ({name}, MSSD-right modes) in {TARGET_ELLIPSOID_90}",
                TARGET_ELLIPSOID_90[0] <= dep[key]["ellipsoid_90_correct"] <= TARGET_ELLIPSOID_90[1],
                f"{dep[key]['ellipsoid_90_correct']:.3f} "
                f"(ADD(-S)-right {dep[key]['ellipsoid_90_right']:.3f})",
            )
            for key, name in (("rgb", "RGB"), ("rgbd", "RGB-D"))
            if dep[key]["n"]
        ],
        *[
            (
                f"ECE of the mode's confidence ({name}) <= {TARGET_ECE}",
                dep[key]["ece"] <= TARGET_ECE,
                f"{dep[key]['ece']:.3f} "
                f"(conf {dep[key]['mean_confidence']:.3f}, acc {dep[key]['accuracy']:.3f})",
            )
            for key, name in (("rgb", "RGB"), ("rgbd", "RGB-D"))
            if dep[key]["n"]
        ],
        (
            f"inference <= {TARGET_MS_PER_ROI} ms/RoI ({sp['threads']} threads)",
            sp["ms_per_roi"] <= TARGET_MS_PER_ROI,
            f"{sp['ms_per_roi']:.1f} ms over {sp['rois']} RoIs",
        ),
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
    return {
        "phase1": [_row(r) for r in (*s1.per_object, s1.overall)],
        "phase2": [_row(r) for r in (*s2.per_object, s2.overall)],
        "phase2_rgbd": None if s2d is None else [_row(r) for r in (*s2d.per_object, s2d.overall)],
        "calibration": c,
        "depth": dep,
        "speed": sp,
        "temperature": res["temperature"],
        "checks": {n: bool(ok) for n, ok, _ in checks},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--phase1", required=True, help="phase-1 checkpoint")
    p.add_argument("--phase2", required=True, help="phase-2 checkpoint, or 'demo'")
    p.add_argument("--num-samples", type=int, default=512)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="phase 2's EstimatorOptions.temperature (default: the checkpoint's, from "
        "`eprogdr calibrate`; 1: the distribution the KL loss trained)",
    )
    p.add_argument(
        "--depth-sigma-scale",
        type=float,
        default=None,
        help="phase 2's EstimatorOptions.depth_sigma_scale, the factor on the depth measurement's "
        "sigma (default: the checkpoint's)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = p.parse_args()
    console = Console()
    out = report(run(args), console)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
