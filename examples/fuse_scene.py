"""Multi-view fusion through the Python API: dataset -> distributions -> fused scene -> scores + .rrd.

Run: .venv/bin/python examples/fuse_scene.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

from eprogdr.bop.dataset import BopDataset
from eprogdr.metrics.evaluate import evaluate
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from eprogdr.synth import SynthConfig, generate_dataset
from sceneopt.outputs.export import save_scene_json, scene_to_pose_estimates
from sceneopt.outputs.viz import save_scenes_rrd
from sceneopt.pipeline import build_problems, optimize_scenes


def main(out: Path) -> None:
    root = generate_dataset(
        out / "dataset", SynthConfig(n_scenes=1, views=4, width=320, height=240, seed=3), show_progress=False
    )
    ds = BopDataset(root)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=0)
    problems, reports = build_problems(ds, "test", dets, cameras="unknown")
    solved = optimize_scenes(problems, reports, method="max-sum")
    save_scene_json(out / "scene.json", [s.estimate for s in solved])
    save_scenes_rrd(out / "scene.rrd", [(s.problem, s.estimate) for s in solved], models=ds.models())
    estimates = [e for s in solved for e in scene_to_pose_estimates(s.estimate, s.problem)]
    scores = evaluate(ds, "test", estimates, progress=False)
    for s in solved:
        print(
            f"scene {s.estimate.scene_id}: {len(s.estimate.objects)} objects, "
            f"{len(s.estimate.cameras)} cameras, view groups {s.estimate.view_groups}"
        )
    print(
        f"AR {scores.overall.ar:.3f} (VSD {scores.overall.ar_vsd:.3f}, MSSD {scores.overall.ar_mssd:.3f}, "
        f"MSPD {scores.overall.ar_mspd:.3f})"
    )
    print(f"open the scene with: sceneopt view {out / 'scene.rrd'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("fuse_scene_out"))
