"""CPU renderer by ray casting with Embree (trimesh's ``RayMeshIntersector`` over ``embreex``).

One ray per pixel through the pixel centre (OpenCV convention: pixel (u, v) has its centre at
integer coordinates, its ray goes through ``K^-1 [u, v, 1]``). Every instance is cast on its own,
with the rays transformed into its object frame, against an Embree scene built once per mesh object
(:mod:`eprogdr.render.surface`), and only over the pixel box of its projected convex hull. That one
pass gives each instance's amodal mask (the object alone) and, by keeping the nearest hit per pixel,
the visible surface of the union. From the hit triangle and its barycentric coordinates come depth,
model-frame coordinates, shading normals and colour. Planar meshes with few faces (a table) are
intersected in closed form instead (:class:`eprogdr.render.surface.PlanarFaces`), with the same
outputs.

Why per-instance casting rather than one BVH per image: the amodal masks need a per-instance cast
anyway, so the z-buffer over those hits gives the visible surface for free, and nothing is rebuilt
per image (``bench/render_speed.py`` compares both ways: the per-image BVH is ~3x slower).

Not thread-safe (module-level caches); use processes for parallel rendering.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from eprogdr.errors import InputError
from eprogdr.geometry import check_pose
from eprogdr.render.effects import ImageEffects, apply_effects
from eprogdr.render.shading import Shading
from eprogdr.render.surface import DEFAULT_SURFACE_CACHE, SurfaceCache, SurfaceData, dot3


@dataclass(frozen=True, eq=False)
class RenderInstance:
    """One object instance to render.

    mesh: metres, object frame. T_cam_obj: (4, 4) metres, object -> camera (OpenCV camera frame).
    instance_id: the caller's id for it (kept in ``RenderOutput.instance_ids``).
    color: optional (r, g, b) 0..255 albedo that replaces the mesh's own colours (distractors).
    """

    mesh: trimesh.Trimesh
    T_cam_obj: np.ndarray
    instance_id: int
    color: tuple[int, int, int] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.instance_id, bool) or not isinstance(self.instance_id, int | np.integer):
            raise InputError(f"expected an integer, got {self.instance_id!r}", field="instance_id")
        if self.color is not None:
            c = np.asarray(self.color)
            if c.shape != (3,) or not np.isfinite(c).all() or (c < 0).any() or (c > 255).any():
                raise InputError(f"expected (r, g, b) in 0..255, got {self.color!r}", field="color")


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """What one ``render_scene`` call produces, for an (H, W) image and n instances.

    depth: (H, W) float32 metres along the camera z axis, 0 where no instance is hit.
    instance_index: (H, W) int32 index into the ``instances`` list of the visible surface, -1 none.
    xyz: (H, W, 3) float32 model-frame coordinates (metres) of the visible surface, 0 where none.
    normals: (H, W, 3) float32 unit shading normals in the camera frame, turned to face the camera;
        0 where none.
    rgb: (H, W, 3) uint8 when shading was given (background where nothing is hit), else None.
    amodal_masks: (n, H, W) bool, instance i rendered alone (inside the image), or None if
        ``amodal=False``.
    instance_ids: (n,) int64, ``instances[i].instance_id``.
    """

    depth: np.ndarray
    instance_index: np.ndarray
    xyz: np.ndarray
    normals: np.ndarray
    rgb: np.ndarray | None
    amodal_masks: np.ndarray | None
    instance_ids: np.ndarray

    def visible_mask(self, index: int) -> np.ndarray:
        """(H, W) bool: pixels where instance ``index`` is the visible surface."""
        return self.instance_index == index

    def visible_masks(self) -> np.ndarray:
        """(n, H, W) bool visible masks of all instances."""
        n = len(self.instance_ids)
        return self.instance_index[None, :, :] == np.arange(n, dtype=np.int32)[:, None, None]


@dataclass(frozen=True, eq=False)
class _Hits:
    """First hits of one instance over its pixel box [u0, u0 + w) x [v0, v0 + h).

    hit: (h, w) bool; z: (h, w) float32 camera depth (inf where no hit);
    prim: (h, w) int32 face id (-1); bu, bv: (h, w) float32 Embree barycentrics.
    """

    u0: int
    v0: int
    hit: np.ndarray
    z: np.ndarray
    prim: np.ndarray
    bu: np.ndarray
    bv: np.ndarray

    @property
    def window(self) -> tuple[slice, slice]:
        h, w = self.hit.shape
        return slice(self.v0, self.v0 + h), slice(self.u0, self.u0 + w)


def _check_camera(K: np.ndarray, width: int, height: int) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(f"expected a finite (3, 3) intrinsics matrix, got shape {K.shape}", field="K")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise InputError("expected fx > 0, fy > 0 and last row [0, 0, 1]", field="K")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
            raise InputError(f"expected a positive integer, got {value!r}", field=name)
    return K


def _pixel_box(surf: SurfaceData, T: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixel box (u0, u1, v0, v1), end-exclusive, holding the projection of the mesh's convex hull
    (or 3D bounding box), clipped to the image; None when it is empty or behind the camera."""
    pts = surf.hull @ T[:3, :3].T + T[:3, 3]
    z = pts[:, 2]
    if (z <= 0).all():
        return None
    if (z <= 1e-9).any():
        # Straddles the camera plane: the projection is unbounded; cast the whole image.
        return 0, width, 0, height
    uvw = pts @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    # Pixel centres are at integer coordinates; the floor/ceil margin keeps border pixels.
    u0 = max(int(np.floor(uv[:, 0].min())), 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 1, width)
    v0 = max(int(np.floor(uv[:, 1].min())), 0)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


@dataclass(frozen=True, eq=False)
class _RayGrid:
    """Per-pixel rays of one camera: dirs (3, H * W) float32 unit directions K^-1 [u, v, 1] / norm
    (channel-major, pixels row by row), and inv_norm (H, W) float32 = 1 / |K^-1 [u, v, 1]|
    (= the z component of dirs)."""

    dirs: np.ndarray
    inv_norm: np.ndarray


def _ray_terms(K_inv: np.ndarray, u0: int, u1: int, v0: int, v1: int):
    """For the pixels of a box: K^-1 [u, v, 1] = (x, y, 1) and 1 / |(x, y, 1)|, each (h, w) float64.
    One function for the cached full-image grid and for one-off boxes, so both give the same bits."""
    u = np.arange(u0, u1, dtype=np.float64)[None, :]
    v = np.arange(v0, v1, dtype=np.float64)[:, None]
    x = K_inv[0, 0] * u + (K_inv[0, 1] * v + K_inv[0, 2])
    y = np.broadcast_to(K_inv[1, 1] * v + K_inv[1, 2], x.shape)
    return x, y, 1.0 / np.sqrt(x * x + y * y + 1.0)


class _RayGrids:
    """The ray grids of the last few (K, width, height): consecutive images usually share them."""

    def __init__(self, max_entries: int = 4) -> None:
        self._max = max_entries
        self._grids: dict[tuple[bytes, int, int], _RayGrid] = {}

    def get(self, K_inv: np.ndarray, width: int, height: int) -> _RayGrid:
        key = (K_inv.tobytes(), width, height)
        grid = self._grids.get(key)
        if grid is None:
            x, y, inv_norm = _ray_terms(K_inv, 0, width, 0, height)
            dirs = np.stack([x * inv_norm, y * inv_norm, inv_norm]).reshape(3, -1)
            grid = _RayGrid(dirs=dirs.astype(np.float32), inv_norm=inv_norm.astype(np.float32))
            grid.dirs.flags.writeable = False
            grid.inv_norm.flags.writeable = False
            if len(self._grids) >= self._max:
                self._grids.pop(next(iter(self._grids)))
            self._grids[key] = grid
        return grid


_RAY_GRIDS = _RayGrids()


def _cast(
    surf: SurfaceData,
    T: np.ndarray,
    K: np.ndarray,
    K_inv: np.ndarray,
    width: int,
    height: int,
    grid: _RayGrid | None,
) -> _Hits | None:
    """First hits of one mesh at pose T over its pixel box. ``grid``: the image's cached rays, or
    None to compute the ray norms of the box only (one-off intrinsics, e.g. render_depth)."""
    box = _pixel_box(surf, T, K, width, height)
    if box is None:
        return None
    u0, u1, v0, v1 = box
    u = np.arange(u0, u1, dtype=np.float32)[None, :]
    v = np.arange(v0, v1, dtype=np.float32)[:, None]
    if grid is not None:
        inv_norm = grid.inv_norm[v0:v1, u0:u1]
    else:
        inv_norm = _ray_terms(K_inv, u0, u1, v0, v1)[2].astype(np.float32)
    shape = inv_norm.shape
    R = T[:3, :3]
    # Object-frame ray directions R^T K^-1 [u, v, 1] / norm, affine in (u, v) up to the cached
    # norm: cheaper than rotating each camera ray.
    M64 = R.T @ K_inv
    M = M64.astype(np.float32)
    if surf.plane is not None:
        z, prim, bu, bv = surf.plane.intersect_pixels(M64, -(R.T @ T[:3, 3]), u, v)
        return _Hits(u0=u0, v0=v0, hit=prim >= 0, z=z, prim=prim, bu=bu, bv=bv)
    d_obj = np.empty((*shape, 3), dtype=np.float32)
    for k in range(3):
        np.multiply(M[k, 0] * u + (M[k, 1] * v + M[k, 2]), inv_norm, out=d_obj[..., k])
    d_obj = d_obj.reshape(-1, 3)
    # trimesh's Embree wrapper shifts and scales the mesh to a ~100-unit box for float32
    # precision; apply the same to the one ray origin and call Embree directly, which skips the
    # wrapper's per-ray float64 copies.
    wrap = surf.embree
    origin = ((-(R.T @ T[:3, 3])) - wrap.origin) * wrap.scale
    o_obj = np.empty_like(d_obj)
    o_obj[:] = origin.astype(np.float32)
    res = wrap.scene.run(o_obj, d_obj, output=1)
    prim = res["primID"].reshape(shape)
    hit = prim >= 0
    # tfar is in the wrapper's scaled units along the unit direction, whose z is inv_norm.
    z = res["tfar"].reshape(shape) * np.float32(1.0 / wrap.scale) * inv_norm
    z[~hit] = np.inf
    return _Hits(
        u0=u0, v0=v0, hit=hit, z=z, prim=prim, bu=res["u"].reshape(shape), bv=res["v"].reshape(shape)
    )


def render_depth(
    mesh: trimesh.Trimesh,
    T_cam_obj: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    cache: SurfaceCache | None = None,
) -> np.ndarray:
    """Depth of one object alone: (height, width) float32 metres along camera z, 0 = no hit.

    Casts only the pixel box of the object's projected convex hull. K: (3, 3); T_cam_obj: (4, 4).
    Bit-identical to ``render_scene([RenderInstance(mesh, T_cam_obj, 0)], K, width, height).depth``.
    """
    K = _check_camera(K, width, height)
    T = check_pose(T_cam_obj, field="T_cam_obj")
    surf = (cache if cache is not None else DEFAULT_SURFACE_CACHE).get(mesh)
    depth = np.zeros((height, width), dtype=np.float32)
    hits = _cast(surf, T, K, np.linalg.inv(K), width, height, None)
    if hits is None or not hits.hit.any():
        return depth
    sel = hits.hit
    pts = surf.points(hits.prim[sel], hits.bu[sel], hits.bv[sel])
    depth[hits.window][sel] = _camera_z(pts, T)
    return depth


def _camera_z(pts_obj: np.ndarray, T: np.ndarray) -> np.ndarray:
    """pts_obj: (3, N) -> (N,) float32 camera z. Depth comes from the barycentric hit point (not
    Embree's float32 ray distance) so that depth and xyz agree; render_scene and render_depth share it."""
    z = dot3(pts_obj, T[2, :3].astype(np.float32))
    z += np.float32(T[2, 3])
    return z


def _interleave(planes: np.ndarray, height: int, width: int) -> np.ndarray:
    """(3, H * W) channel-major -> (H, W, 3) contiguous (OpenCV's merge is the fastest way here)."""
    return cv2.merge([planes[c].reshape(height, width) for c in range(3)])


def render_scene(
    instances: Sequence[RenderInstance],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    shading: Shading | None = None,
    amodal: bool = True,
    background: np.ndarray | None = None,
    effects: ImageEffects | None = None,
    rng: np.random.Generator | None = None,
    cache: SurfaceCache | None = None,
) -> RenderOutput:
    """Render all instances of one image in one pass (see :class:`RenderOutput`).

    K: (3, 3) pixels; width, height: image size. shading: light for ``rgb`` (None = no rgb).
    amodal: also return each instance's mask rendered alone. background: (H, W, 3) uint8 shown
    where nothing is hit (default black). effects: blur/noise applied to rgb, drawing from ``rng``
    (a ``numpy.random.Generator``; required when ``effects.noise_std > 0``). A table is just
    another instance (e.g. ``eprogdr.render.plane_mesh``).
    """
    K = _check_camera(K, width, height)
    if background is not None:
        background = np.asarray(background)
        if background.shape != (height, width, 3) or background.dtype != np.uint8:
            raise InputError(
                f"expected ({height}, {width}, 3) uint8, got {background.dtype} {background.shape}",
                field="background",
            )
    if effects is not None and shading is None:
        raise InputError("image effects need an rgb image: pass shading as well", field="effects")
    cache = cache if cache is not None else DEFAULT_SURFACE_CACHE
    K_inv = np.linalg.inv(K)
    n = len(instances)
    poses = []
    surfs = []
    for i, inst in enumerate(instances):
        if not isinstance(inst, RenderInstance):
            raise InputError(f"expected a RenderInstance, got {type(inst).__name__}", field=f"instances[{i}]")
        poses.append(check_pose(inst.T_cam_obj, field=f"instances[{i}].T_cam_obj"))
        surfs.append(cache.get(inst.mesh))

    grid = _RAY_GRIDS.get(K_inv, width, height)
    zbuf = np.full((height, width), np.inf, dtype=np.float32)
    index = np.full((height, width), -1, dtype=np.int32)
    amodal_masks = np.zeros((n, height, width), dtype=bool) if amodal else None
    all_hits: list[_Hits | None] = []
    for i, (surf, T) in enumerate(zip(surfs, poses, strict=True)):
        hits = _cast(surf, T, K, K_inv, width, height, grid)
        all_hits.append(hits)
        if hits is None:
            continue
        win = hits.window
        if amodal_masks is not None:
            amodal_masks[i][win] = hits.hit
        # Strictly nearer wins: on exact ties the earlier instance keeps the pixel. The window
        # slices are views, so the writes land in the full buffers.
        z_win = zbuf[win]
        nearer = hits.z < z_win
        np.copyto(z_win, hits.z, where=nearer)
        np.copyto(index[win], np.int32(i), where=nearer)

    # Per-pixel outputs are filled channel-major (3, H * W) and interleaved at the end.
    depth = np.zeros((height, width), dtype=np.float32)
    depth_f = depth.ravel()
    xyz_p = np.zeros((3, height * width), dtype=np.float32)
    normals_p = np.zeros((3, height * width), dtype=np.float32)
    rgb_p = None
    if shading is not None:
        if background is not None:
            rgb_p = np.ascontiguousarray(background.reshape(-1, 3).T)
        else:
            rgb_p = np.zeros((3, height * width), dtype=np.uint8)
    for i, hits in enumerate(all_hits):
        if hits is None:
            continue
        # This instance's visible pixels: window-local mask, and flat indices into the image.
        sel = index[hits.window] == i
        rows, cols = np.nonzero(sel)
        if len(rows) == 0:
            continue
        pix = (rows + hits.v0) * width + (cols + hits.u0)
        surf, T, inst = surfs[i], poses[i], instances[i]
        prim, bu, bv = hits.prim[sel], hits.bu[sel], hits.bv[sel]
        pts = surf.points(prim, bu, bv)
        for c in range(3):
            xyz_p[c][pix] = pts[c]
        depth_f[pix] = _camera_z(pts, T)
        d = np.take(grid.dirs, pix, axis=1)
        n_cam = surf.camera_normals(prim, bu, bv, T[:3, :3])
        # Hits on a back face (inside of an open surface, a plane seen from below) shade as front.
        n_cam *= np.where(dot3(n_cam, d) > 0, np.float32(-1.0), np.float32(1.0))
        for c in range(3):
            normals_p[c][pix] = n_cam[c]
        if rgb_p is not None:
            if inst.color is not None:
                albedo = np.broadcast_to(
                    np.asarray(inst.color, dtype=np.float32)[:, None] / 255.0, (3, len(prim))
                )
            else:
                albedo = surf.albedo(prim, bu, bv)
            shaded = shading.shade(albedo, n_cam, d)
            for c in range(3):
                rgb_p[c][pix] = shaded[c]

    xyz = _interleave(xyz_p, height, width)
    normals = _interleave(normals_p, height, width)
    rgb = _interleave(rgb_p, height, width) if rgb_p is not None else None
    if rgb is not None and effects is not None:
        rgb = apply_effects(rgb, effects, rng)
    return RenderOutput(
        depth=depth,
        instance_index=index,
        xyz=xyz,
        normals=normals,
        rgb=rgb,
        amodal_masks=amodal_masks,
        instance_ids=np.array([inst.instance_id for inst in instances], dtype=np.int64),
    )
