"""Live fusion and the next best view on a crowded scene: seconds per added view by stage, and the
ranking of the default candidates, against their targets (fusion and logging <= 1 s per view; ``sceneopt
next-view`` <= 30 s for a 10-object scene).

    eprogdr synth DATA --split test --scenes 1 --views 8 --seed 6061 --config ten.yaml
    # ten.yaml: objects_per_scene: [10, 10]
    python bench/live.py --scene DATA/test/000000 [--depth] [--threads 1] [--samples 512]

The views are added one at a time to a ``LiveScene`` (known cameras, the shipped demo detector and
estimator, max-sum on iSAM2) that logs to a ``LiveRecording`` (the ``.rrd`` rewritten after each view,
as ``sceneopt live`` does). Per view: detect and estimate (the network, printed apart), fuse
(association and the iSAM2 update) and log. Then the same scene through ``sceneopt run`` and
``sceneopt next-view RUN --k 3`` as a user runs them (the command's wall time, start-up included), and
``LiveScene.next_best_views(k=3)`` in process (the ranking alone).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# bench/sceneopt.py is named like the package: drop this folder from sys.path so that `sceneopt`
# is the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from eprogdr.bop.images import read_depth, read_rgb  # noqa: E402
from eprogdr.detector import Detector  # noqa: E402
from eprogdr.estimator import Estimator, EstimatorOptions  # noqa: E402
from sceneopt.inputs.images import load_image_set  # noqa: E402
from sceneopt.job.inputs import resolve_models  # noqa: E402
from sceneopt.live import LiveRecording, LiveScene  # noqa: E402

TARGET_FUSE_AND_LOG_S = 1.0
TARGET_NEXT_VIEW_S = 30.0


def _command(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", type=Path, required=True, help="a scene folder (BOP test scene or images)")
    p.add_argument("--depth", action="store_true", help="give the views their depth images")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--samples", type=int, default=512)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    console = Console()

    images = load_image_set(args.scene)
    models, _ = resolve_models("demo", images)
    est = Estimator.from_checkpoint("demo", models=models, options=EstimatorOptions(num_samples=args.samples))
    det = Detector.from_checkpoint("demo")
    n_objects = len({(g.obj_id, i) for r in images.records.values() for i, g in enumerate(r.gt)}) or None
    table = Table(title=f"bench/live.py: {args.scene} ({len(images.im_ids)} views), seconds per added view")
    for c in ("view", "boxes", "objects", "detect", "estimate", "fuse", "log", "fuse + log"):
        table.add_column(c, justify="right")
    worst = 0.0
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        recording = LiveRecording(Path(tmp) / "scene.rrd", models=models)
        scene = LiveScene(models, est, det, cameras="known")
        for im in images.im_ids:
            rec = images.records[im]
            depth = None
            if args.depth and rec.depth_path is not None and rec.camera.depth_scale is not None:
                depth = read_depth(rec.depth_path, rec.camera.depth_scale)
            scene.add_view(read_rgb(rec.rgb_path), rec.camera.K, rec.camera.T_world_cam, depth, view_id=im,
                           image_path=rec.rgb_path)
            r = scene.reports[-1]
            t_log = recording.log(scene) if r.added else 0.0
            s = r.seconds
            worst = max(worst, s["fuse"] + t_log)
            cells = [s["detect"], s["estimate"], s["fuse"], t_log, s["fuse"] + t_log]
            n_obj = len(scene.estimate.objects)
            table.add_row(str(im), str(r.n_boxes), str(n_obj), *[f"{x:.2f}" for x in cells])
        recording.close()
        console.print(table)
        t0 = time.perf_counter()
        best = scene.next_best_views(k=3)
        t_rank = time.perf_counter() - t0

        run_dir = Path(tmp) / "run"
        flags = ["--models", "demo", "--estimator", "demo", "--detector", "demo"]
        flags += ["--samples", str(args.samples)]
        subprocess.run([_command("sceneopt"), "run", str(args.scene), "--out", str(run_dir), *flags,
                        *([] if args.depth else ["--no-depth"])], check=True, capture_output=True)
        t0 = time.perf_counter()
        nv = subprocess.run([_command("sceneopt"), "next-view", str(run_dir), "--k", "3"], check=True,
                            capture_output=True, text=True)
        t_cli = time.perf_counter() - t0
    console.print(f"live scene: {len(scene.estimate.objects)} objects fused (ground truth: {n_objects} "
                  f"instances); ranking in process: {t_rank:.1f} s, best gain {best[0].gain:.2f}")
    console.print(nv.stdout.strip().splitlines()[0] if nv.stdout.strip() else "")
    checks = (
        (f"fusion + logging <= {TARGET_FUSE_AND_LOG_S} s per view (worst)", worst <= TARGET_FUSE_AND_LOG_S,
         f"{worst:.2f} s"),
        (f"sceneopt next-view <= {TARGET_NEXT_VIEW_S} s (wall, start-up included)",
         t_cli <= TARGET_NEXT_VIEW_S, f"{t_cli:.1f} s"),
    )
    for name, ok, val in checks:
        console.print(f"target {name}: {val}: {'ok' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
