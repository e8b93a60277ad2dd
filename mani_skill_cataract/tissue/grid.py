"""A voxel grid of the tissue the blade can reach, stored sparsely as runs along z.

The grid spans a box around the front of the eye: the whole cornea, the limbus and a ring of sclera, down
through the iris to the front of the lens. Only solid tissue is stored (fluids and air are not), and only as
runs: along each vertical column of voxels, consecutive voxels of one tissue form a run. Every stored voxel has
an id, contiguous within a run, so per-environment state is one bit per id. The tissue is a thin shell, so this
is small: at 0.05 mm the default eye has 1.9M tissue voxels (0.23 MB of bits per environment), at 0.01 mm 242M
(29 MB per environment; the runs, shared by all environments, take 149 MB). Measured by benchmarks/tissue_step.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mani_skill_cataract.anatomy.geometry import EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.anatomy.tissue import Tissue, tissue_at

# Tissue that is stored (and can be cut): everything solid.
FLUIDS = (Tissue.AIR, Tissue.AQUEOUS, Tissue.VITREOUS)
SCLERA_RING_M = 1.0e-3  # sclera included beyond the limbus's posterior edge
LENS_DEPTH_M = 0.3e-3  # how much of the lens's front is included
VESSEL_MARGIN_M = 0.12e-3  # vessels stand this far above the globe's surface at most
MIN_VOXEL_SIZE_M = 0.005e-3
MAX_VOXEL_SIZE_M = 0.2e-3  # coarser leaves the cornea fewer than three voxels thick
STATE_BYTES_LIMIT = 64 * 2**20  # per environment (issue: 0.01 mm must fit in 64 MB)


def check_voxel_size(voxel_size_m: float) -> float:
    """The voxel size as a float, or ValueError naming the bad value and the accepted range."""
    try:
        h = float(voxel_size_m)
    except (TypeError, ValueError):
        h = float("nan")
    if not (math.isfinite(h) and MIN_VOXEL_SIZE_M <= h <= MAX_VOXEL_SIZE_M):
        raise ValueError(
            f"voxel_size_m={voxel_size_m!r} is not accepted; use a size in [{MIN_VOXEL_SIZE_M}, {MAX_VOXEL_SIZE_M}] m "
            f"({MIN_VOXEL_SIZE_M * 1e3}-{MAX_VOXEL_SIZE_M * 1e3} mm; 0.05e-3 is the default, 0.01e-3 the reference paper's)"
        )
    return h


@dataclass
class VoxelGrid:
    """Sparse tissue voxels.

    Voxel (i, j, k) spans ``origin_m + [i, i+1) x [j, j+1) x [k, k+1) * voxel_size_m``. Column ``c = i * ny + j``.
    Runs are sorted by ``key = c * nz + k0``; run ``r`` holds ids ``id0[r] .. id0[r] + length[r] - 1``.
    """

    voxel_size_m: float
    origin_m: torch.Tensor  # (3,) float64
    shape: tuple[int, int, int]
    run_key: torch.Tensor  # (R,) int64
    run_length: torch.Tensor  # (R,) int32
    run_label: torch.Tensor  # (R,) uint8
    run_id0: torch.Tensor  # (R,) int64

    @property
    def num_voxels(self) -> int:
        return int(self.run_id0[-1] + self.run_length[-1]) if len(self.run_id0) else 0

    @property
    def device(self) -> torch.device:
        return self.run_key.device

    @property
    def state_words(self) -> int:
        """int32 words of one environment's bitmask."""
        return (self.num_voxels + 31) // 32

    @property
    def static_bytes(self) -> int:
        """Memory of the runs (shared by all environments)."""
        return sum(t.numel() * t.element_size() for t in (self.run_key, self.run_length, self.run_label, self.run_id0))

    def to(self, device) -> "VoxelGrid":
        return VoxelGrid(
            self.voxel_size_m, self.origin_m.to(device), self.shape, self.run_key.to(device),
            self.run_length.to(device), self.run_label.to(device), self.run_id0.to(device),
        )

    # ------------------------------------------------------------------------------------------- queries
    def lookup(self, points_m: torch.Tensor) -> torch.Tensor:
        """Voxel ids (int64, -1 outside the stored tissue) of world points (..., 3)."""
        nx, ny, nz = self.shape
        ijk = torch.floor((points_m.to(torch.float64) - self.origin_m) / self.voxel_size_m).to(torch.int64)
        i, j, k = ijk.unbind(-1)
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (k >= 0) & (k < nz)
        key = (i * ny + j) * nz + k
        run = torch.searchsorted(self.run_key, key.clamp(min=0).reshape(-1), right=True).reshape(key.shape) - 1
        run_c = run.clamp(min=0)
        start = self.run_key[run_c]
        hit = inside & (run >= 0) & (key < start + self.run_length[run_c])
        return torch.where(hit, self.run_id0[run_c] + (key - start), torch.full_like(key, -1))

    def _run_of(self, ids: torch.Tensor) -> torch.Tensor:
        return torch.searchsorted(self.run_id0, ids, right=True) - 1

    def labels(self, ids: torch.Tensor) -> torch.Tensor:
        """Tissue labels (uint8) of voxel ids (all >= 0)."""
        return self.run_label[self._run_of(ids)]

    def indices(self, ids: torch.Tensor) -> torch.Tensor:
        """Voxel indices (i, j, k) (int64, (..., 3)) of voxel ids (all >= 0)."""
        nx, ny, nz = self.shape
        run = self._run_of(ids)
        key = self.run_key[run] + (ids - self.run_id0[run])
        k = key % nz
        col = key // nz
        return torch.stack([col // ny, col % ny, k], dim=-1)

    def centers(self, ids: torch.Tensor) -> torch.Tensor:
        """World centres (float64, (..., 3)) of voxel ids (all >= 0)."""
        return self.index_centers(self.indices(ids))

    def index_centers(self, ijk: torch.Tensor) -> torch.Tensor:
        """World centres (float64, (..., 3)) of voxel indices (..., 3)."""
        return self.origin_m.to(ijk.device) + (ijk.to(torch.float64) + 0.5) * self.voxel_size_m

    # ------------------------------------------------------------------------------------------- building
    @classmethod
    def from_columns(cls, voxel_size_m, origin_m, shape, labels_fn, candidates_fn, device="cpu", chunk_columns=4096):
        """Build from a label function over world points (N, 3) and per-column candidate z-intervals.

        ``candidates_fn(x, y)`` gives for column centres (C,) a (C, M, 2) array of z-intervals (m) where stored
        tissue can be (empty intervals have low >= high); only voxels with centres inside them are labelled.
        """
        h = check_voxel_size(voxel_size_m)
        nx, ny, nz = shape
        origin = torch.as_tensor(origin_m, dtype=torch.float64)
        keys, lengths, labels = [], [], []
        cols = torch.arange(nx * ny, dtype=torch.int64)
        for start in range(0, nx * ny, chunk_columns):
            c = cols[start : start + chunk_columns]
            x = origin[0] + (c // ny + 0.5) * h
            y = origin[1] + (c % ny + 0.5) * h
            zr = candidates_fn(x, y)  # (C, M, 2)
            k_lo = torch.clamp(torch.floor((zr[..., 0] - origin[2]) / h), 0, nz).to(torch.int64)
            k_hi = torch.clamp(torch.ceil((zr[..., 1] - origin[2]) / h), 0, nz).to(torch.int64)
            empty = k_hi <= k_lo
            first = torch.where(empty, torch.full_like(k_lo, nz), k_lo).amin(dim=1)
            last = torch.where(empty, torch.zeros_like(k_hi), k_hi).amax(dim=1)
            if int((last - first).max()) <= 0:
                continue
            L = int((last - first).clamp(min=0).max())
            kk = first[:, None] + torch.arange(L)[None]
            in_any = (kk[:, None, :] >= k_lo[..., None]) & (kk[:, None, :] < k_hi[..., None]) & ~empty[..., None]
            valid = in_any.any(dim=1) & (kk < nz)
            pts = torch.stack([x[:, None].expand(-1, L), y[:, None].expand(-1, L), origin[2] + (kk + 0.5) * h], -1)
            lab = torch.zeros(valid.shape, dtype=torch.uint8)
            lab[valid] = labels_fn(pts[valid])
            solid = valid & ~torch.isin(lab, torch.tensor([int(t) for t in FLUIDS], dtype=torch.uint8))
            # Runs: a new run starts where a solid voxel follows a non-solid one or another label.
            prev_lab = torch.cat([torch.zeros_like(lab[:, :1]), lab[:, :-1]], dim=1)
            prev_solid = torch.cat([torch.zeros_like(solid[:, :1]), solid[:, :-1]], dim=1)
            starts = solid & (~prev_solid | (lab != prev_lab))
            ci, kj = torch.nonzero(starts, as_tuple=True)
            if ci.numel() == 0:
                continue
            # Run length: distance to the next start or non-solid voxel in the same column.
            boundary = torch.cat([starts | ~solid, torch.ones_like(solid[:, :1])], dim=1)  # (C, L+1)
            idx = torch.arange(L + 1).expand(boundary.shape[0], -1)
            nxt = torch.where(boundary, idx, torch.full_like(idx, L + 1))
            nxt = torch.flip(torch.cummin(torch.flip(nxt, [1]), dim=1).values, [1])  # next boundary at or after
            run_len = nxt[ci, kj + 1] - kj
            keys.append(c[ci] * nz + kk[ci, kj])
            lengths.append(run_len.to(torch.int32))
            labels.append(lab[ci, kj])
        if not keys:
            raise ValueError("the voxel grid holds no tissue")
        key = torch.cat(keys)
        order = torch.argsort(key)
        length = torch.cat(lengths)[order]
        id0 = torch.cumsum(length.to(torch.int64), 0) - length.to(torch.int64)
        grid = cls(h, origin, (nx, ny, nz), key[order], length, torch.cat(labels)[order], id0)
        return grid.to(device)

    @classmethod
    def for_eye(cls, params: EyeParams, voxel_size_m: float, device="cpu") -> "VoxelGrid":
        """The grid of one eye."""
        h = check_voxel_size(voxel_size_m)
        g = build_geometry(params, dtype=torch.float64)
        f = lambda name: float(getattr(g, name)[0])  # noqa: E731
        r_box = f("r_l") + f("w_l") + SCLERA_RING_M
        z_lo = min(float(g.iris_back_z(g.r_iris[:, None])[0, 0]), f("z_la") - LENS_DEPTH_M)
        z_hi = float(g.apex_z[0]) + VESSEL_MARGIN_M
        n_xy = int(math.ceil(2 * r_box / h))
        nz = int(math.ceil((z_hi - z_lo) / h))
        origin = torch.tensor([-n_xy * h / 2, -n_xy * h / 2, z_lo], dtype=torch.float64)
        estimate = _estimate_voxels(g, r_box, h)
        if estimate / 8 > STATE_BYTES_LIMIT:
            finest = h * (estimate / 8 / STATE_BYTES_LIMIT) ** (1 / 3)
            raise ValueError(
                f"voxel_size_m={voxel_size_m!r} is too fine: about {estimate / 1e6:.0f}M tissue voxels need "
                f"{estimate / 8 / 2**20:.0f} MB per environment, over the {STATE_BYTES_LIMIT // 2**20} MB bound; "
                f"use voxel_size_m >= {finest:.2e}"
            )

        def candidates(x, y):
            # Three intervals per column: the corneoscleral shell (and vessels on it), the iris, the lens's front.
            r = torch.sqrt(x * x + y * y)[None]
            top = torch.maximum(
                g.z_ca[:, None] + torch.sqrt(torch.clamp(g.R_a[:, None] ** 2 - r**2, min=0.0)),
                torch.sqrt(torch.clamp(g.R_g[:, None] ** 2 - r**2, min=0.0)),
            ) + VESSEL_MARGIN_M
            top = torch.where(r > r_box + h, torch.full_like(top, z_lo), top)
            shell = torch.stack([g.inner_wall_z(r) - 2 * h, top], dim=-1)
            back = g.iris_back_z(r)
            iris_zone = (r >= g.r_pupil[:, None] - h) & (r <= g.r_iris[:, None] + h)
            iris = torch.stack([back - h, torch.where(iris_zone, back + g.t_iris[:, None] + h, back - h)], dim=-1)
            lens_top = g.lens_anterior_z(torch.minimum(r, g.r_le[:, None]))
            lens = torch.stack([torch.full_like(r, z_lo), torch.where(r <= g.r_le[:, None] + h, lens_top + h, torch.full_like(r, z_lo))], dim=-1)
            return torch.stack([shell, iris, lens], dim=-2)[0]

        return cls.from_columns(h, origin, (n_xy, n_xy, nz), lambda p: tissue_at(g, p), candidates, device=device)


def _estimate_voxels(g: EyeGeometry, r_box: float, h: float) -> float:
    """Rough count of stored voxels (shell + iris + lens cap) from the profile functions, before building."""
    r = torch.linspace(0.0, r_box, 400, dtype=torch.float64)[None]
    outer = torch.maximum(g.z_ca[:, None] + torch.sqrt(torch.clamp(g.R_a[:, None] ** 2 - r**2, min=0.0)),
                          torch.sqrt(torch.clamp(g.R_g[:, None] ** 2 - r**2, min=0.0)))
    shell = (outer - g.inner_wall_z(r)).clamp(min=0)
    iris = torch.where((r >= g.r_pupil[:, None]) & (r <= g.r_iris[:, None]), g.t_iris[:, None], torch.zeros_like(r))
    lens = torch.where(r <= g.r_le[:, None], torch.full_like(r, LENS_DEPTH_M), torch.zeros_like(r))
    area = 2 * math.pi * r * (r_box / 399)
    return float(((shell + iris + lens) * area).sum()) / h**3
