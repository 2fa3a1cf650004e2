"""Expansion of an object's BOP symmetries into a set of rigid transforms (as the bop_toolkit's
``misc.get_symmetry_transformations``; ``docs/bop.md``, "Symmetries").

Follows the toolkit's ``misc.get_symmetry_transformations`` (current version, whose continuous
samples start at angle 0 so the identity is included), vectorized, in metres:
- discrete set D = identity + ``symmetries_discrete``;
- each continuous symmetry gives n rotations by i * 2 pi / n (i = 0..n-1) about the line
  through ``offset`` along ``axis``, n = ceil(pi / max_sym_disc_step); several continuous
  symmetries are concatenated, not composed;
- with continuous symmetries the result is every (D, C) pair as C @ D, discrete-major
  (the toolkit's loop order); without, just D. The first transform is the identity.
"""

from __future__ import annotations

import math

import numpy as np

from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError


def _axis_angle_rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """axis: (3,) (normalised here, as ``transform.rotation_matrix`` does), angles: (n,) -> (n, 3, 3)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s = np.sin(angles)[:, None, None]
    c = np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def continuous_steps(max_sym_disc_step: float = 0.01) -> int:
    """Number of samples of one continuous symmetry: ceil(pi / max_sym_disc_step) (315 for 0.01)."""
    if not (math.isfinite(max_sym_disc_step) and max_sym_disc_step > 0):
        raise InputError(f"expected a positive step, got {max_sym_disc_step!r}", field="max_sym_disc_step")
    return int(math.ceil(math.pi / max_sym_disc_step))


def symmetry_transforms(
    model: ObjectModel, max_sym_disc_step: float = 0.01, n_continuous: int | None = None
) -> np.ndarray:
    """All symmetry transforms of ``model`` as (S, 4, 4) in metres, identity first.

    ``n_continuous`` overrides the number of samples per continuous symmetry (e.g. 64 as in
    CosyPose); otherwise it is ``ceil(pi / max_sym_disc_step)``. S = (1 + len(discrete)) x
    (n x len(continuous)) with continuous symmetries, else 1 + len(discrete).
    """
    if n_continuous is None:
        n = continuous_steps(max_sym_disc_step)
    else:
        if isinstance(n_continuous, bool) or int(n_continuous) != n_continuous or n_continuous < 1:
            raise InputError(f"expected a positive integer, got {n_continuous!r}", field="n_continuous")
        n = int(n_continuous)

    disc = np.asarray(model.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    D = np.concatenate([np.eye(4)[None], disc], axis=0)  # (Nd, 4, 4)
    if not model.symmetries_continuous:
        return D

    angles = np.arange(n) * (2.0 * np.pi / n)
    conts = []
    for axis, offset in model.symmetries_continuous:
        R = _axis_angle_rotations(axis, angles)  # (n, 3, 3)
        o = np.asarray(offset, dtype=np.float64).reshape(3)
        C = np.zeros((n, 4, 4))
        C[:, :3, :3] = R
        C[:, :3, 3] = o - R @ o
        C[:, 3, 3] = 1.0
        conts.append(C)
    C = np.concatenate(conts, axis=0)  # (Nc, 4, 4)
    # out[d, c] = C[c] @ D[d]: discrete-major order as in the toolkit's nested loops.
    out = np.einsum("cij,djk->dcik", C, D)
    return out.reshape(-1, 4, 4)
