"""BOP19 sanity references (ground truth scores AR = 1, ...) on the shared synthetic dataset (clutter,
symmetries)."""

from __future__ import annotations

import numpy as np

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.results import PoseEstimate, read_results_csv, write_results_csv
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.metrics import evaluate, ground_truth_estimates


def test_ground_truth_scores_one_and_symmetric_equivalents_score_one_on_mssd_mspd(
    tiny_multiview_dataset, tmp_path
):
    ds = BopDataset(tiny_multiview_dataset)
    csv = tmp_path / "gt_tiny-test.csv"
    write_results_csv(csv, ground_truth_estimates(ds, "test"))
    gt = read_results_csv(csv)
    scores = evaluate(ds, "test", gt, progress=False)
    o = scores.overall
    assert (o.ar, o.ar_vsd, o.ar_mssd, o.ar_mspd, o.add_s_01d) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert o.n_targets == sum(t.inst_count for t in ds.test_targets()) == len(gt)
    assert all(r.ar == 1.0 for r in scores.per_object)

    models = ds.eval_models()
    assert any(m.symmetries_continuous for m in models.values())
    assert any(len(m.symmetries_discrete) for m in models.values())
    rng = np.random.default_rng(0)
    sym = []
    for e in gt:
        S = symmetry_transforms(models[e.obj_id])
        sym.append(PoseEstimate(e.scene_id, e.im_id, e.obj_id, 1.0, e.T_cam_obj @ S[rng.integers(len(S))]))
    o = evaluate(ds, "test", sym, progress=False).overall
    assert o.ar_mssd == 1.0 and o.ar_mspd == 1.0 and o.add_s_01d == 1.0
    assert o.ar_vsd >= 0.989  # the toolkit's reference for random symmetric equivalents
