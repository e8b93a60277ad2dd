"""Soft voxel tissue: the grid of cuttable tissue and the model the keratome cuts, deforms and, past its elastic limit, tears."""

from mani_skill_cataract.tissue.grid import VoxelGrid, check_voxel_size
from mani_skill_cataract.tissue.model import ELASTIC_LIMIT_M, Cutter, TissueModel

__all__ = ["VoxelGrid", "check_voxel_size", "TissueModel", "ELASTIC_LIMIT_M", "Cutter"]
