"""Ray-cast renderer: analytic depth, masks vs projected triangles, occlusion, xyz, colours."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, project_points, so3_exp, transform_points
from eprogdr.render import (
    ImageEffects,
    RenderInstance,
    Shading,
    SurfaceCache,
    plane_mesh,
    render_depth,
    render_scene,
)

W, H = 160, 120
K = np.array([[200.0, 0.0, 79.5], [0.0, 210.0, 59.5], [0.0, 0.0, 1.0]])
FLAT = Shading(light_intensity=0.0, ambient=1.0)  # rgb == albedo


def _pose(rotvec, t) -> np.ndarray:
    return make_pose(so3_exp(np.asarray(rotvec, dtype=np.float64)), np.asarray(t, dtype=np.float64))


def _pixel_dirs() -> np.ndarray:
    """(H, W, 3) K^-1 [u, v, 1] with pixel centres at integer coordinates."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([u, v, np.ones_like(u)], -1).astype(np.float64) @ np.linalg.inv(K).T


def _coloured_box(extents, rgb) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents)
    box.visual.vertex_colors = np.array([*rgb, 255], dtype=np.uint8)
    return box


def test_plane_depth_is_analytic():
    plane = plane_mesh(2.0, 2.0)
    T = _pose([0.4, -0.3, 0.1], [0.05, -0.02, 1.2])
    depth = render_depth(plane, T, K, W, H)
    n = T[:3, 2]  # plane normal (object z) in the camera frame
    d = _pixel_dirs()
    expected = (n @ T[:3, 3]) / (d @ n)  # z of the ray X = z * K^-1 [u, v, 1] on the plane
    assert (depth > 0).all()
    np.testing.assert_allclose(depth, expected, rtol=2e-6)


def test_sphere_depth_is_analytic():
    r = 0.08
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=r)
    c = np.array([0.02, -0.01, 0.6])
    depth = render_depth(sphere, _pose([0.3, 0.2, 0.1], c), K, W, H)
    d = _pixel_dirs()
    d_unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = d_unit @ c
    disc = b**2 - c @ c + r**2
    inside = disc > (0.1 * r) ** 2  # away from the silhouette, where the polyhedron differs most
    t = b - np.sqrt(np.where(disc > 0, disc, 0))
    expected = t * d_unit[..., 2]
    # The inscribed polyhedron lies between the spheres of radius r - s and r (s: its sagitta), so
    # along each ray its hit lies between the hits of those two spheres.
    sagitta = r - np.abs((sphere.face_normals * sphere.triangles[:, 0]).sum(1)).min()
    assert (depth[inside] > 0).all()
    err = depth[inside] - expected[inside]
    disc_inner = np.maximum(disc[inside] - 2 * r * sagitta + sagitta**2, 0.0)
    bound = (np.sqrt(disc[inside]) - np.sqrt(disc_inner)) * d_unit[..., 2][inside]
    assert err.min() > -1e-6 and (err <= bound + 1e-6).all()
    assert err.max() > 0.1 * sagitta  # the bound is not vacuous
    assert (depth[disc < 0] == 0).all()


def _raster_triangles(mesh: trimesh.Trimesh, T: np.ndarray, K: np.ndarray = K) -> np.ndarray:
    """(H, W) bool: pixel centres inside the union of the projected triangles (all in front)."""
    uv = project_points(K, transform_points(T, mesh.vertices))[mesh.faces]  # (F, 3, 2)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    p = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
    covered = np.zeros(len(p), dtype=bool)
    for a, b, c in uv:

        def side(p0, p1):
            return (p1[0] - p0[0]) * (p[:, 1] - p0[1]) - (p1[1] - p0[1]) * (p[:, 0] - p0[0])

        s1, s2, s3 = side(a, b), side(b, c), side(c, a)
        covered |= ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    return covered.reshape(H, W)


def _border(mask: np.ndarray) -> np.ndarray:
    """Pixels within 1 px (8-neighbourhood) of a change of the mask."""
    pad = np.pad(mask, 1, mode="edge")
    near = np.zeros_like(mask)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            near |= pad[1 + dv : 1 + dv + H, 1 + du : 1 + du + W] != mask
    return near


def test_amodal_mask_matches_projected_triangles():
    mesh = trimesh.creation.cylinder(0.04, 0.1, sections=24)
    T = _pose([0.9, 0.4, -0.2], [0.01, 0.02, 0.45])
    out = render_scene([RenderInstance(mesh, T, 7)], K, W, H)
    mask = out.amodal_masks[0]
    raster = _raster_triangles(mesh, T)
    assert mask.sum() > 500
    disagree = mask != raster
    assert not (disagree & ~_border(raster)).any()
    # Every projected vertex lands in (or within 1 px of) the mask.
    uv = np.rint(project_points(K, transform_points(T, mesh.vertices))).astype(int)
    grown = mask | _border(mask)
    assert grown[uv[:, 1], uv[:, 0]].all()
    np.testing.assert_array_equal(out.instance_ids, [7])
    # Alone, the visible mask is the amodal mask, and depth is set exactly there.
    np.testing.assert_array_equal(out.visible_mask(0), mask)
    np.testing.assert_array_equal(out.depth > 0, mask)


def test_skewed_intrinsics_mask_matches_projected_triangles():
    K_skew = K.copy()
    K_skew[0, 1] = 25.0
    mesh = trimesh.creation.box((0.05, 0.08, 0.03))
    T = _pose([0.4, -0.6, 0.2], [-0.08, 0.0, 0.4])  # near the left border, where skew shifts most
    mask = render_depth(mesh, T, K_skew, W, H) > 0
    raster = _raster_triangles(mesh, T, K_skew)
    assert mask.sum() > 300
    assert not ((mask != raster) & ~_border(raster)).any()


def test_bbox_fast_path_matches_full_image_cast_with_truncation():
    """render_depth casts only the projected bbox; compare with trimesh casting every pixel."""
    mesh = trimesh.creation.capsule(height=0.1, radius=0.03)
    T = _pose([0.2, 1.0, 0.3], [0.17, 0.05, 0.5])  # partly outside the right image border
    depth = render_depth(mesh, T, K, W, H)
    d = _pixel_dirs().reshape(-1, 3)
    d_unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    cam_mesh = mesh.copy()
    cam_mesh.apply_transform(T)
    locations, index_ray, _ = cam_mesh.ray.intersects_location(
        np.zeros_like(d_unit), d_unit, multiple_hits=False
    )
    reference = np.zeros(H * W)
    reference[index_ray] = locations[:, 2]
    reference = reference.reshape(H, W)
    both = (depth > 0) & (reference > 0)
    assert depth[:, -1].any() and both.sum() > 300
    assert not ((depth > 0) != (reference > 0))[~_border(reference > 0)].any()
    # Embree works in float32: at grazing incidence a few pixels differ by micrometres (depth
    # PNGs store 0.1 mm steps).
    np.testing.assert_allclose(depth[both], reference[both], atol=1e-5)
    assert np.median(np.abs(depth[both] - reference[both])) < 1e-6


def test_occlusion_order_and_visible_subset_of_amodal():
    near_box = _coloured_box((0.06, 0.06, 0.06), (255, 0, 0))
    far_box = _coloured_box((0.1, 0.1, 0.1), (0, 0, 255))
    T_near = _pose([0.1, 0.2, 0.0], [0.0, 0.0, 0.4])
    T_far = _pose([0.0, 0.3, 0.2], [0.02, 0.01, 0.6])
    for order in ((0, 1), (1, 0)):
        instances = [RenderInstance(near_box, T_near, 1), RenderInstance(far_box, T_far, 2)]
        instances = [instances[k] for k in order]
        out = render_scene(instances, K, W, H, shading=FLAT)
        i_near = order.index(0)
        i_far = order.index(1)
        visible = out.visible_masks()
        assert (visible <= out.amodal_masks).all()
        overlap = out.amodal_masks[i_near] & out.amodal_masks[i_far]
        assert overlap.sum() > 100
        assert (out.instance_index[overlap] == i_near).all()
        assert (out.rgb[overlap] == [255, 0, 0]).all()
        only_far = out.amodal_masks[i_far] & ~out.amodal_masks[i_near]
        assert (out.instance_index[only_far] == i_far).all()
        assert (out.rgb[only_far] == [0, 0, 255]).all()
        np.testing.assert_array_equal(out.amodal_masks[i_far], render_depth(far_box, T_far, K, W, H) > 0)
        none = ~out.amodal_masks.any(0)
        assert (out.instance_index[none] == -1).all() and (out.depth[none] == 0).all()
        assert (out.rgb[none] == 0).all() and (out.xyz[none] == 0).all()


def test_xyz_reprojects_to_pixel_and_depth():
    mesh = trimesh.creation.torus(0.05, 0.02)
    table = plane_mesh(1.0, 1.0)
    T = _pose([1.0, 0.3, 0.5], [0.0, 0.01, 0.5])
    T_table = _pose([np.pi, 0.0, 0.0], [0.0, 0.0, 0.75])
    out = render_scene([RenderInstance(table, T_table, 0), RenderInstance(mesh, T, 1)], K, W, H)
    for i, T_i in enumerate((T_table, T)):
        rows, cols = np.nonzero(out.instance_index == i)
        assert len(rows) > 100
        p_cam = transform_points(T_i, out.xyz[rows, cols].astype(np.float64))
        uv = project_points(K, p_cam)
        np.testing.assert_allclose(uv[:, 0], cols, atol=2e-3)
        np.testing.assert_allclose(uv[:, 1], rows, atol=2e-3)
        np.testing.assert_allclose(p_cam[:, 2], out.depth[rows, cols], rtol=1e-6)
    # xyz of the torus lies on the torus (object frame): distance to the tube centre circle = 0.02.
    rows, cols = np.nonzero(out.instance_index == 1)
    p = out.xyz[rows, cols].astype(np.float64)
    ring = np.hypot(p[:, 0], p[:, 1]) - 0.05
    np.testing.assert_allclose(np.hypot(ring, p[:, 2]), 0.02, atol=1e-3)


def test_render_depth_equals_scene_depth_for_one_object():
    mesh = trimesh.creation.cone(0.04, 0.09)
    T = _pose([0.5, -0.8, 0.3], [0.01, -0.02, 0.35])
    out = render_scene([RenderInstance(mesh, T, 3)], K, W, H)
    np.testing.assert_array_equal(render_depth(mesh, T, K, W, H), out.depth)


def test_vertex_colours_are_interpolated():
    """A quad whose corners are red, green, blue, white, seen fronto-parallel with flat light."""
    quad = plane_mesh(0.2, 0.2)
    colours = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 255]], np.uint8)
    quad.visual.vertex_colors = colours
    T = _pose([np.pi, 0, 0], [0, 0, 0.5])  # object z faces the camera
    out = render_scene([RenderInstance(quad, T, 0)], K, W, H, shading=FLAT)
    hit = out.instance_index == 0
    rows, cols = np.nonzero(hit)
    xyz = out.xyz[rows, cols].astype(np.float64)
    # Expected: barycentric interpolation over the two triangles (0,1,2) and (0,2,3).
    s = (xyz[:, 0] + 0.1) / 0.2
    t = (xyz[:, 1] + 0.1) / 0.2
    c = colours[:, :3].astype(np.float64)
    lower = s >= t  # triangle (0, 1, 2): corner weights (1 - s, s - t, t)
    expected = np.where(
        lower[:, None],
        (1 - s)[:, None] * c[0] + (s - t)[:, None] * c[1] + t[:, None] * c[2],
        (1 - t)[:, None] * c[0] + (t - s)[:, None] * c[3] + s[:, None] * c[2],
    )
    assert np.abs(out.rgb[rows, cols].astype(np.float64) - expected).max() <= 1.0
    # The quad faces the camera: normals are (0, 0, -1) in the camera frame.
    np.testing.assert_allclose(out.normals[hit], np.tile([0, 0, -1.0], (hit.sum(), 1)), atol=1e-6)


def test_uv_texture_and_colour_override_and_background():
    checker = np.zeros((2, 2, 3), dtype=np.uint8)
    checker[0, 0] = checker[1, 1] = (250, 250, 250)
    checker[0, 1] = checker[1, 0] = (10, 200, 30)
    # Nearest-looking result away from tile edges: big texture made of the 2x2 checker.
    texture = np.kron(checker, np.ones((32, 32, 1), dtype=np.uint8))
    plane = plane_mesh(0.2, 0.2, texture=texture, texture_repeat=1.0)
    T = _pose([np.pi, 0, 0], [0, 0, 0.5])
    background = np.full((H, W, 3), 77, dtype=np.uint8)
    out = render_scene([RenderInstance(plane, T, 0)], K, W, H, shading=FLAT, background=background)
    rows, cols = np.nonzero(out.instance_index == 0)
    xyz = out.xyz[rows, cols]
    u = (xyz[:, 0] + 0.1) / 0.2
    v = (xyz[:, 1] + 0.1) / 0.2
    away = (
        (np.abs(u - 0.5) > 0.05)
        & (np.abs(v - 0.5) > 0.05)
        & (u > 0.05)
        & (u < 0.95)
        & (v > 0.05)
        & (v < 0.95)
    )
    # Image row 0 of the texture is v = 1 (top); column 0 is u = 0.
    tex_row = (v < 0.5).astype(int)
    tex_col = (u >= 0.5).astype(int)
    np.testing.assert_array_equal(out.rgb[rows, cols][away], checker[tex_row, tex_col][away])
    assert (out.rgb[out.instance_index == -1] == 77).all()
    # A colour override replaces the texture.
    out2 = render_scene([RenderInstance(plane, T, 0, color=(1, 2, 3))], K, W, H, shading=FLAT)
    assert (out2.rgb[out2.instance_index == 0] == [1, 2, 3]).all()


def test_lambert_shading_follows_light_direction():
    plane = plane_mesh(0.3, 0.3)  # vertex colour (160, 160, 160)
    T = _pose([np.pi, 0, 0], [0, 0, 0.5])
    head_on = Shading(light_direction=(0, 0, -1), light_intensity=0.5, ambient=0.25)
    grazing = Shading(light_direction=(1, 0, -1), light_intensity=0.5, ambient=0.25)
    a = render_scene([RenderInstance(plane, T, 0)], K, W, H, shading=head_on).rgb[60, 80]
    b = render_scene([RenderInstance(plane, T, 0)], K, W, H, shading=grazing).rgb[60, 80]
    np.testing.assert_array_equal(a, np.rint(160 * 0.75) * np.ones(3))
    np.testing.assert_array_equal(b, np.rint(160 * (0.25 + 0.5 / np.sqrt(2))) * np.ones(3))
    shiny = Shading(light_direction=(0, 0, -1), light_intensity=0.5, ambient=0.25, specular=0.3)
    c = render_scene([RenderInstance(plane, T, 0)], K, W, H, shading=shiny).rgb[60, 80]
    assert (c > a).all()


def test_effects_are_deterministic_given_rng():
    mesh = _coloured_box((0.1, 0.08, 0.05), (120, 60, 200))
    inst = [RenderInstance(mesh, _pose([0.3, 0.4, 0.5], [0, 0, 0.4]), 0)]
    fx = ImageEffects(noise_std=4.0, blur_sigma=0.8)
    a = render_scene(inst, K, W, H, shading=Shading(), effects=fx, rng=np.random.default_rng(5)).rgb
    b = render_scene(inst, K, W, H, shading=Shading(), effects=fx, rng=np.random.default_rng(5)).rgb
    c = render_scene(inst, K, W, H, shading=Shading(), effects=fx, rng=np.random.default_rng(6)).rgb
    clean = render_scene(inst, K, W, H, shading=Shading()).rgb
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    assert 2.0 < np.abs(a.astype(float) - clean).mean() < 10.0


def test_objects_behind_or_around_the_camera():
    box = _coloured_box((0.1, 0.1, 0.1), (255, 255, 255))
    behind = render_depth(box, _pose([0, 0, 0], [0, 0, -0.5]), K, W, H)
    assert not behind.any()
    # A floor 10 cm below the camera, reaching from behind it to the front: its projected bbox is
    # unbounded, only its part in front is seen, and depth there is analytic.
    plane = plane_mesh(4.0, 4.0)
    T = _pose([np.pi / 2 - 0.1, 0, 0], [0, 0.1, 0.0])
    depth = render_depth(plane, T, K, W, H)
    n = T[:3, 2]
    denom = _pixel_dirs() @ n
    expected = np.where(denom < 0, (n @ T[:3, 3]) / np.where(denom < 0, denom, -1.0), 0.0)
    expected[expected > 4.0] = 0.0  # beyond the plane's far edge (its z extent is < 2 m)
    hit = depth > 0
    assert hit[-1].all() and not hit[0].any()
    np.testing.assert_allclose(depth[hit], expected[hit], rtol=1e-5)
    out = render_scene([], K, W, H, shading=Shading())
    assert out.amodal_masks.shape == (0, H, W) and (out.instance_index == -1).all()


def test_cache_reuses_and_rebuilds():
    cache = SurfaceCache()
    box = _coloured_box((0.1, 0.1, 0.1), (255, 255, 255))
    T = _pose([0, 0, 0], [0, 0, 0.5])
    d1 = render_depth(box, T, K, W, H, cache=cache)
    render_depth(box, T, K, W, H, cache=cache)
    assert len(cache) == 1
    box.apply_translation([0, 0, 0.1])  # in-place edit: must not reuse the old BVH
    d2 = render_depth(box, T, K, W, H, cache=cache)
    assert d2[60, 80] == pytest.approx(d1[60, 80] + 0.1, abs=1e-6)
    box.visual.vertex_colors = np.array([0, 255, 0, 255], dtype=np.uint8)  # recoloured in place
    out = render_scene([RenderInstance(box, T, 0)], K, W, H, shading=FLAT, cache=cache)
    assert (out.rgb[out.instance_index == 0] == [0, 255, 0]).all()
    assert len(cache) == 1
    del box
    import gc

    gc.collect()
    assert len(cache) == 0


def test_amodal_false_and_normals_on_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    c = np.array([0.0, 0.0, 0.4])
    out = render_scene([RenderInstance(sphere, _pose([0, 0, 0], c), 0)], K, W, H, amodal=False)
    assert out.amodal_masks is None and out.rgb is None
    rows, cols = np.nonzero(out.instance_index == 0)
    p = out.xyz[rows, cols]
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)  # T has identity rotation
    # Smooth (interpolated) normals are close to the true sphere normal.
    assert (np.einsum("ij,ij->i", out.normals[rows, cols], radial) > 0.995).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"K": np.eye(2)}, "K: expected a finite \\(3, 3\\)"),
        ({"K": np.diag([-1.0, 1.0, 1.0])}, "K: expected fx > 0"),
        ({"width": 0}, "width: expected a positive integer"),
        ({"height": 2.5}, "height: expected a positive integer"),
        ({"background": np.zeros((H, W), np.uint8)}, "background: expected \\(120, 160, 3\\) uint8"),
        ({"effects": ImageEffects(noise_std=1.0)}, "effects: image effects need an rgb image"),
        ({"effects": ImageEffects(noise_std=1.0), "shading": Shading()}, "rng: a numpy Generator is needed"),
    ],
)
def test_bad_render_arguments(kwargs, match):
    box = _coloured_box((0.1, 0.1, 0.1), (255, 255, 255))
    args = {"K": K, "width": W, "height": H}
    args.update(kwargs)
    inst = [RenderInstance(box, _pose([0, 0, 0], [0, 0, 0.5]), 0)]
    with pytest.raises(InputError, match=match):
        render_scene(inst, args.pop("K"), args.pop("width"), args.pop("height"), **args)


def test_bad_poses_meshes_and_parameters():
    box = _coloured_box((0.1, 0.1, 0.1), (255, 255, 255))
    bad = _pose([0, 0, 0], [0, 0, 0.5])
    bad[:3, :3] *= 2.0
    with pytest.raises(
        InputError, match=r"instances\[1\].T_cam_obj: not a rigid transform: its rotation block"
    ):
        good = invert_pose(_pose([0.1, 0.2, 0.3], [0, 0, -0.5]))
        render_scene([RenderInstance(box, good, 0), RenderInstance(box, bad, 1)], K, W, H)
    with pytest.raises(InputError, match="T_cam_obj: expected a finite \\(4, 4\\) pose"):
        render_depth(box, np.full((4, 4), np.nan), K, W, H)
    with pytest.raises(InputError, match="mesh: expected a trimesh.Trimesh"):
        render_depth("box.ply", np.eye(4), K, W, H)
    with pytest.raises(InputError, match="instances\\[0\\]: expected a RenderInstance"):
        render_scene([box], K, W, H)
    with pytest.raises(InputError, match="ambient: must be a finite number >= 0"):
        Shading(ambient=-1.0)
    with pytest.raises(InputError, match="light_direction: expected a finite non-zero 3-vector"):
        Shading(light_direction=(0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="size_x: must be a finite number > 0"):
        plane_mesh(0.0, 1.0)
    with pytest.raises(InputError, match="noise_std: must be a finite number >= 0"):
        ImageEffects(noise_std=-2.0)


def test_planar_closed_form_matches_embree_path():
    """A 2-face plane takes the closed-form path, a subdivided one (> 16 faces) goes through Embree."""
    texture = np.random.default_rng(3).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    coarse = plane_mesh(0.6, 0.4, texture=texture, texture_repeat=2.0)
    v, f = coarse.vertices, coarse.faces
    uv = coarse.visual.uv
    for _ in range(3):
        v, f, uv = _subdivide_with_uv(v, f, uv)
    fine = trimesh.Trimesh(
        v, f, visual=trimesh.visual.TextureVisuals(uv=uv, material=coarse.visual.material), process=False
    )
    cache = SurfaceCache()
    assert cache.get(coarse).plane is not None and cache.get(fine).plane is None
    T = _pose([2.4, 0.3, -0.2], [0.03, -0.02, 0.5])
    a = render_scene([RenderInstance(coarse, T, 0)], K, W, H, shading=Shading(), cache=cache)
    b = render_scene([RenderInstance(fine, T, 0)], K, W, H, shading=Shading(), cache=cache)
    both = (a.instance_index == 0) & (b.instance_index == 0)
    assert both.sum() > 0.5 * W * H
    assert not ((a.instance_index == 0) != (b.instance_index == 0))[~_border(a.instance_index == 0)].any()
    np.testing.assert_allclose(a.depth[both], b.depth[both], rtol=1e-5)
    np.testing.assert_allclose(a.xyz[both], b.xyz[both], atol=1e-5)
    np.testing.assert_allclose(a.normals[both], b.normals[both], atol=1e-5)
    assert np.abs(a.rgb[both].astype(int) - b.rgb[both]).max() <= 1


def _subdivide_with_uv(v, f, uv):
    """Midpoint subdivision carrying UVs along (a plane's UVs are affine in position)."""
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    v2 = np.vstack([v, v[uniq].mean(1)])
    uv2 = np.vstack([uv, uv[uniq].mean(1)])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    f2 = np.concatenate(
        [np.stack(x, 1) for x in ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))]
    )
    return v2, f2, uv2


def test_pbr_base_colour_texture_and_factor():
    image = np.full((4, 4, 3), 200, dtype=np.uint8)
    from PIL import Image

    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(image), baseColorFactor=[0.5, 1.0, 1.0, 1.0]
    )
    plane = plane_mesh(0.2, 0.2)
    plane.visual = trimesh.visual.TextureVisuals(
        uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), material=material
    )
    out = render_scene([RenderInstance(plane, _pose([np.pi, 0, 0], [0, 0, 0.5]), 0)], K, W, H, shading=FLAT)
    np.testing.assert_array_equal(out.rgb[60, 80], [100, 200, 200])


def test_bad_instance_fields():
    box = _coloured_box((0.1, 0.1, 0.1), (255, 255, 255))
    with pytest.raises(InputError, match="color: expected \\(r, g, b\\) in 0..255"):
        RenderInstance(box, np.eye(4), 0, color=(300, 0, 0))
    with pytest.raises(InputError, match="instance_id: expected an integer"):
        RenderInstance(box, np.eye(4), "a")
