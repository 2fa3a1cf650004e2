"""The network: shapes of every output, the w2D normalisation and its EPro-PnP v2 initialisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eprogdr.errors import InputError
from eprogdr.net.config import NetworkConfig
from eprogdr.net.model import EProGDR

CFG = NetworkConfig(backbone="resnet18", input_res=64, output_res=16, head_channels=32, pnp_channels=32)


def _inputs(b: int, R: int = 16, I: int = 64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return dict(
        roi_img=torch.rand(b, 3, I, I, generator=g),
        class_index=torch.tensor([0, 1, 2][:b]),
        coord2d=torch.rand(b, 2, R, R, generator=g),
        x2d=torch.rand(b, R * R, 2, generator=g) * 100,
        center=torch.full((b, 2), 80.0),
        box_wh=torch.full((b, 2), 30.0),
        zoom=torch.full((b,), R / 45.0),
        scale=torch.full((b,), 45.0),
        K=torch.tensor([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]]).expand(b, 3, 3),
    )


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return EProGDR(
        CFG,
        np.array([[-0.05] * 3, [-0.1, -0.02, -0.03], [0.0] * 3]),
        np.array([[0.1] * 3, [0.2, 0.04, 0.06], [0.05] * 3]),
    ).eval()


def test_shapes_through_the_network(net):
    out = net(**_inputs(3))
    N = 16 * 16
    assert out.head.mask_visib.shape == out.head.mask_amodal.shape == (3, 16, 16)
    assert out.head.xyz.shape == (3, 3, 16, 16) and out.head.region.shape == (3, 65, 16, 16)
    assert out.head.w2d_logits.shape == (3, 2, 16, 16) and out.head.scale.shape == (3, 2)
    assert out.x3d.shape == (3, N, 3) and out.x2d.shape == (3, N, 2) and out.w2d.shape == (3, N, 2)
    assert out.rot6d.shape == (3, 6) and out.site.shape == (3, 3) and out.t.shape == (3, 3)
    assert torch.allclose(out.R @ out.R.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-5)


def test_a_bfloat16_autocast_leaves_the_outputs_and_the_pose_decoding_in_float32(net):
    ref = net(**_inputs(3))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(**_inputs(3))
    for name in ("rot6d", "site", "R", "t", "x3d", "w2d"):
        assert getattr(out, name).dtype == torch.float32, name
    assert out.head.xyz.dtype == torch.float32
    # the decoding of the (bfloat16-rounded) Patch-PnP outputs is exact to float32
    assert torch.allclose(out.R @ out.R.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(out.head.xyz, ref.head.xyz, atol=0.05)


def test_x3d_is_denormalised_with_each_rois_own_object(net):
    out = net(**_inputs(3))
    for i in range(3):
        lo, size = net.bbox_min[i], net.bbox_size[i]
        assert torch.allclose(out.x3d[i], out.head.xyz[i].flatten(1).T * size + lo, atol=1e-6)


def test_w2d_are_a_spatial_softmax_times_scale_per_output_pixel(net):
    inp = _inputs(2)
    out = net(**inp)
    # Σ_N w = scale / (s / R) per channel
    expected = out.head.scale / (inp["scale"][:, None] / 16)
    assert torch.allclose(out.w2d.sum(1), expected, rtol=1e-5)
    # EPro-PnP v2 init: zero w2D logits (uniform weights) and scale e^3
    assert torch.allclose(out.head.w2d_logits, torch.zeros_like(out.head.w2d_logits))
    assert torch.allclose(out.head.scale, torch.full_like(out.head.scale, math.exp(3.0)))


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"input_res": 100}, "input_res"),
        ({"output_res": 32}, "output_res"),
        ({"head_channels": 40}, "head_channels"),
        ({"backbone": ""}, "backbone"),
    ],
)
def test_bad_network_configs_are_refused(changes, field):
    base = dict(backbone="resnet18", input_res=64, output_res=16, head_channels=32, pnp_channels=32)
    with pytest.raises(InputError, match=field):
        NetworkConfig(**{**base, **changes})


def test_backbone_arguments_reach_timm_and_bad_ones_are_named():
    cfg = NetworkConfig(
        backbone="convnext_atto",
        input_res=64,
        output_res=16,
        head_channels=32,
        pnp_channels=32,
        backbone_kwargs={"ls_init_value": 1.0},
    )
    net = EProGDR(cfg, np.zeros((1, 3)), np.ones((1, 3)))
    assert float(net.backbone.stages_0.blocks[0].gamma.detach().mean()) == 1.0
    bad = NetworkConfig(
        backbone="resnet18",
        input_res=64,
        output_res=16,
        head_channels=32,
        pnp_channels=32,
        backbone_kwargs={"no_such_argument": 1},
    )
    with pytest.raises(InputError, match="network.backbone: timm cannot build 'resnet18'"):
        EProGDR(bad, np.zeros((1, 3)), np.ones((1, 3)))


@pytest.mark.parametrize(
    "changes",
    [
        {"num_regions": 32},
        {"num_regions": 7},
        {"input_res": 96, "output_res": 24},
        {"head_channels": 64},
        {"pnp_channels": 64},
        {"head_init": "torch"},
        {"backbone": "resnet10t"},
    ],
    ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()),
)
def test_every_shape_field_changes_the_network_it_names(changes):
    # NetworkConfig(num_regions=32) was accepted and the forward crashed (65 region channels
    # were hard-coded in the head); each field must build a network that runs at its value
    base = dict(backbone="resnet18", input_res=64, output_res=16, head_channels=32, pnp_channels=32)
    cfg = NetworkConfig(**{**base, **changes})
    torch.manual_seed(0)
    net = EProGDR(cfg, np.zeros((3, 3)), np.ones((3, 3))).eval()
    R, I = cfg.output_res, cfg.input_res
    out = net(**_inputs(3, R=R, I=I))
    assert out.head.region.shape == (3, 1 + cfg.num_regions, R, R)
    assert out.head.w2d_logits.shape == (3, 2, R, R) and out.x3d.shape == (3, R * R, 3)
    assert torch.isfinite(out.t).all() and out.rot6d.shape == (3, 6)
    assert net.head.blocks[0][0].out_channels == cfg.head_channels
    assert net.patch_pnp.convs[0].out_channels == cfg.pnp_channels
    assert net.patch_pnp.convs[0].in_channels == 3 + 2 + cfg.num_regions
    # the w2D rows start at zero whatever the number of regions (EPro-PnP v2's uniform weights)
    assert torch.allclose(out.head.w2d_logits, torch.zeros_like(out.head.w2d_logits))


@pytest.mark.parametrize(
    "changes, text",
    [
        ({"num_regions": 0}, "num_regions: expected a positive integer <= 1024"),
        ({"num_regions": 10**6}, "num_regions: expected a positive integer <= 1024"),
        ({"head_channels": 10**9}, "head_channels: expected a positive integer <= 4096"),
        ({"input_res": 2**40}, "input_res: expected a positive integer <= 2048"),
    ],
)
def test_network_sizes_are_bounded(changes, text):
    base = dict(backbone="resnet18", input_res=64, output_res=16, head_channels=32, pnp_channels=32)
    with pytest.raises(InputError, match=text):
        NetworkConfig(**{**base, **changes})
