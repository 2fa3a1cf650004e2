"""Ground-truth masks and ``scene_gt_info`` entries of one rendered image, as BOP defines them.

Definitions follow the toolkit's ``scripts/calc_gt_info.py`` (format: ``docs/bop.md``):

- ``px_count_all`` and ``bbox_obj`` cover the object's whole silhouette, including the part cut off
  by the image border. The toolkit renders on a canvas three times the image size; here only
  objects whose projection leaves the image are re-rendered, alone, on a virtual canvas restricted
  to their projected bounding box within that 3x canvas (the same count, far fewer rays).
- ``px_count_valid``: silhouette pixels inside the image with non-zero depth in the depth image.
- ``px_count_visib``: pixels of the visible mask; ``visib_fract = px_count_visib / px_count_all``.
- bboxes are ``[x, y, w, h]`` with ``w = x_max - x_min`` (the toolkit's ``calc_2d_bbox``), and
  ``[-1, -1, -1, -1]`` when nothing of the object is visible.

The visible mask is the renderer's z-buffer (the object is the nearest surface at the pixel). The
toolkit instead thresholds real or rendered depth with a tolerance (delta = 5 or 15 mm) to absorb
sensor noise and GT misalignment; the depth here is rendered from the same geometry, so the exact
z-buffer is used, which keeps the visible masks of touching objects disjoint.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from eprogdr.bop.records import GTInfo
from eprogdr.render import RenderInstance, RenderOutput, render_depth

NO_BBOX = (-1, -1, -1, -1)


@dataclass(frozen=True, eq=False)
class ImageAnnotation:
    """Masks and infos of the first n (annotated) instances: amodal, visible (n, H, W) bool."""

    amodal: np.ndarray
    visible: np.ndarray
    infos: tuple[GTInfo, ...]


def bbox_xywh(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> tuple[int, int, int, int]:
    """The toolkit's ``calc_2d_bbox`` of a mask's pixels: (x_min, y_min, x_max - x_min, y_max - y_min).

    mask: (H, W) bool; ``offset`` (x, y) is added to the corner (a mask on a shifted canvas).
    """
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))
    if w == 0:
        return NO_BBOX
    return x + offset[0], y + offset[1], w - 1, h - 1


def _count(mask: np.ndarray) -> int:
    return int(cv2.countNonZero(np.ascontiguousarray(mask).view(np.uint8)))


def _full_silhouette(
    inst: RenderInstance,
    hull_vertices: np.ndarray,
    amodal_in_image: np.ndarray,
    K: np.ndarray,
) -> tuple[int, tuple[int, int, int, int]]:
    """Silhouette of one instance on the 3x canvas: (pixel count, bbox) in image coordinates."""
    height, width = amodal_in_image.shape
    in_image = (_count(amodal_in_image), bbox_xywh(amodal_in_image))
    T = np.asarray(inst.T_cam_obj, np.float64)
    pts = hull_vertices @ T[:3, :3].T + T[:3, 3]
    if np.any(pts[:, 2] <= 1e-6):
        # Reaches behind the camera: the projection is unbounded; count what the image shows.
        return in_image
    uv = pts[:, :2] / pts[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    u_min, v_min = uv.min(axis=0)
    u_max, v_max = uv.max(axis=0)
    if u_min > -1 and v_min > -1 and u_max < width and v_max < height:
        # no pixel centre outside the image can be covered
        return in_image
    # Projected box on the toolkit's canvas [-W, 2W) x [-H, 2H), one pixel of margin.
    u0 = max(int(math.floor(u_min)) - 1, -width)
    v0 = max(int(math.floor(v_min)) - 1, -height)
    u1 = min(int(math.ceil(u_max)) + 2, 2 * width)
    v1 = min(int(math.ceil(v_max)) + 2, 2 * height)
    if u0 >= u1 or v0 >= v1:
        return in_image
    K_big = K.copy()
    K_big[0, 2] -= u0
    K_big[1, 2] -= v0
    big = render_depth(inst.mesh, T, K_big, u1 - u0, v1 - v0) > 0
    # Inside the image, use the renderer's own amodal mask so counts and written masks agree exactly.
    iu0, iv0 = max(0, u0), max(0, v0)
    iu1, iv1 = min(width, u1), min(height, v1)
    if iu0 < iu1 and iv0 < iv1:
        # A window wholly off the image (an object beside or below it) shares no pixel with it:
        # clipped bounds would then be reversed and the slices below of different lengths.
        big[iv0 - v0 : iv1 - v0, iu0 - u0 : iu1 - u0] = amodal_in_image[iv0:iv1, iu0:iu1]
    # pixels of the image outside the window cannot be covered (the window holds the projection)
    return _count(big), bbox_xywh(big, (u0, v0))


def annotate(
    out: RenderOutput,
    instances: Sequence[RenderInstance],
    hull_vertices: Sequence[np.ndarray],
    K: np.ndarray,
    depth_image: np.ndarray,
) -> ImageAnnotation:
    """Masks and GTInfo of ``instances`` (the first ``len(instances)`` entries of the render).

    out: the render of these instances (and possibly more: distractors after them), with amodal masks.
    hull_vertices[i]: (K_i, 3) model-frame points bounding instance i (convex-hull vertices).
    depth_image: (H, W), the depth image as written (any dtype; 0 = no depth).
    """
    n = len(instances)
    amodal = out.amodal_masks[:n]
    visible = out.instance_index[None, :, :] == np.arange(n, dtype=np.int32)[:, None, None]
    valid_depth = depth_image > 0
    infos = []
    for i, inst in enumerate(instances):
        px_all, bbox_all = _full_silhouette(inst, hull_vertices[i], amodal[i], K)
        px_valid = _count(valid_depth & amodal[i])
        px_visib = _count(visible[i])
        if px_visib > 0:
            bbox_obj = bbox_all
            bbox_visib = bbox_xywh(visible[i])
        else:
            bbox_obj = bbox_visib = NO_BBOX
        infos.append(
            GTInfo(
                bbox_obj=bbox_obj,
                bbox_visib=bbox_visib,
                px_count_all=int(px_all),
                px_count_valid=px_valid,
                px_count_visib=int(px_visib),
                visib_fract=float(px_visib) / px_all if px_all > 0 else 0.0,
            )
        )
    return ImageAnnotation(amodal=amodal, visible=visible, infos=tuple(infos))
