"""bench/sceneopt.py's view-dependent scenario: every instance is clear (its mode right) in exactly
its most visible view and ambiguous (the wrong mode on top) in every other view that sees it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.metrics.pose_errors import mssd

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    # The script is named like the package (sceneopt): load it under another module name.
    spec = importlib.util.spec_from_file_location("bench_sceneopt", ROOT / "bench" / "sceneopt.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_view_dependent_instances_are_clear_in_their_most_visible_view_only(tiny_multiview_dataset):
    bench = _bench()
    ds = BopDataset(tiny_multiview_dataset)
    dets = bench.view_dependent_distributions(ds, "test", seed=0)
    models = ds.models()
    by_image: dict[tuple[int, int], list] = {}
    for d in dets:
        by_image.setdefault((d.scene_id, d.im_id), []).append(d.distribution)
    checked = 0
    for sid in ds.scene_ids("test"):
        scene = ds.scene("test", sid)
        records = [scene.images[i] for i in sorted(scene.images)]
        instance_ids = bench._instance_ids(records)
        best: dict[int, tuple[float, int]] = {}  # instance id -> (visib_fract, im_id) of its clear view
        for rec, ids in zip(records, instance_ids, strict=True):
            assert len(set(ids)) == len(ids)  # one id per instance within an image
            for g, i in zip(rec.gt, ids, strict=True):
                if g.info.visib_fract > best.get(i, (-1.0, -1))[0]:
                    best[i] = (g.info.visib_fract, rec.im_id)
        seen: dict[int, list[tuple[int, bool]]] = {}  # instance id -> [(im_id, mode is right)]
        for rec, ids in zip(records, instance_ids, strict=True):
            for g, i in zip(rec.gt, ids, strict=True):
                m = models[g.obj_id]
                # The distribution about this instance: same label, centre within a third of the
                # diameter (depth noise moves it ~1 cm; the instances of a scene stand further apart).
                near = [
                    p
                    for p in by_image.get((sid, rec.im_id), [])
                    if p.obj_id == g.obj_id
                    and np.linalg.norm(p.mode[:3, 3] - g.T_cam_obj[:3, 3]) < m.diameter / 3
                ]
                if not near:
                    continue  # not visible enough to be detected
                assert len(near) == 1
                # Right or wrong by the rotation: the mode's centre moves with the depth noise (~1 cm,
                # more than 0.1 d of the small objects), the wrong mode turns the object by >= 90°.
                mode = near[0].mode.copy()
                mode[:3, 3] = g.T_cam_obj[:3, 3]
                err = float(mssd(mode, g.T_cam_obj, m.vertices, symmetry_transforms(m)))
                seen.setdefault(i, []).append((rec.im_id, err < 0.1 * m.diameter))
        for i, views in seen.items():
            assert [right for _, right in views] == [im == best[i][1] for im, _ in views]
            checked += len(views) > 1
    assert checked >= 4  # instances seen from several views: the scenario's point
