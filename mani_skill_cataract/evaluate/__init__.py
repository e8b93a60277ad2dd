"""Evaluating agents as the reference paper does: from the incision summaries of evaluation episodes (one record
per episode, the schema demonstration sets carry), the surgery completion rate (SCR) and the adaptive surgery
success rate (AdSSR) per sector and per half for the surgeon an agent was adapted to (:mod:`.metrics`), the paper's
Table II and SCR as mean ± SE over seeds beside its own numbers, written as Markdown, CSV and JSON (:mod:`.tables`),
and the figures: AdSSR bars, wound positions, learning curves (:mod:`.plots`). No env and no torch are needed.
"""

from mani_skill_cataract.evaluate.metrics import (
    MEASURES,
    RecordError,
    adssr_half,
    adssr_sector,
    check_records,
    demo_records,
    mean_se,
    outcome,
    quality,
    reasons,
    scr,
    succeeded,
)
from mani_skill_cataract.evaluate.plots import adssr_bars, learning_curves, save, wound_polar
from mani_skill_cataract.evaluate.tables import (
    ADSSR_ROWS,
    AGENT_MIXES,
    AGENTS,
    PAPER,
    PAPER_ADSSR,
    PAPER_SCR,
    SCR_ROW,
    Cell,
    adssr_table,
    scr_table,
    write_tables,
)

__all__ = [
    "ADSSR_ROWS",
    "AGENTS",
    "AGENT_MIXES",
    "MEASURES",
    "PAPER",
    "PAPER_ADSSR",
    "PAPER_SCR",
    "SCR_ROW",
    "Cell",
    "RecordError",
    "adssr_bars",
    "adssr_half",
    "adssr_sector",
    "adssr_table",
    "check_records",
    "demo_records",
    "learning_curves",
    "mean_se",
    "outcome",
    "quality",
    "reasons",
    "save",
    "scr",
    "scr_table",
    "succeeded",
    "wound_polar",
    "write_tables",
]
