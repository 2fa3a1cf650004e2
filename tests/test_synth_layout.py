"""Scene layout, cameras, textures and the scene_gt_info of truncated objects."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError
from eprogdr.geometry import is_rotation, look_at, transform_points
from eprogdr.render import RenderInstance, Shading, render_depth, render_scene
from eprogdr.synth.annotate import annotate
from eprogdr.synth.backdrop import Table, render_table
from eprogdr.synth.cameras import CameraRanges, intrinsics, random_cameras, ring_cameras
from eprogdr.synth.layout import (
    LayoutConfig,
    _footprint,
    _separated,
    catalog_entry,
    compute_stable,
    mug_feature_direction,
    sample_layout,
)
from eprogdr.synth.objects import demo_object
from eprogdr.synth.textures import PATTERNS, random_texture


@pytest.fixture(scope="module")
def catalog():
    models = [demo_object(i) for i in (3, 5, 6)]
    return [catalog_entry(m, mug_feature_direction(m) if m.obj_id == 6 else None) for m in models]


def test_intrinsics_have_the_requested_field_of_view():
    K = intrinsics(640, 480, 60.0)
    assert K[0, 0] == K[1, 1]
    assert 2 * math.degrees(math.atan(320 / K[0, 0])) == pytest.approx(60.0)
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)
    with pytest.raises(InputError, match="hfov"):
        intrinsics(640, 480, 200.0)


def test_cameras_stay_within_their_ranges():
    ranges = CameraRanges()
    rng = np.random.default_rng(0)
    for T in np.concatenate([random_cameras(rng, 20, ranges), ring_cameras(rng, 8, ranges)]):
        c = T[:3, 3]
        assert is_rotation(T[:3, :3])
        d = np.linalg.norm(c - np.array([0, 0, ranges.target_height]))
        assert (
            ranges.distance[0] - ranges.target_radius - 1e-9 <= d <= ranges.distance[1] + ranges.target_radius
        )
        assert c[2] > 0.1  # above the table
        assert T[:3, 2][2] < 0  # looking down
    ring = ring_cameras(np.random.default_rng(1), 6, ranges)
    az = np.sort(np.mod(np.arctan2(ring[:, 1, 3], ring[:, 0, 3]), 2 * np.pi))
    gaps = np.diff(np.r_[az, az[0] + 2 * np.pi])
    assert gaps.max() < 2 * np.pi / 6 + 2 * ranges.azimuth_jitter + 1e-9  # the views surround the table


def test_camera_ranges_are_validated():
    with pytest.raises(InputError, match="elevation"):
        CameraRanges(elevation=(0.2, 1.6))
    with pytest.raises(InputError, match="distance"):
        CameraRanges(distance=(0.9, 0.5))


def test_stable_poses_rest_on_the_plane():
    box = trimesh.creation.box(extents=(0.1, 0.06, 0.02))
    st = compute_stable(box)
    assert st.probabilities.sum() == pytest.approx(1.0)
    for T in st.transforms:
        z = transform_points(T, np.asarray(box.vertices))[:, 2]
        assert z.min() == pytest.approx(0.0, abs=1e-12)
    # the flat face is the most likely resting side: height 2 cm
    top = transform_points(st.transforms[np.argmax(st.probabilities)], np.asarray(box.vertices))[:, 2].max()
    assert top == pytest.approx(0.02, abs=1e-9)


def test_layout_objects_rest_on_the_table_without_overlap(catalog):
    by_id = {e.model.obj_id: e for e in catalog}
    cfg = LayoutConfig(objects_per_scene=(6, 8), distractors_per_scene=(2, 3))
    for seed in range(4):
        layout = sample_layout(np.random.default_rng(seed), catalog, cfg)
        assert 6 <= len(layout.objects) <= 8 and 1 <= len(layout.distractors) <= 3
        prints = []
        for o in layout.objects:
            v = by_id[o.obj_id].model.vertices
            z = transform_points(o.T_world_obj, v)[:, 2]
            assert z.min() == pytest.approx(0.0, abs=1e-9)
            prints.append(_footprint(v, o.T_world_obj))
        for d in layout.distractors:
            v = np.asarray(d.mesh.vertices)
            assert transform_points(d.T_world_obj, v)[:, 2].min() == pytest.approx(0.0, abs=1e-9)
            prints.append(_footprint(v, d.T_world_obj))
        for i in range(len(prints)):
            for j in range(i):
                assert _separated(prints[i], prints[j], 0.0)
        # clustered around the table centre
        centres = np.array([o.T_world_obj[:2, 3] for o in layout.objects])
        assert np.linalg.norm(centres, axis=1).max() < cfg.max_radius + 0.15
    ids = [o.obj_id for s in range(6) for o in sample_layout(np.random.default_rng(s), catalog, cfg).objects]
    assert max(ids.count(i) for i in set(ids)) > 6  # several instances of one object


def test_mug_handle_direction_and_hiding():
    mug = demo_object(6)
    d = mug_feature_direction(mug)
    np.testing.assert_allclose(d, [1.0, 0.0, 0.0], atol=0.01)  # objects.py builds the handle on +x
    entry = catalog_entry(mug, d)
    cams = np.array([[0.8, 0.3, 0.4]])
    hidden = 0
    for seed in range(30):
        layout = sample_layout(
            np.random.default_rng(seed),
            [entry],
            LayoutConfig(objects_per_scene=(1, 1), distractors_per_scene=(0, 0)),
            hide_features_from=cams,
        )
        T = layout.objects[0].T_world_obj
        if T[2, 2] < 0.999:
            continue  # only an upright mug is turned
        handle = T[:3, :3] @ d
        away = T[:2, 3] - cams[0, :2]
        cos = handle[:2] @ away / np.linalg.norm(away)
        hidden += cos > 0.999
    assert 3 <= hidden <= 27  # about half of the upright mugs turn their handle away from the camera


def test_layout_reports_a_table_too_small(catalog):
    cfg = LayoutConfig(
        objects_per_scene=(40, 40), distractors_per_scene=(0, 0), max_radius=0.1, attempts_per_object=30
    )
    with pytest.raises(InputError, match="objects_per_scene"):
        sample_layout(np.random.default_rng(0), catalog, cfg)
    with pytest.raises(InputError, match="objects_per_scene"):
        LayoutConfig(objects_per_scene=(3, 1))


@pytest.mark.parametrize("kind", PATTERNS)
def test_textures_are_deterministic_and_in_range(kind):
    a = random_texture(np.random.default_rng(5), 40, 60, kind)
    b = random_texture(np.random.default_rng(5), 40, 60, kind)
    assert a.shape == (40, 60, 3) and a.dtype == np.float32
    assert np.array_equal(a, b) and a.min() >= 0 and a.max() <= 1
    assert random_texture(np.random.default_rng(5), 40, 60, kind, downscale=2).shape == (40, 60, 3)


def test_table_depth_is_the_plane_depth():
    K = intrinsics(80, 60)
    T_world_cam = look_at(np.array([0.3, 0.2, 0.4]), np.zeros(3))
    tex = np.full((16, 16, 4), 200, np.uint8)
    img = render_table(
        Table(2.0, tex), np.zeros((60, 80, 3), np.uint8), K, T_world_cam, Shading(specular=0.2)
    )
    assert img.hit.all()
    # back-project every pixel with its depth: the points lie on z = 0 in the world
    v, u = np.mgrid[0:60, 0:80]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    pts = transform_points(T_world_cam, (rays * img.depth[..., None]).reshape(-1, 3))
    assert np.abs(pts[:, 2]).max() < 1e-5
    small = render_table(Table(0.02, tex), np.zeros((60, 80, 3), np.uint8), K, T_world_cam, Shading())
    assert 0 < small.hit.sum() < 200 and np.all(small.depth[~small.hit] == 0)


def test_truncated_object_counts_its_whole_silhouette():
    """px_count_all and bbox_obj include the part outside the image (the toolkit's 3x canvas)."""
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    W, H = 64, 48
    K = intrinsics(W, H)
    T = np.eye(4)
    T[:3, 3] = [0.26, 0.0, 0.5]  # right part beyond the image border
    inst = RenderInstance(mesh, T, 0)
    out = render_scene([inst], K, W, H, amodal=True)
    ann = annotate(out, [inst], [np.asarray(mesh.vertices)], K, out.depth)
    info = ann.infos[0]
    # reference: the object alone on the toolkit's 3x canvas
    K3 = K.copy()
    K3[0, 2] += W
    K3[1, 2] += H
    big = render_depth(mesh, T, K3, 3 * W, 3 * H) > 0
    ys, xs = np.nonzero(big)
    assert info.px_count_all == int(big.sum()) > int(out.amodal_masks[0].sum())
    assert info.bbox_obj == (xs.min() - W, ys.min() - H, xs.max() - xs.min(), ys.max() - ys.min())
    assert info.bbox_obj[0] + info.bbox_obj[2] >= W
    assert info.px_count_visib == info.px_count_valid == int(out.amodal_masks[0].sum())
    assert info.visib_fract == pytest.approx(info.px_count_visib / info.px_count_all)


def test_occluded_object_info():
    near = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    far = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    K = intrinsics(64, 48)
    T_near, T_far = np.eye(4), np.eye(4)
    T_near[2, 3], T_far[2, 3] = 0.4, 0.7
    insts = [RenderInstance(far, T_far, 0), RenderInstance(near, T_near, 1)]
    out = render_scene(insts, K, 64, 48, amodal=True)
    ann = annotate(out, insts, [np.asarray(far.vertices), np.asarray(near.vertices)], K, out.depth)
    far_info, near_info = ann.infos
    assert near_info.visib_fract == 1.0
    assert 0 < far_info.visib_fract < 1
    assert far_info.px_count_visib == int(ann.visible[0].sum()) == int((ann.amodal[0] & ~ann.amodal[1]).sum())
    assert not np.any(ann.visible[0] & ann.visible[1])
    # fully hidden: -1 boxes
    T_hidden = np.eye(4)
    T_hidden[2, 3] = 0.9
    tiny = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    insts = [RenderInstance(tiny, T_hidden, 0), RenderInstance(far, T_far, 1)]
    out = render_scene(insts, K, 64, 48, amodal=True)
    info = annotate(out, insts[:1], [np.asarray(tiny.vertices)], K, out.depth).infos[0]
    assert info.px_count_all > 0 and info.px_count_visib == 0 and info.visib_fract == 0.0
    assert info.bbox_obj == info.bbox_visib == (-1, -1, -1, -1)


def test_object_model_vertices_match(catalog):
    # the catalogue's hull vertices bound the model: footprints computed from them are exact
    for e in catalog:
        m: ObjectModel = e.model
        T = e.stable.transforms[0]
        full = _footprint(m.vertices, T)
        hull = _footprint(e.footprint_vertices, T)
        assert np.allclose(np.sort(full, axis=0), np.sort(hull, axis=0))
