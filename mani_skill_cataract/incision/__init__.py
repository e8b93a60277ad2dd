"""The incision's bookkeeping: its wound (openings, tunnel), the technique rules, the corneal sectors, and the
tracker that follows them step by step."""

from mani_skill_cataract.incision.sectors import SECTOR_NAMES, SectorLayout, check_sector, check_sectors
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS, TechniqueRules
from mani_skill_cataract.incision.tracker import IncisionTracker, ToolReading

__all__ = [
    "IncisionTracker",
    "ToolReading",
    "TechniqueRules",
    "TECHNIQUE_FLAGS",
    "SectorLayout",
    "SECTOR_NAMES",
    "check_sector",
    "check_sectors",
]
