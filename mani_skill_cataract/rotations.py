"""Rotations: unit quaternions (wxyz) to rotation matrices in few array operations (torch and NumPy alike),
rotation vectors to quaternions, and the Euler chain of the keratome's joints.

Per-step code on one environment is bound by its count of small array calls (each ~5-10 us on the CPU), and the
usual formulas (``1 - 2 (y y + z z)``, ``2 (x y - w z)``, ...) take some thirty; ManiSkill's ``quaternion_to_matrix``
about twenty. :func:`quat_to_matrices` takes three, and gives the transpose as well.
"""

from __future__ import annotations

import functools

import torch


def _quat_matrix_coefficients() -> torch.Tensor:
    """(16, 18): the entries of a rotation matrix and of its transpose, minus the identity's, as combinations of
    the products q_a q_b (wxyz), flat."""
    c = torch.zeros(4, 4, 2, 3, 3, dtype=torch.float64)
    w, x, y, z = range(4)
    for (i, j), terms in {
        (0, 0): [(-2, y, y), (-2, z, z)],
        (0, 1): [(2, x, y), (-2, w, z)],
        (0, 2): [(2, x, z), (2, w, y)],
        (1, 0): [(2, x, y), (2, w, z)],
        (1, 1): [(-2, x, x), (-2, z, z)],
        (1, 2): [(2, y, z), (-2, w, x)],
        (2, 0): [(2, x, z), (-2, w, y)],
        (2, 1): [(2, y, z), (2, w, x)],
        (2, 2): [(-2, x, x), (-2, y, y)],
    }.items():
        for coef, a, b in terms:
            c[a, b, 0, i, j] = coef
            c[a, b, 1, j, i] = coef
    return c.reshape(16, 18)


_COEFFICIENTS = _quat_matrix_coefficients()
_IDENTITIES = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).contiguous()


@functools.lru_cache(maxsize=None)
def quat_matrix_constants(
    device: torch.device, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """The constants of :func:`quat_to_matrices` on ``device``: (16, 18) coefficients and two identities (2, 3, 3).

    Made once per device and dtype and shared: read them, never write to them.
    """
    return _COEFFICIENTS.to(device, dtype), _IDENTITIES.to(device, dtype)


def quat_to_matrices(q, coef=None, eye=None):
    """(..., 4) wxyz unit quaternions -> (..., 2, 3, 3): the rotation matrices and their transposes.

    ``coef`` and ``eye`` are :func:`quat_matrix_constants` as arrays of q's backend and dtype; for torch they
    default to those of q's device and dtype.
    Equal to the usual formulas to the bit: each entry sums two products scaled by 2 (exact), and zeros. The
    transposes come made, rather than as transposed views, which slow every product with them.
    """
    if coef is None:
        coef, eye = quat_matrix_constants(q.device, q.dtype)
    lead = tuple(q.shape[:-1])
    products = (q[..., :, None] * q[..., None, :]).reshape(lead + (16,))
    return (products @ coef).reshape(lead + (2, 3, 3)) + eye


def rotation_vector_to_quaternion(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors (axis * angle, rad) -> (..., 4) wxyz unit quaternions."""
    half = 0.5 * torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    # sin(half) / (2 half), with its series near 0 (where the quotient loses digits)
    small = half < 1e-4
    scale = torch.where(small, 0.5 - half * half / 12, torch.sin(half) / torch.where(small, 1.0, 2 * half))
    return torch.cat([torch.cos(half), v * scale], -1)


def euler_zyx_to_matrix(yaw: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """(N,) angles (rad) -> (N, 3, 3) ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    cy, sy, cp, sp, cr, sr = yaw.cos(), yaw.sin(), pitch.cos(), pitch.sin(), roll.cos(), roll.sin()
    return torch.stack(
        [
            torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            torch.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )
