"""A voxel grid of the tissue the blade can reach, stored sparsely as runs along z.

The grid spans a box around the front of the eye: the whole cornea, the limbus and a ring of sclera, down
through the iris to the front of the lens. Only solid tissue is stored (fluids and air are not), and only as
runs: along each vertical column of voxels, consecutive voxels of one tissue form a run. Every stored voxel has
an id, contiguous within a run, so per-environment state is one bit per id. The tissue is a thin shell, so this
is small: at 0.05 mm the default eye has 1.9M tissue voxels (0.23 MB of bits per environment), at 0.01 mm 242M
(29 MB per environment; the runs and their column index, shared by all environments, take 189 MB). Measured by
benchmarks/tissue_step.py.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field

import torch

from mani_skill_cataract.anatomy.geometry import EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.labels import Tissue, tissue_at
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.tissue.arrays import NumpyOps, ops_of

# Tissue that is stored (and can be cut): everything solid.
FLUIDS = (Tissue.AIR, Tissue.AQUEOUS, Tissue.VITREOUS)
SCLERA_RING_M = 1.0e-3  # sclera included beyond the limbus's posterior edge
LENS_DEPTH_M = 0.3e-3  # how much of the lens's front is included
VESSEL_MARGIN_M = 0.12e-3  # vessels stand this far above the globe's surface at most
MIN_VOXEL_SIZE_M = 0.005e-3
MAX_VOXEL_SIZE_M = 0.2e-3  # coarser leaves the cornea fewer than three voxels thick
STATE_BYTES_LIMIT = 64 * 2**20  # per environment (issue: 0.01 mm must fit in 64 MB)
OPEN_BELOW, OPEN_ABOVE = 1, 2  # bits of VoxelGrid.run_open


def single_threaded_on_cpu(method):
    """Run a method of an object with a ``device`` on one torch thread when that device is the CPU.

    The tensors of a step or a query are small (thousands of elements): torch's thread pool only adds latency,
    and next to PhysX's worker threads a lot of it (on 2 cores a model step took 66 ms instead of 6, and a
    query of the removed voxels 29 ms instead of 1).
    """

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        threads = torch.get_num_threads()
        if self.device.type != "cpu" or threads == 1:
            return method(self, *args, **kwargs)
        torch.set_num_threads(1)
        try:
            return method(self, *args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return wrapper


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

    Lookups go through a per-column index (``col_run``: the column's first run; ``col_k_lo``, ``col_k_hi``: the k
    range its runs cover) and a few fixed binary-search steps within the column (columns hold few runs): a search over all
    runs cost ~0.1 us a point, most of a model step. Points outside their column's span (air above the eye, most
    of the blade's blunt samples) skip the search. The index is derived from the runs, not stored.

    The queries (:meth:`keys`, :meth:`find`) take torch tensors or NumPy arrays (the
    model's step on the CPU, see :mod:`~mani_skill_cataract.tissue.arrays`) and answer in the same kind.
    """

    voxel_size_m: float
    origin_m: torch.Tensor  # (3,) float64
    shape: tuple[int, int, int]
    run_key: torch.Tensor  # (R,) int64
    run_length: torch.Tensor  # (R,) int32
    run_label: torch.Tensor  # (R,) uint8
    run_id0: torch.Tensor  # (R,) int64
    col_run: torch.Tensor = field(init=False, repr=False, compare=False)  # (nx * ny,) int32
    col_k_lo: torch.Tensor = field(init=False, repr=False, compare=False)  # (nx * ny,) int32: the column's runs
    col_k_hi: torch.Tensor = field(init=False, repr=False, compare=False)  # cover k in [k_lo, k_hi)
    key_weights: torch.Tensor = field(init=False, repr=False, compare=False)  # (3,) float64: (ny nz, nz, 1)
    run_open: torch.Tensor = field(init=False, repr=False, compare=False)  # (R,) uint8: OPEN_BELOW | OPEN_ABOVE bits
    _views: dict = field(init=False, repr=False, compare=False)  # backend name -> its arrays of the runs

    def __post_init__(self):
        nx, ny, nz = self.shape
        if len(self.run_key) >= 2**31:
            raise ValueError(f"{len(self.run_key)} runs overflow the int32 column index")
        per_col = torch.bincount(self.run_key // nz, minlength=nx * ny)
        # A column's first run; an empty column's is the next run (or the last one), whose range never holds it.
        first = torch.cumsum(per_col, 0) - per_col
        self._last_run = max(len(self.run_key) - 1, 0)
        self.col_run = first.clamp(max=self._last_run).to(torch.int32)
        col, k0 = self.run_key // nz, self.run_key % nz
        lo = torch.full((nx * ny,), nz, dtype=torch.int64, device=col.device).scatter_reduce_(0, col, k0, "amin")
        hi = torch.zeros_like(lo).scatter_reduce_(0, col, k0 + self.run_length, "amax")
        self.col_k_lo, self.col_k_hi = lo.to(torch.int32), hi.to(torch.int32)  # an empty column's [nz, 0) holds no k
        most = int(per_col.max())
        # Search steps (..., 2, 1) that reach any of a column's runs from its first.
        self._steps = [1 << b for b in reversed(range(max(most - 1, 0).bit_length()))]
        self._shape_f = torch.tensor(self.shape, dtype=torch.float64, device=self.run_key.device)
        self.key_weights = torch.tensor([ny * nz, nz, 1], dtype=torch.float64, device=self.run_key.device)
        # Whether a run's bottom (top) voxel is a tissue surface: no stored voxel right below (above) it in its
        # column. The next run (sorted by key) is the only one that can start right above a run's top, in the same
        # column unless the top is the column's last voxel.
        top = self.run_key + self.run_length - 1
        touching = (self.run_key[1:] == top[:-1] + 1) & (top[:-1] % nz < nz - 1)  # run r's top meets run r+1's bottom
        closed = torch.zeros(len(self.run_key) + 1, dtype=torch.bool, device=col.device)
        closed[1:-1] = touching
        self.run_open = (~closed[:-1]).to(torch.uint8) * OPEN_BELOW + (~closed[1:]).to(torch.uint8) * OPEN_ABOVE
        self._views = {}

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
        runs = (
            self.run_key,
            self.run_length,
            self.run_label,
            self.run_id0,
            self.run_open,
            self.col_run,
            self.col_k_lo,
            self.col_k_hi,
        )
        return sum(t.numel() * t.element_size() for t in runs)

    def to(self, device) -> "VoxelGrid":
        moved = copy.copy(self)  # the index moves with the runs rather than being rebuilt
        for name in _TENSORS:
            setattr(moved, name, getattr(self, name).to(device))
        moved._views = {}
        return moved

    def arrays(self, ops) -> dict:
        """The grid's tensors as arrays of backend ``ops`` (views, made once)."""
        views = self._views.get(ops.name)
        if views is None:
            views = self._views[ops.name] = {name: ops.view(getattr(self, name)) for name in _TENSORS}
        return views

    def _backend(self, a) -> tuple:
        ops = ops_of(a)
        return ops, self.arrays(ops)

    # ------------------------------------------------------------------------------------------- queries
    @single_threaded_on_cpu
    def lookup(self, points_m: torch.Tensor) -> torch.Tensor:
        """Voxel ids (int64, -1 outside the stored tissue) of world points (..., 3)."""
        key = self.keys(points_m)
        return self.find(key.reshape(-1))[0].view(key.shape)

    def keys(self, points_m, axis: int = -1):
        """Voxel keys ``c * nz + k`` (int64; -1 outside the grid's box) of world points whose coordinates lie
        along ``axis``: -1 for points (..., 3); -2 for (..., 3, N), the layout in which NumPy's arithmetic runs
        along N rather than in loops of 3 (several times faster on large sweeps).

        Inside the box ``coords . key_weights`` is the key (whole numbers well below 2^53: exact).
        """
        if axis not in (-1, -2):
            raise ValueError(f"axis={axis!r} is not accepted; use -1 (points (..., 3)) or -2 (points (..., 3, N))")
        ops, a = self._backend(points_m)
        if isinstance(points_m, torch.Tensor):
            points_m = points_m.to(torch.float64)
        along = (3,) if axis == -1 else (3, 1)
        coords = ops.floor((points_m - a["origin_m"].reshape(along)) / self.voxel_size_m)
        inside = ((coords >= 0) & (coords < a["_shape_f"].reshape(along))).all(axis)
        flat = coords @ a["key_weights"] if axis == -1 else a["key_weights"] @ coords
        return ops.astype(ops.where(inside, flat, -1.0), ops.int64)

    def find(self, key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Voxel ids (int64, -1 where no stored voxel) and runs (int32) of voxel keys (1-D, from :meth:`keys`).

        The run of a stored voxel is its own, so ``run_label[run]`` is its label (elsewhere it is some run).
        """
        ops, a = self._backend(key)
        run_key, nz = a["run_key"], self.shape[2]
        col = ops.clip(key, lo=0) // nz
        k = key - col * nz  # -1 outside the box: below every span
        sel = ops.flatnonzero((k >= ops.take(a["col_k_lo"], col)) & (k < ops.take(a["col_k_hi"], col)))
        ids, runs = ops.full(len(key), -1, key), ops.full(len(key), 0, a["col_run"])
        key, run = ops.take(key, sel), ops.take(a["col_run"], ops.take(col, sel))
        for step in self._steps:  # to the column's last run that starts at or before the key
            cand = ops.clip(run + step, hi=self._last_run)
            run = ops.where(ops.take(run_key, cand) <= key, cand, run)
        offset = key - ops.take(run_key, run)
        hit = (offset >= 0) & (offset < ops.take(a["run_length"], run))
        ids[sel] = ops.where(hit, ops.take(a["run_id0"], run) + offset, -1)
        runs[sel] = run
        return ids, runs

    # These take torch tensors, or NumPy arrays for a grid on the CPU (the env's wound measures there), and answer
    # in the same kind.
    def run_of(self, ids: torch.Tensor) -> torch.Tensor:
        """Runs (int64) of voxel ids (all >= 0)."""
        ops, a = self._backend(ids)
        return ops.searchsorted(a["run_id0"], ids, right=True) - 1

    @single_threaded_on_cpu
    def labels(self, ids: torch.Tensor) -> torch.Tensor:
        """Tissue labels (uint8) of voxel ids (all >= 0)."""
        return self._backend(ids)[1]["run_label"][self.run_of(ids)]

    def locate(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Runs (int64), offsets within their runs and keys ``c * nz + k`` of voxel ids (all >= 0)."""
        a = self._backend(ids)[1]
        run = self.run_of(ids)
        offset = ids - a["run_id0"][run]
        return run, offset, a["run_key"][run] + offset

    def key_indices(self, key: torch.Tensor) -> torch.Tensor:
        """Voxel indices (i, j, k) (int64, (..., 3)) of voxel keys."""
        nx, ny, nz = self.shape
        col = key // nz
        return ops_of(key).stack([col // ny, col % ny, key % nz], -1)

    @single_threaded_on_cpu
    def indices(self, ids: torch.Tensor) -> torch.Tensor:
        """Voxel indices (i, j, k) (int64, (..., 3)) of voxel ids (all >= 0)."""
        return self.key_indices(self.locate(ids)[2])

    def centers(self, ids: torch.Tensor) -> torch.Tensor:
        """World centres (float64, (..., 3)) of voxel ids (all >= 0)."""
        return self.index_centers(self.indices(ids))

    def index_centers(self, ijk: torch.Tensor) -> torch.Tensor:
        """World centres (float64, (..., 3)) of voxel indices (..., 3)."""
        ops, a = self._backend(ijk)
        origin = a["origin_m"] if ops is NumpyOps else self.origin_m.to(ijk.device)
        return origin + (ops.astype(ijk, ops.float64) + 0.5) * self.voxel_size_m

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
            top = (
                torch.maximum(
                    g.z_ca[:, None] + torch.sqrt(torch.clamp(g.R_a[:, None] ** 2 - r**2, min=0.0)),
                    torch.sqrt(torch.clamp(g.R_g[:, None] ** 2 - r**2, min=0.0)),
                )
                + VESSEL_MARGIN_M
            )
            top = torch.where(r > r_box + h, torch.full_like(top, z_lo), top)
            shell = torch.stack([g.inner_wall_z(r) - 2 * h, top], dim=-1)
            back = g.iris_back_z(r)
            iris_zone = (r >= g.r_pupil[:, None] - h) & (r <= g.r_iris[:, None] + h)
            iris = torch.stack([back - h, torch.where(iris_zone, back + g.t_iris[:, None] + h, back - h)], dim=-1)
            lens_top = g.lens_anterior_z(torch.minimum(r, g.r_le[:, None]))
            lens = torch.stack(
                [
                    torch.full_like(r, z_lo),
                    torch.where(r <= g.r_le[:, None] + h, lens_top + h, torch.full_like(r, z_lo)),
                ],
                dim=-1,
            )
            return torch.stack([shell, iris, lens], dim=-2)[0]

        return cls.from_columns(h, origin, (n_xy, n_xy, nz), lambda p: tissue_at(g, p), candidates, device=device)


_TENSORS = (
    "origin_m",
    "run_key",
    "run_length",
    "run_label",
    "run_id0",
    "run_open",
    "col_run",
    "col_k_lo",
    "col_k_hi",
    "_shape_f",
    "key_weights",
)


def _estimate_voxels(g: EyeGeometry, r_box: float, h: float) -> float:
    """Rough count of stored voxels (shell + iris + lens cap) from the profile functions, before building."""
    r = torch.linspace(0.0, r_box, 400, dtype=torch.float64)[None]
    outer = torch.maximum(
        g.z_ca[:, None] + torch.sqrt(torch.clamp(g.R_a[:, None] ** 2 - r**2, min=0.0)),
        torch.sqrt(torch.clamp(g.R_g[:, None] ** 2 - r**2, min=0.0)),
    )
    shell = (outer - g.inner_wall_z(r)).clamp(min=0)
    iris = torch.where((r >= g.r_pupil[:, None]) & (r <= g.r_iris[:, None]), g.t_iris[:, None], torch.zeros_like(r))
    lens = torch.where(r <= g.r_le[:, None], torch.full_like(r, LENS_DEPTH_M), torch.zeros_like(r))
    area = 2 * math.pi * r * (r_box / 399)
    return float(((shell + iris + lens) * area).sum()) / h**3
