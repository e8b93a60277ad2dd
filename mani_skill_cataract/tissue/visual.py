"""How the wound shows in the cameras: textured tiles laid on the eye's surface over the voxel grid.

The grid's square (seen from above) is split into ``TILES x TILES`` tiles; each is a patch of the eye's outer
surface lifted a few micrometres, with its own RGBA texture that is transparent (alpha 0: the "minimal" shader
discards it) except where tissue below has been removed. There it takes the colour of what is exposed: the grey
white of cut stroma, the dark red of bleeding limbus, sclera or vessels, the brown of a damaged iris, the white
of a cut lens. A texture upload costs a fraction of a millisecond; on the CPU renderer a tile is drawn only once
it holds wound (so an untouched eye costs nothing to draw), on the GPU all tiles are always drawn.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from mani_skill_cataract.anatomy.geometry import EyeGeometry
from mani_skill_cataract.anatomy.labels import Tissue
from mani_skill_cataract.tissue.grid import VoxelGrid

TILES = 4
TEXELS_PER_TILE = 64
LIFT_M = 3e-6
WOUND_RGBA = np.zeros((256, 4), dtype=np.uint8)  # by tissue label; alpha 0 = not drawn
for _t, _c in {
    Tissue.CORNEA_EPITHELIUM: (235, 235, 225),
    Tissue.CORNEA_BOWMAN: (235, 235, 225),
    Tissue.CORNEA_STROMA: (225, 225, 215),
    Tissue.CORNEA_ENDOTHELIUM: (210, 210, 205),
    Tissue.LIMBUS: (150, 25, 25),
    Tissue.SCLERA: (140, 15, 15),
    Tissue.VEIN: (110, 5, 10),
    Tissue.ARTERY: (170, 10, 10),
    Tissue.IRIS: (70, 35, 15),
    Tissue.LENS_CAPSULE: (245, 245, 245),
    Tissue.LENS: (240, 240, 235),
    Tissue.OPTIC_NERVE: (230, 210, 180),
}.items():
    WOUND_RGBA[int(_t)] = (*_c, 255)
# When voxels of several tissues lie under one texel, the one drawn is the most telling: blood over the rest.
PRIORITY = np.zeros(256, dtype=np.uint8)
for _rank, _t in enumerate(
    [
        Tissue.LENS,
        Tissue.LENS_CAPSULE,
        Tissue.IRIS,
        Tissue.CORNEA_ENDOTHELIUM,
        Tissue.CORNEA_STROMA,
        Tissue.CORNEA_BOWMAN,
        Tissue.CORNEA_EPITHELIUM,
        Tissue.OPTIC_NERVE,
        Tissue.SCLERA,
        Tissue.LIMBUS,
        Tissue.VEIN,
        Tissue.ARTERY,
    ],
    start=1,
):
    PRIORITY[int(_t)] = _rank


def tile_bounds(grid: VoxelGrid) -> tuple[float, float]:
    """(low, size) of the square the tiles cover, in x and y (m)."""
    nx = grid.shape[0]
    lo = float(grid.origin_m[0])
    return lo, nx * grid.voxel_size_m / TILES


def tile_mesh(geo: EyeGeometry, grid: VoxelGrid, ti: int, tj: int, n: int = 16) -> trimesh.Trimesh:
    """The eye's outer surface over tile (ti, tj), lifted by LIFT_M, with planar texture coordinates."""
    lo, size = tile_bounds(grid)
    u = np.linspace(0.0, 1.0, n + 1)
    x = lo + (ti + u) * size
    y = lo + (tj + u) * size
    gx, gy = np.meshgrid(x, y, indexing="ij")
    r2 = gx**2 + gy**2
    f = lambda name: float(getattr(geo, name)[0])  # noqa: E731
    cornea = f("z_ca") + np.sqrt(np.clip(f("R_a") ** 2 - r2, 0, None))
    globe = np.sqrt(np.clip(f("R_g") ** 2 - r2, 0, None))
    gz = np.maximum(cornea, globe) + LIFT_M
    verts = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    uu, vv = np.meshgrid(u, u, indexing="ij")
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
    if mesh.face_normals[:, 2].mean() < 0:  # face the cameras above
        mesh.faces = mesh.faces[:, ::-1]
    return mesh


class WoundPainter:
    """Per-environment RGBA textures of all tiles, painted from removed voxels (numpy, on the CPU)."""

    def __init__(self, grid: VoxelGrid, num_envs: int):
        self.grid = grid
        self.lo, self.size = tile_bounds(grid)
        T = TEXELS_PER_TILE
        self.images = np.zeros((num_envs, TILES, TILES, T, T, 4), dtype=np.uint8)
        self.rank = np.zeros((num_envs, TILES, TILES, T, T), dtype=np.uint8)  # PRIORITY of each texel's voxel

    def painted_tiles(self, env: int) -> set[tuple[int, int]]:
        """Tiles of one env that hold any wound."""
        return set(map(tuple, np.argwhere(self.images[env, ..., 3].any(axis=(-1, -2))).tolist()))

    def clear(self, env: int) -> None:
        self.images[env] = 0
        self.rank[env] = 0

    def paint(self, env: int, ids: torch.Tensor) -> set[tuple[int, int]]:
        """Paint removed voxel ids of one env; returns the tiles that changed."""
        if ids.numel() == 0:
            return set()
        centres = self.grid.centers(ids).cpu().numpy()
        labels = self.grid.labels(ids).cpu().numpy().astype(np.int64)
        T = TEXELS_PER_TILE
        fx = (centres[:, 0] - self.lo) / self.size
        fy = (centres[:, 1] - self.lo) / self.size
        ti, tj = np.clip(fx.astype(np.int64), 0, TILES - 1), np.clip(fy.astype(np.int64), 0, TILES - 1)
        # Columns run along u (x); rows run against v (y): image row 0 is v = 1 in the exported meshes.
        col = np.clip(((fx - ti) * T).astype(np.int64), 0, T - 1)
        row = np.clip(T - 1 - ((fy - tj) * T).astype(np.int64), 0, T - 1)
        rank = PRIORITY[labels]
        order = np.argsort(rank, kind="stable")  # paint low priority first, high priority last wins
        ti, tj, row, col, labels, rank = ti[order], tj[order], row[order], col[order], labels[order], rank[order]
        better = rank >= self.rank[env, ti, tj, row, col]
        ti, tj, row, col, labels, rank = ti[better], tj[better], row[better], col[better], labels[better], rank[better]
        self.images[env, ti, tj, row, col] = WOUND_RGBA[labels]
        self.rank[env, ti, tj, row, col] = rank
        return set(zip(ti.tolist(), tj.tolist()))
