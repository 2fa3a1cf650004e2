"""The NumPy SE(3) helpers match gtsam.Pose3 (the optimization side's convention)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from eprogdr.geometry import (
    adjoint,
    invert_pose,
    is_rotation,
    look_at,
    make_pose,
    nearest_symmetry,
    rotation_angle,
    se3_exp,
    se3_log,
    se3_right_jacobian,
    se3_right_jacobian_inverse,
    so3_exp,
    so3_log,
    transform_points,
)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-4, np.pi])
def test_exp_log_match_gtsam(angle):
    rng = np.random.default_rng(1)
    for _ in range(10):
        xi = rng.normal(size=6)
        xi[:3] *= angle / np.linalg.norm(xi[:3])
        T = se3_exp(xi)
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
        np.testing.assert_allclose(se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-6)
        np.testing.assert_allclose(adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)


@pytest.mark.parametrize("angle", [1e-9, 1e-4, 0.01, 0.049, 0.051, 0.3, 1.5, 3.0, np.pi - 1e-4])
def test_se3_jacobians_and_log_match_gtsam(angle):
    rng = np.random.default_rng(int(angle * 1000))
    xi = rng.normal(size=6)
    xi[:3] *= angle / np.linalg.norm(xi[:3])
    T = gtsam.Pose3.Expmap(xi)
    np.testing.assert_allclose(se3_right_jacobian(xi), gtsam.Pose3.ExpmapDerivative(xi), atol=1e-12)
    np.testing.assert_allclose(se3_right_jacobian_inverse(xi), gtsam.Pose3.LogmapDerivative(T), atol=1e-10)
    np.testing.assert_allclose(se3_log(T.matrix()), gtsam.Pose3.Logmap(T), atol=1e-10)


def test_look_at_points_the_optical_axis_at_the_target_with_image_up_world_up():
    eye, target = np.array([0.4, -0.3, 0.5]), np.array([0.05, 0.02, 0.0])
    T = look_at(eye, target)
    assert is_rotation(T[:3, :3]).all()
    np.testing.assert_allclose(T[:3, 3], eye)
    # Independent truth: the target projects to the image centre, a point above it to a smaller v.
    p = (invert_pose(T) @ np.append(target, 1.0))[:3]
    assert p[2] > 0 and np.allclose(p[:2], 0.0, atol=1e-12)
    q = (invert_pose(T) @ np.append(target + [0.0, 0.0, 0.1], 1.0))[:3]
    assert q[1] / q[2] < 0 and abs(q[0]) < 1e-12
    # roll > 0 turns the camera clockwise (image x towards image y), so the content turns the other
    # way: the point above the target moves to the left (u < 0) by the roll angle.
    q = (invert_pose(look_at(eye, target, roll=0.3)) @ np.append(target + [0.0, 0.0, 0.1], 1.0))[:3]
    assert q[0] < 0 and np.isclose(np.arctan2(-q[0], -q[1]), 0.3)
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))


def test_nearest_symmetry_matches_brute_force():
    rng = np.random.default_rng(5)
    corners = rng.uniform(-0.05, 0.05, (8, 3))
    syms = np.concatenate([np.eye(4)[None], se3_exp(rng.normal(size=(15, 6)) * [1, 1, 1, 0.01, 0.01, 0.01])])
    M = se3_exp(rng.normal(size=(4, 7, 6)) * [1, 1, 1, 0.05, 0.05, 0.05])
    moved = transform_points(M[..., None, :, :] @ syms, corners)  # (4, 7, S, P, 3): every copy moved
    brute = np.argmin(((moved - corners) ** 2).sum(axis=(-1, -2)), axis=-1)
    np.testing.assert_array_equal(nearest_symmetry(M, syms, corners), brute)
    # M = S₃⁻¹ makes the copy S₃ coincide exactly.
    assert nearest_symmetry(invert_pose(syms[3]) @ make_pose(np.eye(3), np.zeros(3)), syms, corners) == 3


def test_batched_inverse_and_rotation_checks():
    rng = np.random.default_rng(2)
    T = se3_exp(rng.normal(size=(5, 3, 6)))
    np.testing.assert_allclose(invert_pose(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    assert is_rotation(T[..., :3, :3]).all()
    bad = T[..., :3, :3].copy()
    bad[0, 0] *= 1.01
    bad[1, 1] = -bad[1, 1]  # reflection: det -1
    ok = is_rotation(bad)
    assert not ok[0, 0] and not ok[1, 1] and ok[2].all()
    w = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(rotation_angle(so3_exp(w)), np.linalg.norm(w))
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-12)


def test_projection_information_is_the_gauss_newton_information_of_finite_differences():
    from eprogdr.geometry import make_pose, projection_information, se3_exp, so3_exp

    rng = np.random.default_rng(3)
    T = make_pose(so3_exp(rng.normal(size=3) * 0.5), [0.05, -0.02, 0.6])
    K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
    pts = rng.uniform(-0.05, 0.05, size=(12, 3))

    def project(xi):
        P = T @ se3_exp(xi)
        pc = pts @ P[:3, :3].T + P[:3, 3]
        return (pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]).ravel()

    eps = 1e-6
    J = np.stack([(project(eps * e) - project(-eps * e)) / (2 * eps) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(projection_information(T, K, pts, 2.0), J.T @ J / 4.0, rtol=1e-5, atol=1e-3)
    # Points behind the camera count nothing where asked; none in front gives zero information.
    behind = make_pose(np.eye(3), [0.0, 0.0, -1.0])
    assert not projection_information(behind, K, pts, 2.0, min_depth=0.01).any()
