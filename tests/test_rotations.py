"""Quaternion and rotation-vector helpers against ManiSkill's reference conversions."""

from __future__ import annotations

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_quaternion, quaternion_to_matrix

from mani_skill_cataract.rotations import quat_matrix_constants, quat_to_matrices, rotation_vector_to_quaternion


def random_quaternions(n: int, seed: int = 0) -> torch.Tensor:
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return q / q.norm(dim=1, keepdim=True)


def test_matrices_and_transposes_match_the_reference_conversion():
    q = random_quaternions(500)
    both = quat_to_matrices(q)
    reference = quaternion_to_matrix(q)
    assert torch.allclose(both[:, 0], reference, atol=1e-14)
    assert torch.equal(both[:, 1], both[:, 0].transpose(-1, -2))
    # batched over any leading shape, and the same on NumPy arrays given the constants as arrays
    assert torch.equal(quat_to_matrices(q.view(5, 100, 4)).view(500, 2, 3, 3), both)
    coef, eye = (c.numpy() for c in quat_matrix_constants(torch.device("cpu")))
    assert np.array_equal(quat_to_matrices(q.numpy(), coef, eye), both.numpy())


def test_rotation_vectors_match_the_reference_down_to_tiny_angles():
    axes = random_quaternions(300, seed=1)[:, 1:]
    axes = axes / axes.norm(dim=1, keepdim=True)
    angles = torch.logspace(-12, np.log10(3.1), 300, dtype=torch.float64)[:, None]
    v = axes * angles
    q = rotation_vector_to_quaternion(v)
    assert torch.allclose(q, axis_angle_to_quaternion(v), atol=1e-15)
    assert torch.allclose(q.norm(dim=1), torch.ones(300, dtype=torch.float64), atol=1e-15)
    assert torch.equal(
        rotation_vector_to_quaternion(torch.zeros(1, 3, dtype=torch.float64)),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
    )
