"""scene_gt_info of objects whose projection lies partly or wholly outside the image."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from eprogdr.render import RenderInstance, render_depth, render_scene
from eprogdr.synth.annotate import annotate
from eprogdr.synth.cameras import intrinsics


@pytest.mark.parametrize("offset", [(0.0, 0.3), (0.0, -0.3), (0.4, 0.0), (-0.4, 0.0), (0.4, 0.3)])
def test_object_wholly_outside_the_image_counts_its_silhouette_on_the_3x_canvas(offset):
    """Regression: a silhouette below/beside the image crashed the 3x-canvas count (train_pbr)."""
    mesh = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    W, H = 64, 48
    K = intrinsics(W, H)
    T = np.eye(4)
    T[:3, 3] = [offset[0], offset[1], 0.5]
    inst = RenderInstance(mesh, T, 0)
    out = render_scene([inst], K, W, H, amodal=True)
    assert not out.amodal_masks[0].any()
    info = annotate(out, [inst], [np.asarray(mesh.vertices)], K, out.depth).infos[0]
    K3 = K.copy()
    K3[0, 2] += W
    K3[1, 2] += H
    expected = int((render_depth(mesh, T, K3, 3 * W, 3 * H) > 0).sum())
    assert info.px_count_all == expected
    assert info.px_count_visib == 0 and info.visib_fract == 0.0
    assert info.bbox_obj == info.bbox_visib == (-1, -1, -1, -1)
