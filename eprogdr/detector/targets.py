"""CenterNet targets and decoding, and the image ↔ network-input transform.

Coordinates are continuous pixel-edge coordinates: pixel i spans [i, i + 1), so a BOP box
(x, y, w, h) covers [x, x + w) × [y, y + h). An affine ``A`` (2, 3) maps image edge coordinates to
network-input edge coordinates; the output map has cells of ``stride`` input pixels.

Per object (centre c = box centre / stride in output cells, size (w, h) / stride):
- heatmap (C, Ho, Wo): a Gaussian of CenterNet's radius (min IoU 0.7) at the cell ⌊c⌋, 1 there;
- size (2, Ho, Wo) and offset (2, Ho, Wo) = c - ⌊c⌋ at that cell, ``reg_mask`` (Ho, Wo) = 1 there.

Decoding inverts this exactly: a peak at cell i with offset o and size s gives the centre
(i + o) · stride and the size s · stride (input pixels), mapped back through ``A``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class InputTransform:
    """An axis-aligned map image → network input: u = scale · x + shift (edge coordinates), per axis."""

    scale: tuple[float, float]
    shift: tuple[float, float]

    @property
    def matrix(self) -> np.ndarray:
        """(2, 3) edge-coordinate affine."""
        (sx, sy), (tx, ty) = self.scale, self.shift
        return np.array([[sx, 0.0, tx], [0.0, sy, ty]])

    def boxes_to_image(self, xyxy: np.ndarray) -> np.ndarray:
        """(N, 4) input-pixel boxes x0, y0, x1, y1 → image pixels (a flipped axis is put back in order)."""
        xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
        (sx, sy), (tx, ty) = self.scale, self.shift
        x = (xyxy[:, [0, 2]] - tx) / sx
        y = (xyxy[:, [1, 3]] - ty) / sy
        return np.stack([x.min(1), y.min(1), x.max(1), y.max(1)], axis=1)


def letterbox(image_wh: tuple[int, int], input_wh: tuple[int, int]) -> tuple[InputTransform, tuple[int, int]]:
    """Inference transform: the image resized to fit the input, aspect kept, at the top-left corner.

    Returns the transform and the resized size (w, h) in pixels; the scale per axis is the resized size
    over the image size (exact for ``cv2.resize`` to that size).
    """
    W, H = image_wh
    w_in, h_in = input_wh
    s = min(w_in / W, h_in / H)
    rw, rh = min(max(round(W * s), 1), w_in), min(max(round(H * s), 1), h_in)
    return InputTransform((rw / W, rh / H), (0.0, 0.0)), (rw, rh)


def cv2_matrix(A: np.ndarray) -> np.ndarray:
    """The (2, 3) matrix ``cv2.warpAffine`` wants (pixel-centre coordinates) for an edge-coordinate ``A``."""
    A = np.asarray(A, np.float64)
    M = A.copy()
    M[:, 2] = A[:, 2] + 0.5 * A[:, :2].sum(1) - 0.5
    return M


def transform_boxes(xywh: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(N, 4) image boxes (x, y, w, h) → (N, 4) x0, y0, x1, y1 under the axis-aligned affine ``A``."""
    xywh = np.asarray(xywh, np.float64).reshape(-1, 4)
    x0, y0 = xywh[:, 0], xywh[:, 1]
    x1, y1 = x0 + xywh[:, 2], y0 + xywh[:, 3]
    u = np.stack([A[0, 0] * x0 + A[0, 2], A[0, 0] * x1 + A[0, 2]], 1)
    v = np.stack([A[1, 1] * y0 + A[1, 2], A[1, 1] * y1 + A[1, 2]], 1)
    return np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)


def gaussian_radius(h: float, w: float, min_overlap: float = 0.7) -> float:
    """CenterNet's radius (output cells): the largest corner shift keeping IoU ≥ ``min_overlap``."""
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return float(min(r1, r2, r3))


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, radius: int) -> None:
    """Max-paste a Gaussian (σ = (2r + 1) / 6, peak 1) centred on cell (cx, cy) into ``heat`` (Ho, Wo)."""
    H, W = heat.shape
    sigma = (2 * radius + 1) / 6.0
    ys, xs = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    l, r = min(cx, radius), min(W - cx, radius + 1)
    t, b = min(cy, radius), min(H - cy, radius + 1)
    if l + r <= 0 or t + b <= 0:
        return
    region = heat[cy - t : cy + b, cx - l : cx + r]
    np.maximum(region, g[radius - t : radius + b, radius - l : radius + r], out=region)


def encode_targets(
    boxes_xyxy: np.ndarray, classes: np.ndarray, num_classes: int, output_hw: tuple[int, int], stride: int
) -> dict[str, np.ndarray]:
    """Dense CenterNet targets of boxes in input pixels (module docstring); float32 arrays.

    A box whose centre falls outside the map is skipped; when two centres share a cell, the later box's
    size and offset are kept (the heatmap has both peaks' maximum).
    """
    Ho, Wo = output_hw
    heat = np.zeros((num_classes, Ho, Wo), np.float32)
    size = np.zeros((2, Ho, Wo), np.float32)
    offset = np.zeros((2, Ho, Wo), np.float32)
    mask = np.zeros((Ho, Wo), np.float32)
    for (x0, y0, x1, y1), c in zip(np.asarray(boxes_xyxy).reshape(-1, 4), np.asarray(classes), strict=True):
        w, h = (x1 - x0) / stride, (y1 - y0) / stride
        cx, cy = (x0 + x1) / (2 * stride), (y0 + y1) / (2 * stride)
        ix, iy = int(np.floor(cx)), int(np.floor(cy))
        if not (0 <= ix < Wo and 0 <= iy < Ho) or w <= 0 or h <= 0:
            continue
        radius = max(0, int(gaussian_radius(h, w)))
        draw_gaussian(heat[int(c)], ix, iy, radius)
        size[:, iy, ix] = (w, h)
        offset[:, iy, ix] = (cx - ix, cy - iy)
        mask[iy, ix] = 1.0
    return {"heatmap": heat, "size": size, "offset": offset, "reg_mask": mask}


@dataclass(frozen=True)
class RawDetections:
    """Decoded detections of one image: boxes (N, 4) x0, y0, x1, y1 in input pixels, scores (N,) and
    class indices (N,)."""

    boxes: torch.Tensor
    scores: torch.Tensor
    classes: torch.Tensor


def decode(
    heat: torch.Tensor,
    size: torch.Tensor,
    offset: torch.Tensor,
    stride: int,
    *,
    score_threshold: float,
    max_detections: int,
    top_k_per_object: int,
    peak_kernel: int = 3,
    nms_iou: float | None = None,
) -> list[RawDetections]:
    """CenterNet decoding of heatmap probabilities (B, C, Ho, Wo) and size/offset maps (B, 2, Ho, Wo).

    Peaks are the cells equal to the max over a ``peak_kernel`` window (CenterNet's max-pool NMS);
    per image the ``max_detections`` best peaks over all classes are kept, then those with a score
    ≥ ``score_threshold``, at most ``top_k_per_object`` per class, then, when ``nms_iou`` is given,
    a per-class box NMS. Sorted by decreasing score.
    """
    from torchvision.ops import batched_nms

    B, C, Ho, Wo = heat.shape
    pad = peak_kernel // 2
    hmax = F.max_pool2d(heat, peak_kernel, stride=1, padding=pad) if peak_kernel > 1 else heat
    peaks = heat * (hmax == heat)
    k = min(max_detections if nms_iou is None else 4 * max_detections, C * Ho * Wo)
    scores, idx = peaks.flatten(1).topk(k, dim=1)
    cls = torch.div(idx, Ho * Wo, rounding_mode="floor")
    cell = idx % (Ho * Wo)
    iy = torch.div(cell, Wo, rounding_mode="floor")
    ix = cell % Wo
    out = []
    for b in range(B):
        keep = scores[b] >= score_threshold
        s, c, y, x, cl = scores[b][keep], cell[b][keep], iy[b][keep], ix[b][keep], cls[b][keep]
        wh = size[b].flatten(1)[:, c].clamp_min(0.0)
        off = offset[b].flatten(1)[:, c]
        cx, cy = (x + off[0]) * stride, (y + off[1]) * stride
        w, h = wh[0] * stride, wh[1] * stride
        boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=1)
        # per class: the best top_k_per_object (scores are already sorted)
        rank = torch.zeros(len(s), dtype=torch.long, device=s.device)
        for c_ in cl.unique():
            m = cl == c_
            rank[m] = torch.arange(int(m.sum()), device=s.device)
        keep = rank < top_k_per_object
        boxes, s, cl = boxes[keep], s[keep], cl[keep]
        if nms_iou is not None and len(s):
            kept = batched_nms(boxes.float(), s.float(), cl, nms_iou)
            boxes, s, cl = boxes[kept], s[kept], cl[kept]
        out.append(RawDetections(boxes[:max_detections], s[:max_detections], cl[:max_detections]))
    return out
