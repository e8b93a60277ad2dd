"""Scripted surgeons acting through the env's public action interface."""

from mani_skill_cataract.surgeons.reference import (
    BAD_INCISIONS,
    ReferenceSurgeon,
    SurgeonParams,
    incision_checks,
    plan_incision,
    run_episode,
)

__all__ = ["BAD_INCISIONS", "ReferenceSurgeon", "SurgeonParams", "incision_checks", "plan_incision", "run_episode"]
