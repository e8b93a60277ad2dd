"""Soft voxel tissue: the grid of cuttable tissue and the model the keratome cuts, presses and tears."""
from mani_skill_cataract.tissue.grid import VoxelGrid, check_voxel_size
from mani_skill_cataract.tissue.model import TEAR_THRESHOLD_M3, TissueModel, blade_samples

__all__ = ["VoxelGrid", "check_voxel_size", "TissueModel", "TEAR_THRESHOLD_M3", "blade_samples"]
