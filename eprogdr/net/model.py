"""EPRO-GDR: GDRNPP's network (timm backbone → geometry head → Patch-PnP) with EPro-PnP's w2D outputs.

One forward gives everything both training phases and the estimator use: the dense maps of the RoI's
class, the Patch-PnP pose (phase 1), and the 2D-3D correspondences for EPro-PnP (phase 2):

- x3d (B, N, 3): predicted object coordinates in metres, x̂ · size + min of the RoI's object;
- x2d (B, N, 2): the output grid's image coordinates (``eprogdr.data.crop``);
- w2d (B, N, 2): softmax over the N points per channel, times the global scale, divided by s / R — the
  weights per output pixel of EPro-PnP v2, so the distribution's width does not depend on the box size.

N = R². The per-object normalisation (bbox min and size) is a buffer: checkpoints carry it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from eprogdr.net.backbone import InputNormalization, create_backbone, input_normalization
from eprogdr.net.config import NetworkConfig
from eprogdr.net.geometry_head import GeometryHead, HeadOutput
from eprogdr.net.patch_pnp import PatchPnP
from eprogdr.net.pose_decoding import ray_rotation, rot6d_to_matrix, site_to_translation
from eprogdr.net.weights import IDENTITY


@dataclass(frozen=True, eq=False)
class NetworkOutput:
    """Head maps plus the Patch-PnP pose and the correspondences (shapes in the module docstring).

    rot6d (B, 6) allocentric; site (B, 3); R_allo, R (B, 3, 3) allocentric and egocentric; t (B, 3) metres.
    """

    head: HeadOutput
    rot6d: torch.Tensor
    site: torch.Tensor
    R_allo: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    x3d: torch.Tensor
    x2d: torch.Tensor
    w2d: torch.Tensor


def spatial_softmax_weights(
    logits: torch.Tensor, scale: torch.Tensor, crop_scale: torch.Tensor
) -> torch.Tensor:
    """w2d (B, N, 2) from logits (B, 2, R, R), scale (B, 2) and the crop side s (B,) px (module docstring)."""
    b, _, R, _ = logits.shape
    w = torch.softmax(logits.flatten(2), dim=-1).transpose(1, 2)  # (B, N, 2)
    return w * scale[:, None, :] / (crop_scale / R)[:, None, None]


def _float32(head: HeadOutput) -> HeadOutput:
    fields = dataclasses.fields(head)
    return dataclasses.replace(head, **{f.name: getattr(head, f.name).float() for f in fields})


class EProGDR(nn.Module):
    def __init__(
        self,
        config: NetworkConfig,
        bbox_min: np.ndarray,
        bbox_size: np.ndarray,
        *,
        load_pretrained: bool = True,
    ):
        """bbox_min, bbox_size: (C, 3) metres, one row per class (the checkpoint's object order).
        load_pretrained: load the weights of ``config.pretrained`` (False when a checkpoint follows); the
        input normalisation they need is set either way, and a checkpoint carries it."""
        super().__init__()
        self.config = config
        self.input_norm = InputNormalization(
            input_normalization(config.backbone, config.pretrained, IDENTITY)
        )
        self.backbone = create_backbone(
            config.backbone,
            config.pretrained,
            load_weights=load_pretrained,
            batch_norm=config.batch_norm,
            out_indices=(-1,),
            **config.backbone_kwargs,
        )
        c_feat = self.backbone.feature_info.channels()[-1]
        num_classes = len(bbox_min)
        self.head = GeometryHead(
            c_feat, config.head_channels, num_classes, config.head_init, num_regions=config.num_regions
        )
        self.patch_pnp = PatchPnP(config.output_res, config.num_regions, config.pnp_channels)
        self.register_buffer("bbox_min", torch.as_tensor(np.asarray(bbox_min), dtype=torch.float32))
        self.register_buffer("bbox_size", torch.as_tensor(np.asarray(bbox_size), dtype=torch.float32))

    def forward(
        self,
        roi_img: torch.Tensor,
        class_index: torch.Tensor,
        coord2d: torch.Tensor,
        x2d: torch.Tensor,
        center: torch.Tensor,
        box_wh: torch.Tensor,
        zoom: torch.Tensor,
        scale: torch.Tensor,
        K: torch.Tensor,
    ) -> NetworkOutput:
        """roi_img (B, 3, I, I) in [0, 1]; class_index (B,); coord2d (B, 2, R, R); x2d (B, N, 2) px;
        center, box_wh (B, 2) px; zoom (B,) = R / s; scale (B,) = s px; K (B, 3, 3)."""
        feats = self.backbone(self.input_norm(roi_img))[-1]
        head = _float32(self.head(feats, class_index))
        lo = self.bbox_min[class_index][:, :, None, None]
        size = self.bbox_size[class_index][:, :, None, None]
        xyz_m = head.xyz * size + lo
        attention = torch.softmax(head.region[:, 1:], dim=1)
        rot6d, site = (x.float() for x in self.patch_pnp(xyz_m, coord2d, attention))
        # Under a bfloat16 autocast (training's ``precision``) the convolutions above run in bfloat16;
        # the pose decoding stays float32: an 8-bit mantissa would cost about 0.5° of rotation.
        with torch.autocast(roi_img.device.type, enabled=False):
            return self._decode(head, xyz_m, rot6d, site, x2d, center, box_wh, zoom, scale, K)

    def _decode(self, head, xyz_m, rot6d, site, x2d, center, box_wh, zoom, scale, K) -> NetworkOutput:
        R_allo = rot6d_to_matrix(rot6d)
        t = site_to_translation(site, center, box_wh, zoom, K)
        # The ray through the predicted centre, not t/|t|: defined for any predicted depth, even ≤ 0 early on.
        c = center + site[:, :2] * box_wh
        ray = torch.linalg.solve(K, torch.cat([c, torch.ones_like(c[:, :1])], -1)[..., None])[..., 0]
        R = ray_rotation(ray) @ R_allo
        b = xyz_m.shape[0]
        return NetworkOutput(
            head=head,
            rot6d=rot6d,
            site=site,
            R_allo=R_allo,
            R=R,
            t=t,
            x3d=xyz_m.flatten(2).transpose(1, 2),
            x2d=x2d,
            w2d=spatial_softmax_weights(head.w2d_logits, head.scale, scale).reshape(b, -1, 2),
        )
