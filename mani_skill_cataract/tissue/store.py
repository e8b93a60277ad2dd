"""Voxel grids are built once per eye and voxel size, and kept on disk (a build takes seconds to minutes)."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import torch

from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.paths import cache_dir
from mani_skill_cataract.tissue.grid import VoxelGrid, check_voxel_size

FORMAT = 1  # bump when the grid's construction changes, so stale caches are rebuilt


def grid_for_eye(params: EyeParams, voxel_size_m: float, device="cpu", root: Path | None = None, cache: bool = True) -> VoxelGrid:
    """The eye's voxel grid, from the cache or built (and cached, written atomically, unless ``cache`` is False:
    randomised eyes, one per episode, would fill the disk)."""
    h = check_voxel_size(voxel_size_m)
    if not cache:
        return VoxelGrid.for_eye(params, h).to(device)
    key = hashlib.sha256(json.dumps(dict(params=params.to_dict(), h=h, format=FORMAT), sort_keys=True).encode()).hexdigest()[:16]
    path = (root or cache_dir()) / "grids" / f"{key}.pt"
    if path.is_file():
        d = torch.load(path, map_location="cpu", weights_only=True)
        grid = VoxelGrid(d["h"], d["origin"], tuple(d["shape"]), d["key"], d["length"], d["label"], d["id0"])
        return grid.to(device)
    grid = VoxelGrid.for_eye(params, h)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{key}-", suffix=".tmp", dir=path.parent)
    os.close(fd)
    torch.save(dict(h=h, origin=grid.origin_m, shape=list(grid.shape), key=grid.run_key, length=grid.run_length,
                    label=grid.run_label, id0=grid.run_id0), tmp)
    os.replace(tmp, path)
    return grid.to(device)


def wound_tile_dir(params: EyeParams, grid: VoxelGrid, root: Path | None = None) -> Path:
    """Folder of the wound tiles' meshes (``tile_<i>_<j>.glb``) for an eye and its grid, made once."""
    from mani_skill_cataract.anatomy.geometry import build_geometry
    from mani_skill_cataract.tissue.visual import TILES, tile_mesh

    key = hashlib.sha256(json.dumps(dict(params=params.to_dict(), h=grid.voxel_size_m, shape=list(grid.shape), format=FORMAT), sort_keys=True).encode()).hexdigest()[:16]
    out = (root or cache_dir()) / "wound_tiles" / key
    if (out / "done").is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{key}-", dir=out.parent))
    geo = build_geometry(params, dtype=torch.float64)
    for ti in range(TILES):
        for tj in range(TILES):
            (tmp / f"tile_{ti}_{tj}.glb").write_bytes(tile_mesh(geo, grid, ti, tj).export(file_type="glb"))
    (tmp / "done").write_text("")
    try:
        os.replace(tmp, out)
    except OSError:  # made by another process meanwhile
        shutil.rmtree(tmp, ignore_errors=True)
    return out
