"""Parametric adult human eye: dimensions (published adult ranges, ``EyeParams.describe()``), geometry, tissue
labels and meshes."""

from mani_skill_cataract.anatomy.eye import Eye
from mani_skill_cataract.anatomy.geometry import EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.labels import CORNEA_LAYERS, Tissue, tissue_at
from mani_skill_cataract.anatomy.params import EyeParams

__all__ = ["Eye", "EyeGeometry", "EyeParams", "Tissue", "CORNEA_LAYERS", "build_geometry", "tissue_at"]
