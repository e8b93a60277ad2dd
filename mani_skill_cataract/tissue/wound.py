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
    columns, as the surface is a height field) of its removed voxels. One for a clean entry; several mean a
    ragged internal opening. 0 until the surface is breached.
``tunnel_length_m`` (B,), metres
    Distance from the external opening's centre to the internal one's: the length of the tunnel through the
    stroma (about 2 mm for a good incision, under about 1.5 mm leaks). As the centres lie at the layers'
    mid-depths it includes half of each surface layer's thickness along the tunnel (for the real eye's 0.05 mm
    epithelium and 0.01-0.02 mm Descemet-endothelium, a few hundredths of a millimetre).

Widths and centres are NaN (and the tunnel length NaN until both openings exist) where an environment has no
such opening yet. All outputs are float32 (perforations int64) on the model's device. The removed-voxel counts
per tissue are the model's ``cut_count + torn_count``; they are not repeated here.

Everything is batched torch except the connected-components step, which runs on the CPU with
:func:`scipy.ndimage.label` over a dense box around each environment's removed posterior voxels (or, for a box
too large to hold densely, with :func:`scipy.sparse.csgraph.connected_components` over the voxels' neighbours).
"""
from __future__ import annotations

import numpy as np
import torch

from mani_skill_cataract.anatomy.tissue import CORNEA_LAYERS
from mani_skill_cataract.tissue.model import TissueModel

DENSE_BOX_LIMIT = 2**24  # voxels of the dense box for scipy.ndimage.label; larger boxes use the sparse graph
_NAN = float("nan")


def _opening(centres: torch.Tensor, env: torch.Tensor, num_envs: int, h: float):
    """Per-env centroid (B, 3) and long-axis extent + h (B,) of voxel centres (N, 3) float64; NaN where empty."""
    dev = centres.device
    count = torch.zeros(num_envs, dtype=torch.float64, device=dev).index_add_(0, env, torch.ones_like(centres[:, 0]))
    total = torch.zeros(num_envs, 3, dtype=torch.float64, device=dev).index_add_(0, env, centres)
    some = count > 0
    mean = total / count.clamp(min=1)[:, None]
    d = centres - mean[env]
    cov = torch.zeros(num_envs, 3, 3, dtype=torch.float64, device=dev).index_add_(0, env, d[:, :, None] * d[:, None, :])
    cov = cov / count.clamp(min=1)[:, None, None]
    cov = torch.where(some[:, None, None], cov, torch.eye(3, dtype=torch.float64, device=dev))
    _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues: [..., 0] ~ the opening's normal, [..., -1] its long axis
    along = (d * vecs[env, :, -1]).sum(-1)
    hi = torch.full((num_envs,), -torch.inf, dtype=torch.float64, device=dev).scatter_reduce_(0, env, along, "amax")
    lo = torch.full((num_envs,), torch.inf, dtype=torch.float64, device=dev).scatter_reduce_(0, env, along, "amin")
    width = torch.where(some, hi - lo + h, torch.full_like(hi, _NAN))
    mean = torch.where(some[:, None], mean, torch.full_like(mean, _NAN))
    return mean, width


def count_components(ijk: np.ndarray) -> int:
    """Connected components (26-connectivity) of voxels given by their (N, 3) integer indices."""
    if len(ijk) == 0:
        return 0
    lo = ijk.min(0)
    local = ijk - lo
    size = local.max(0) + 1
    if int(np.prod(size)) <= DENSE_BOX_LIMIT:
        from scipy import ndimage

        box = np.zeros(tuple(int(s) for s in size), dtype=bool)
        box[local[:, 0], local[:, 1], local[:, 2]] = True
        return int(ndimage.label(box, structure=np.ones((3, 3, 3), dtype=bool))[1])
    # Sparse: link each voxel to its 13 "forward" neighbours that are present, then count graph components.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    size = size.astype(np.int64) + 2  # a margin so neighbour keys never wrap across rows
    key = ((local[:, 0] + 1) * size[1] + (local[:, 1] + 1)) * size[2] + (local[:, 2] + 1)
    order = np.argsort(key)
    sorted_key = key[order]
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) > (0, 0, 0)], dtype=np.int64)
    rows, cols = [np.arange(len(key))], [np.arange(len(key))]
    for a, b, c in offsets:
        nb = key + (a * size[1] + b) * size[2] + c
        pos = np.clip(np.searchsorted(sorted_key, nb), 0, len(key) - 1)
        hit = sorted_key[pos] == nb
        rows.append(np.nonzero(hit)[0])
        cols.append(order[pos[hit]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(len(key), len(key)))
    return int(connected_components(graph, directed=False)[0])


def wound_geometry(model: TissueModel) -> dict[str, torch.Tensor]:
    """The external and internal openings and the tunnel of every environment (see the module docstring)."""
    grid = model.grid
    B, dev, h = model.num_envs, model.device, grid.voxel_size_m
    env, ids = model.removed_pairs()
    labels = grid.labels(ids) if ids.numel() else torch.zeros(0, dtype=torch.uint8, device=dev)
    out: dict[str, torch.Tensor] = {}
    openings = {}
    # The openings are the removed corneal voxels at the top (external) and the bottom (internal) of their
    # column's tissue: the corneal surfaces at any voxel size, even where a thin layer is not resolved.
    ijk_all = grid.indices(ids)
    centres_all = grid.index_centers(ijk_all)
    up = torch.tensor([0.0, 0.0, h], dtype=torch.float64, device=dev)
    cornea = torch.isin(labels, torch.tensor([int(t) for t in CORNEA_LAYERS], dtype=torch.uint8, device=dev))
    surface = {"external": grid.lookup(centres_all + up) < 0, "internal": grid.lookup(centres_all - up) < 0}
    for name in ("external", "internal"):
        sel = cornea & surface[name]
        centre, width = _opening(centres_all[sel], env[sel], B, h)
        out[f"{name}_center_m"] = centre.to(torch.float32)
        out[f"{name}_width_m"] = width.to(torch.float32)
        openings[name] = (centre, env[sel], ijk_all[sel])
    _, env_i, ijk_i = openings["internal"]
    perforations = torch.zeros(B, dtype=torch.int64)
    if env_i.numel():
        env_np, ijk_np = env_i.cpu().numpy(), ijk_i.cpu().numpy()
        bounds = np.searchsorted(env_np, np.arange(B + 1))  # pairs are sorted by env
        for b in np.nonzero(np.diff(bounds))[0]:
            # The posterior surface is a height field over the columns: count components of its columns.
            columns = ijk_np[bounds[b] : bounds[b + 1]].copy()
            columns[:, 2] = 0
            perforations[b] = count_components(np.unique(columns, axis=0))
    out["internal_perforations"] = perforations.to(dev)
    out["tunnel_length_m"] = (openings["external"][0] - openings["internal"][0]).norm(dim=-1).to(torch.float32)
    return out
