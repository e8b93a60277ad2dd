"""Voxel grids are built once per eye and voxel size, and kept on disk (a build takes seconds to minutes)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from mani_skill_cataract.anatomy.geometry import build_geometry
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.paths import cache_dir, cache_key, cached_folder
from mani_skill_cataract.tissue.grid import VoxelGrid, check_voxel_size
from mani_skill_cataract.tissue.visual import TILES, tile_mesh

FORMAT = 1  # bump when the grid's construction changes, so stale caches are rebuilt


def grid_for_eye(
    params: EyeParams, voxel_size_m: float, device="cpu", root: Path | None = None, cache: bool = True
) -> VoxelGrid:
    """The eye's voxel grid, from the cache or built (and cached, written atomically, unless ``cache`` is False:
    randomised eyes, one per episode, would fill the disk)."""
    h = check_voxel_size(voxel_size_m)
    if not cache:
        return VoxelGrid.for_eye(params, h).to(device)
    key = cache_key(params=params.to_dict(), h=h, format=FORMAT)
    path = (root or cache_dir()) / "grids" / f"{key}.pt"
    if path.is_file():
        d = torch.load(path, map_location="cpu", weights_only=True)
        grid = VoxelGrid(d["h"], d["origin"], tuple(d["shape"]), d["key"], d["length"], d["label"], d["id0"])
        return grid.to(device)
    grid = VoxelGrid.for_eye(params, h)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{key}-", suffix=".tmp", dir=path.parent)
    os.close(fd)
    torch.save(
        dict(
            h=h,
            origin=grid.origin_m,
            shape=list(grid.shape),
            key=grid.run_key,
            length=grid.run_length,
            label=grid.run_label,
            id0=grid.run_id0,
        ),
        tmp,
    )
    os.replace(tmp, path)
    return grid.to(device)


def wound_tile_dir(params: EyeParams, grid: VoxelGrid, root: Path | None = None) -> Path:
    """Folder of the wound tiles' meshes (``tile_<i>_<j>.glb``) for an eye and its grid, made once."""
    key = cache_key(params=params.to_dict(), h=grid.voxel_size_m, shape=list(grid.shape), format=FORMAT)

    def fill(folder: Path) -> None:
        geo = build_geometry(params, dtype=torch.float64)
        for ti in range(TILES):
            for tj in range(TILES):
                (folder / f"tile_{ti}_{tj}.glb").write_bytes(tile_mesh(geo, grid, ti, tj).export(file_type="glb"))

    return cached_folder((root or cache_dir()) / "wound_tiles" / key, fill)
