"""Scripted surgeons acting through the env's public action interface: the reference surgeon, and named surgeons
with styles of their own (:mod:`~mani_skill_cataract.surgeons.profiles`)."""

from mani_skill_cataract.surgeons.profiles import SURGEONS, SurgeonProfile, surgeon
from mani_skill_cataract.surgeons.reference import (
    BAD_INCISIONS,
    ReferenceSurgeon,
    SurgeonParams,
    incision_checks,
    plan_incision,
    run_episode,
)

__all__ = [
    "BAD_INCISIONS",
    "SURGEONS",
    "ReferenceSurgeon",
    "SurgeonParams",
    "SurgeonProfile",
    "incision_checks",
    "plan_incision",
    "run_episode",
    "surgeon",
]
