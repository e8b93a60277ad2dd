"""The eye of a running environment: its dimensions, derived geometry, and queries on world points."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Sequence

import torch

from mani_skill_cataract.anatomy.geometry import EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.labels import tissue_at
from mani_skill_cataract.anatomy.meshes import RENDER_MESH, build_meshes, write_meshes
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.paths import EYE_ASSET_DIR, cache_dir, cache_key, cached_folder

PROFILE_SAMPLES = 1025  # the posterior corneal profile's table: ~6 um apart, interpolation error well under 1 um


class Eye:
    """The eyes of ``B`` parallel environments (one per sub-scene), on the env's device.

    Attributes:
        params: one :class:`EyeParams` per environment (all equal unless anatomy is randomised).
        geometry: the batched :class:`EyeGeometry` (metres).
    """

    def __init__(self, params: Sequence[EyeParams], device: torch.device | str = "cpu"):
        self.params: tuple[EyeParams, ...] = tuple(params)
        self.geometry: EyeGeometry = build_geometry(self.params, device=device)

    @property
    def num_envs(self) -> int:
        return len(self.params)

    @property
    def apex_m(self) -> torch.Tensor:
        """(B, 3) world position of the corneal apex."""
        g = self.geometry
        z = torch.zeros(g.batch_size, 3, device=g.device)
        z[:, 2] = g.apex_z
        return z

    @property
    def limbus_radius_m(self) -> torch.Tensor:
        """(B,) radius of the clear cornea, where the limbus begins (half the HVID)."""
        return self.geometry.r_l

    @cached_property
    def _posterior_table(self) -> torch.Tensor:
        """(B, PROFILE_SAMPLES) z of the posterior corneal surface at radii evenly spaced over [0, r_l]."""
        u = torch.linspace(0.0, 1.0, PROFILE_SAMPLES, dtype=self.geometry.R_g.dtype, device=self.geometry.device)
        return self.geometry.cornea_posterior_z(self.geometry.r_l[:, None] * u)

    def cornea_posterior_z_m(self, r_m: torch.Tensor) -> torch.Tensor:
        """(B,) z of the posterior corneal surface at radii ``r_m`` (B,), clamped to [0, r_l].

        Interpolated in a per-eye table: the exact solve (:meth:`EyeGeometry.cornea_posterior_z`) bisects, too slow
        for every step.
        """
        table = self._posterior_table
        x = torch.clamp(r_m.to(table.dtype) / self.geometry.r_l, 0.0, 1.0) * (PROFILE_SAMPLES - 1)
        i = torch.clamp(x.floor().to(torch.int64), max=PROFILE_SAMPLES - 2)
        f = x - i.to(x.dtype)
        flat = table.reshape(-1)
        row0 = self._row_starts  # i's index into the flat table
        return flat[row0 + i] * (1 - f) + flat[row0 + i + 1] * f

    @cached_property
    def _row_starts(self) -> torch.Tensor:
        """(B,) int64: where each eye's row of the posterior table starts in the flat table."""
        return torch.arange(self.geometry.batch_size, device=self.geometry.device) * PROFILE_SAMPLES

    def cornea_anterior_z_m(self, r_m: torch.Tensor) -> torch.Tensor:
        """z of the anterior corneal sphere at radii ``r_m`` (B, ...) (inside the limbus: the corneal surface)."""
        g = self.geometry
        r = r_m.to(g.R_a.dtype)
        b = lambda x: g._b(x, r)  # noqa: E731
        return b(g.z_ca) + torch.sqrt(torch.clamp(b(g.R_a) ** 2 - r**2, min=0.0))

    @cached_property
    def cornea_center_m(self) -> torch.Tensor:
        """(B, 3) the cornea's geometric centre: the centroid of its solid (on the optical axis)."""
        g = self.geometry
        u = torch.linspace(0.0, 1.0, PROFILE_SAMPLES, dtype=g.R_g.dtype, device=g.device)
        r = g.r_l[:, None] * u
        top, bottom = self.cornea_anterior_z_m(r), self._posterior_table
        weight = r * (top - bottom)  # volume of the ring at radius r, per unit radius (up to 2 pi)
        z = (weight * (top + bottom) / 2).sum(1) / weight.sum(1)
        out = torch.zeros(g.batch_size, 3, dtype=torch.float32, device=g.device)
        out[:, 2] = z.to(torch.float32)
        return out

    def tissue_at(self, points_m: torch.Tensor) -> torch.Tensor:
        """Labels (uint8, values of :class:`~mani_skill_cataract.anatomy.Tissue`) of world points.

        ``points_m`` is (B, N, 3), or (N, 3) for a single environment.
        """
        return tissue_at(self.geometry, points_m)

    def surface_distance_m(self, points_m: torch.Tensor) -> torch.Tensor:
        """Signed distance (m) from world points (B, N, 3) to the eye's outer surface, positive outside."""
        g = self.geometry
        return g.surface_distance(points_m.to(g.device, g.R_g.dtype))


def mesh_dir(params: EyeParams, stage: str, cache_root: Path | None = None) -> Path:
    """Folder holding the meshes of ``params`` at ``stage``.

    The default eye's meshes ship in ``assets/``; any other eye's drawn meshes (tens of kB) are generated once
    and cached (under ``$MANI_SKILL_CATARACT_CACHE`` or ``~/.cache/mani_skill_cataract``), keyed by its
    dimensions.
    """
    if params == EyeParams():
        return EYE_ASSET_DIR / stage
    out = (cache_root or cache_dir()) / "eyes" / stage / cache_key(params=params.to_dict())
    drawn = set(RENDER_MESH.values()) | {"render/cornea_glass"}  # what the env loads; tissue solids stay out
    return cached_folder(
        out, lambda tmp: write_meshes({k: m for k, m in build_meshes(params, stage).items() if k in drawn}, tmp)
    )
