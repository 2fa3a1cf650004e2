"""rot6d, allocentric ↔ egocentric, SITE and the nearest symmetric pose, against independent formulas."""

from __future__ import annotations

import numpy as np
import roma
import torch

from eprogdr.geometry import rotation_angle
from eprogdr.net.pose_decoding import (
    allocentric_to_egocentric,
    angular_loss,
    closest_symmetric,
    egocentric_to_allocentric,
    matrix_to_rot6d,
    ray_rotation,
    rot6d_to_matrix,
    site_to_translation,
    translation_to_site,
)

torch.manual_seed(0)


def _gram_schmidt(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    x = a1 / np.linalg.norm(a1)
    y = a2 - x * (x @ a2)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def test_rot6d_is_gram_schmidt_of_two_columns():
    x = torch.randn(6, 6, dtype=torch.float64)
    R = rot6d_to_matrix(x).numpy()
    for i in range(6):
        assert np.allclose(R[i], _gram_schmidt(x[i, :3].numpy(), x[i, 3:].numpy()))
    Rt = roma.random_rotmat(4, dtype=torch.float64)
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(Rt)), Rt, atol=1e-6)


def test_ray_rotation_is_the_smallest_rotation_onto_the_ray():
    t = torch.tensor([[0.1, -0.2, 0.8], [0.0, 0.0, 1.0], [-0.3, 0.05, 0.4]], dtype=torch.float64)
    R = ray_rotation(t).numpy()
    d = (t / t.norm(dim=1, keepdim=True)).numpy()
    for i in range(3):
        assert np.allclose(R[i] @ [0, 0, 1], d[i])
        # smallest: the angle equals the angle between z and the ray
        assert np.isclose(rotation_angle(R[i]), np.arccos(d[i, 2]), atol=1e-9)
    assert np.allclose(R[1], np.eye(3))


def test_allocentric_round_trip_and_view_invariance():
    R = roma.random_rotmat(5, dtype=torch.float64)
    t = torch.randn(5, 3, dtype=torch.float64)
    t[:, 2] = t[:, 2].abs() + 0.5
    assert torch.allclose(allocentric_to_egocentric(egocentric_to_allocentric(R, t), t), R)
    # an object on the optical axis: allocentric = egocentric
    axis = torch.tensor([[0.0, 0.0, 0.7]], dtype=torch.float64)
    assert torch.allclose(egocentric_to_allocentric(R[:1], axis), R[:1])


def test_site_round_trip_matches_projection():
    K = torch.tensor([[[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]]], dtype=torch.float64)
    t = torch.tensor([[0.05, -0.03, 0.9]], dtype=torch.float64)
    center = torch.tensor([[350.0, 200.0]], dtype=torch.float64)
    wh = torch.tensor([[60.0, 50.0]], dtype=torch.float64)
    zoom = torch.tensor([64 / 90.0], dtype=torch.float64)
    site = translation_to_site(t, center, wh, zoom, K)
    u = 600 * 0.05 / 0.9 + 320
    assert np.isclose(site[0, 0].item(), (u - 350) / 60)
    assert np.isclose(site[0, 2].item(), 0.9 / zoom.item())
    assert torch.allclose(site_to_translation(site, center, wh, zoom, K), t)


def test_closest_symmetric_picks_the_smallest_geodesic_angle():
    syms = np.tile(np.eye(4), (1, 4, 1, 1))
    for k in range(1, 4):  # 4-fold about z, with an offset
        syms[0, k, :3, :3] = roma.rotvec_to_rotmat(torch.tensor([0, 0, k * np.pi / 2])).numpy()
        syms[0, k, :3, 3] = [0.01 * k, 0, 0]
    T_gt = np.eye(4)[None]
    T_gt[0, :3, :3] = roma.random_rotmat(1, dtype=torch.float64).numpy()[0]
    R_ref = torch.from_numpy(T_gt[:, :3, :3] @ syms[0, 2, :3, :3]) @ roma.rotvec_to_rotmat(
        torch.tensor([[0.05, 0.02, 0.0]], dtype=torch.float64)
    )
    out = closest_symmetric(R_ref, torch.from_numpy(T_gt), torch.from_numpy(syms)).numpy()[0]
    angles = [rotation_angle(R_ref.numpy()[0].T @ (T_gt[0] @ s)[:3, :3]) for s in syms[0]]
    assert np.allclose(out, T_gt[0] @ syms[0, int(np.argmin(angles))])
    # padded entries beyond n_sym are never chosen
    only_identity = closest_symmetric(
        R_ref, torch.from_numpy(T_gt), torch.from_numpy(syms), torch.tensor([1])
    )
    assert np.allclose(only_identity.numpy()[0], T_gt[0])


def test_angular_loss_is_one_minus_cosine():
    R = roma.random_rotmat(3, dtype=torch.float64)
    D = roma.rotvec_to_rotmat(torch.tensor([[0.3, 0, 0], [0, 1.0, 0], [0, 0, 2.5]], dtype=torch.float64))
    loss = angular_loss(R @ D, R).numpy()
    assert np.allclose(loss, 1 - np.cos([0.3, 1.0, 2.5]))
