"""ManiSkill 3 task plugin for the incision phase of cataract surgery.

Importing the package registers the ``keratome`` agents, the ``CataractIncision-v1`` task and its scene alone
(``CataractScene-v1``) with ManiSkill.
"""

__version__ = "0.1.0"

from mani_skill_cataract.agents import keratome  # noqa: F401
from mani_skill_cataract.envs import cataract_incision, cataract_scene  # noqa: F401
