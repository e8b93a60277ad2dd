"""Geometry of the incision's wound, measured from the removed voxels of a :class:`TissueModel`.

A clear corneal incision has two openings joined by a tunnel through the stroma: the **external opening**, where
the blade crossed the corneal surface, and the **internal opening**, where it crossed the posterior surface
(Descemet's membrane and the endothelium). A removed corneal voxel belongs to the external opening when it is the
top of its column's tissue (air above it), to the internal one when it is the bottom (aqueous below): the
surfaces at any voxel size, even where a 0.01-0.05 mm layer is thinner than a voxel. :func:`wound_geometry` measures, for every
environment, from the voxels removed so far (cut or torn alike):

``external_center_m`` (B, 3), metres, world (eye) frame
    Centroid of the removed surface voxels' centres: the middle of the external opening.
``external_width_m`` (B,), metres
    Extent of those voxels along the opening's long axis, plus one voxel size (so that it measures the voxels'
    cubes, not their centres). The long axis is the principal (largest-variance) axis of the voxel centres; the
    smallest-variance axis stands for the opening's normal, so the long axis lies in the opening's tangent plane
    and nothing depends on the eye's frame. It is a chord: on the cornea (radius about 7.8 mm) it falls short of
    the arc length by far less than a voxel for a 2-3 mm wound. A voxel counts as removed when any part of it
    is cut, so the width errs high: a cut exactly as wide as the blade measures 1 to about 2 voxels wider
    (exactly one voxel when the wound's long axis lies along a grid axis; up to about 2.1 voxels when oblique).
    Compare with the blade's width, allowing for that: a wound wider than the blade by more than about 0.3 mm
    is a complication.
``internal_center_m`` (B, 3), ``internal_width_m`` (B,), metres
    The same for the removed posterior-surface voxels: the internal opening into the anterior chamber.
``internal_perforations`` (B,) int64
    Number of separate openings of the posterior surface: connected components (8-connectivity over the grid's
    columns, as the surface is a height field) of its removed voxels, where openings at most
    ``PERFORATION_GAP_VOXELS`` = 2 columns apart are one and specks under ``MIN_PERFORATION_AREA_M2`` = 0.01 mm^2
    are none (voxels of the surface's staircase clipped beside the opening). One for a clean entry; several mean
    a ragged internal opening. 0 until the surface is breached.
``tunnel_length_m`` (B,), metres
    Distance from the external opening's centre to the internal one's: the length of the tunnel through the
    stroma (about 2 mm for a good incision, under about 1.5 mm leaks). As the centres lie at the layers'
    mid-depths it includes half of each surface layer's thickness along the tunnel (for the real eye's 0.05 mm
    epithelium and 0.01-0.02 mm Descemet-endothelium, a few hundredths of a millimetre).

Widths and centres are NaN (and the tunnel length NaN until both openings exist) where an environment has no
such opening yet. All outputs are float32 (perforations int64) on the model's device. The removed-voxel counts
per tissue are the model's ``cut_count + torn_count``; they are not repeated here.

Everything is batched torch except the connected-components step, which runs on the CPU with
:func:`scipy.ndimage.label` over a dense box of each environment's internal-opening columns.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from mani_skill_cataract.anatomy.labels import CORNEA_LAYERS
from mani_skill_cataract.tissue.grid import OPEN_ABOVE, OPEN_BELOW
from mani_skill_cataract.tissue.model import TissueModel

OPENINGS = ("external", "internal")
PERFORATION_GAP_VOXELS = 2  # openings this many voxel columns apart or closer are one
MIN_PERFORATION_AREA_M2 = (0.1e-3) ** 2  # a hole smaller than 0.1 x 0.1 mm is a voxel speck, not a perforation
_NAN = float("nan")


def _opening(centres: torch.Tensor, env: torch.Tensor, num_envs: int, h: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env centroid (B, 3) and long-axis extent + h (B,) of voxel centres (N, 3) float64; NaN where empty."""
    count = torch.bincount(env, minlength=num_envs).to(torch.float64)
    some = count > 0
    per_env = count.clamp(min=1.0)
    mean = torch.zeros(num_envs, 3, dtype=centres.dtype, device=centres.device).index_add_(0, env, centres)
    mean = mean / per_env[:, None]
    d = centres - mean[env]
    cov = torch.zeros(num_envs, 3, 3, dtype=d.dtype, device=d.device).index_add_(0, env, d[:, :, None] * d[:, None, :])
    cov = torch.where(some[:, None, None], cov / per_env[:, None, None], torch.eye(3, dtype=d.dtype, device=d.device))
    _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues: [..., 0] ~ the opening's normal, [..., -1] its long axis
    along = (d * vecs[env, :, -1]).sum(-1)
    hi = torch.full((num_envs,), -math.inf, dtype=count.dtype, device=count.device).scatter_reduce_(
        0, env, along, "amax"
    )
    lo = torch.full((num_envs,), math.inf, dtype=count.dtype, device=count.device).scatter_reduce_(
        0, env, along, "amin"
    )
    width = torch.where(some, hi - lo + h, _NAN)
    return torch.where(some[:, None], mean, _NAN), width


def count_openings(columns: np.ndarray, voxel_size_m: float) -> int:
    """Separate openings among the posterior-surface columns ``columns`` (N, 2) (voxel indices i, j; repeats
    count once).

    Openings at most ``PERFORATION_GAP_VOXELS`` columns apart count as one, and specks smaller than
    ``MIN_PERFORATION_AREA_M2`` as none: at a coarse voxel size the blade's plane clips single voxels of the posterior
    surface's staircase just beside the opening, which are not separate holes in the membrane.
    """
    if len(columns) == 0:
        return 0
    from scipy import ndimage

    local = columns - columns.min(0) + 1
    box = np.zeros(tuple(int(n) for n in local.max(0) + 2), dtype=bool)
    box[local[:, 0], local[:, 1]] = True
    eight = np.ones((3, 3), dtype=bool)
    labels, n = ndimage.label(
        ndimage.binary_dilation(box, eight, iterations=math.ceil(PERFORATION_GAP_VOXELS / 2)), structure=eight
    )
    sizes = np.bincount(labels[box], minlength=n + 1)[1:]  # each opening's own columns, not the dilation's
    min_columns = max(1, math.ceil(MIN_PERFORATION_AREA_M2 / voxel_size_m**2 - 1e-9))
    return int((sizes >= min_columns).sum())


@functools.lru_cache(maxsize=None)
def _is_cornea(device: torch.device) -> torch.Tensor:
    """(256,) bool on ``device``, indexed by tissue label: the corneal layers. Made once: read, never written."""
    table = torch.zeros(256, dtype=torch.bool, device=device)
    table[[int(t) for t in CORNEA_LAYERS]] = True
    return table


def surface_voxels(
    model: TissueModel, env: torch.Tensor, ids: torch.Tensor
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Of removed voxels ``(env, ids)``: the corneal ones at the external and at the internal surface.

    Returns ``{"external": (env, ijk), "internal": (env, ijk)}`` (int64; ijk (N, 3) voxel indices). Whether a voxel lies at a surface is fixed by the grid (no tissue stored above, or
    below, it), so an env can collect its openings' voxels step by step from the voxels each step removes.
    """
    grid = model.grid
    # The openings are the removed corneal voxels at the top (external) and the bottom (internal) of their
    # column's tissue: the corneal surfaces at any voxel size, even where a thin layer is not resolved. Such a
    # voxel is its run's top (bottom) voxel, in a run with no stored voxel above (below) it (VoxelGrid.run_open).
    run, offset, key = grid.locate(ids)
    cornea = _is_cornea(model.device)[grid.run_label[run].to(torch.int64)]  # (a uint8 index would mask)
    is_open = grid.run_open[run]
    top = (offset == grid.run_length[run].to(torch.int64) - 1) & ((is_open & OPEN_ABOVE) > 0)
    bottom = (offset == 0) & ((is_open & OPEN_BELOW) > 0)
    return {
        name: (env[sel], grid.key_indices(key[sel]))
        for name, sel in (("external", cornea & top), ("internal", cornea & bottom))
    }


def measure_opening(grid, name: str, env: torch.Tensor, ijk: torch.Tensor, num_rows: int) -> dict[str, torch.Tensor]:
    """One opening's measures of ``num_rows`` environments from its surface voxels (``env``: rows 0..num_rows-1).

    ``name`` is ``"external"`` or ``"internal"``; the centre is float64 here (the tunnel is measured from it),
    float32 in :func:`measure_openings`; the internal opening's perforations come with it.
    """
    h = grid.voxel_size_m
    centre, width = _opening(grid.index_centers(ijk), env, num_rows, h)
    out = {f"{name}_center_m": centre, f"{name}_width_m": width.to(torch.float32)}
    if name == "internal":
        perforations = np.zeros(num_rows, dtype=np.int64)
        if len(env):
            order = torch.argsort(env, stable=True)
            env_np, ijk_np = env[order].cpu().numpy(), ijk[order].cpu().numpy()
            bounds = np.searchsorted(env_np, np.arange(num_rows + 1))
            for b in np.nonzero(np.diff(bounds))[0]:
                # The posterior surface is a height field over the columns: count components of its columns.
                perforations[b] = count_openings(ijk_np[bounds[b] : bounds[b + 1], :2], h)
        out["internal_perforations"] = torch.from_numpy(perforations).to(env.device)
    return out


def tunnel_length(external_center_m: torch.Tensor, internal_center_m: torch.Tensor) -> torch.Tensor:
    """(B,) float32 distance between the openings' centres (B, 3) float64: the tunnel's length."""
    return torch.linalg.vector_norm(external_center_m - internal_center_m, dim=-1).to(torch.float32)


def measure_openings(
    grid, surface: dict[str, tuple[torch.Tensor, torch.Tensor]], num_rows: int
) -> dict[str, torch.Tensor]:
    """The wound's measures (module docstring) of ``num_rows`` environments from their surface voxels.

    ``surface`` is :func:`surface_voxels`' output with ``env`` holding row indices 0..num_rows-1 (any order).
    """
    out = {}
    for name in OPENINGS:
        out.update(measure_opening(grid, name, *surface[name], num_rows))
    out["tunnel_length_m"] = tunnel_length(out["external_center_m"], out["internal_center_m"])
    for name in OPENINGS:
        out[f"{name}_center_m"] = out[f"{name}_center_m"].to(torch.float32)
    return out


def wound_geometry(model: TissueModel, envs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The external and internal openings and the tunnel of every environment (see the module docstring).

    With ``envs`` (distinct env indices in ascending order) only those environments are measured: every output
    then has one row per entry of ``envs``.
    """
    if envs is None:
        B = model.num_envs
        env, ids = model.removed_pairs()
    else:
        envs = torch.as_tensor(envs, dtype=torch.int64, device=model.device)
        B = len(envs)
        env, ids = model.removed_pairs(envs)
        env = torch.searchsorted(envs, env)  # rows of the output
    return measure_openings(model.grid, surface_voxels(model, env, ids), B)
