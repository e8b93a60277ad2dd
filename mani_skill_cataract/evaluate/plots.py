"""Figures of an evaluation: AdSSR per sector and agent as grouped bars, where each agent's wounds land beside the
surgeon's demonstrations, and learning curves.

Figures are drawn on matplotlib's Agg canvas without pyplot (no global figure state, no display needed); each
function returns its :class:`~matplotlib.figure.Figure`, and :func:`save` writes one atomically.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from mani_skill_cataract.demos.files import atomic_path
from mani_skill_cataract.demos.show import sector_frame
from mani_skill_cataract.evaluate.metrics import RecordError, check_records, outcome
from mani_skill_cataract.evaluate.tables import SECTOR_ROWS, adssr_table
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, SectorLayout

# The default eye's limbus radius (EyeParams().cornea_diameter_mm / 2; the anatomy is a layer this one does not
# import): a wound is drawn this far from the optical axis less its entry's distance inside the limbus.
LIMBUS_RADIUS_MM = 5.85
OUTCOME_COLOURS = {"success": "tab:green", "fail": "tab:red", "timeout": "0.55"}


def _figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def adssr_bars(results: Mapping) -> Figure:
    """Grouped bars: per sector (x, :data:`SECTOR_NAMES` order) one bar per agent, its height the AdSSR per sector
    of the agent adapted to that sector's surgeon (mean over seeds, error bar: SE); no bar where there is no data."""
    rows = dict(adssr_table(results))
    agents = list(rows[SECTOR_ROWS[0]])
    if not agents:
        raise ValueError("no agent to plot: results is empty")
    fig = _figure((max(6.4, 1.6 + 0.35 * len(SECTOR_NAMES) * len(agents)), 4.2))
    ax = fig.add_subplot()
    colours = matplotlib.colormaps["tab10"]
    width = 0.8 / len(agents)
    for j, agent in enumerate(agents):
        offset = (j - (len(agents) - 1) / 2) * width
        cells = [(s, rows[SECTOR_ROWS[s]][agent]) for s in range(len(SECTOR_NAMES))]
        cells = [(s, c) for s, c in cells if c is not None]
        if cells:
            x = [s + offset for s, _ in cells]
            heights, errors = [c.mean for _, c in cells], [c.se for _, c in cells]
            ax.bar(x, heights, width, yerr=errors, capsize=3, color=colours(j % 10), ecolor="0.2")
    ax.set_xticks(range(len(SECTOR_NAMES)), SECTOR_NAMES)
    ax.set_xlabel("surgeon's sector (the agent adapted to that surgeon)")
    ax.set_ylabel("AdSSR per sector")
    ax.set_ylim(0, 1)
    ax.grid(axis="y", alpha=0.3)
    # Every agent in the legend, one without data too
    ax.legend(handles=[Patch(color=colours(j % 10), label=a) for j, a in enumerate(agents)], fontsize=9, frameon=False)
    ax.set_title("AdSSR per sector: mean ± SE over seeds", fontsize=10)
    fig.tight_layout()
    return fig


def _wounds(
    name: str, records: Iterable[Mapping], limbus_mm: float
) -> tuple[list[tuple[float, float, str, bool]], int]:
    """(theta rad, r mm, outcome, flagged) of each episode's wound, and the episode count."""
    try:
        records = check_records(records)
    except ValueError as e:
        raise type(e)(f"{name}: {e}") from None
    points = []
    for i, r in enumerate(records):
        if r["sector"] < 0:
            continue
        missing = [k for k in ("wound_phi_deg", "entry_inside_limbus_mm") if k not in r]
        if missing:
            raise RecordError(f"{name}: record {i} has a wound but no key {missing[0]!r}")
        theta, radius = math.radians(r["wound_phi_deg"]), limbus_mm - r["entry_inside_limbus_mm"]
        points.append((theta, radius, outcome(r), bool(r["flags"])))
    return points, len(records)


def wound_polar(
    records_by_agent: Mapping[str, Iterable[Mapping]],
    demo_records: Iterable[Mapping] | None = None,
    layout: SectorLayout | str = "symmetric",
    limbus_mm: float = LIMBUS_RADIUS_MM,
) -> Figure:
    """One polar panel per agent (and one of the surgeon's demonstrations, with ``demo_records``): each episode's
    external wound at its clock angle (``wound_phi_deg``, 0 deg = +x, the viewer's right) and at ``limbus_mm`` less
    ``entry_inside_limbus_mm`` from the optical axis, coloured by outcome (success / fail / timeout), a cross where
    technique flags were raised; the limbus dashed and the sectors of ``layout`` drawn. Episodes without a wound
    are counted in the panel's title."""
    panels = list(records_by_agent.items()) + ([("demonstrations", demo_records)] if demo_records is not None else [])
    if not panels:
        raise ValueError("no records to plot: records_by_agent is empty and no demo_records are given")
    layout = SectorLayout.named(layout) if isinstance(layout, str) else layout
    wounds = {name: _wounds(name, records, limbus_mm) for name, records in panels}
    radii = [r for points, _ in wounds.values() for _, r, _, _ in points]
    r_min, r_max = max(0.0, min([limbus_mm - 3.0, *(r - 0.5 for r in radii)])), limbus_mm + 1.0
    fig = _figure((4.0 * len(panels), 4.8))
    for k, (name, (points, n)) in enumerate(wounds.items()):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="polar")
        for kind, colour in OUTCOME_COLOURS.items():
            for flagged, marker in ((False, "o"), (True, "x")):
                sel = [(t, r) for t, r, o, f in points if o == kind and f == flagged]
                if sel:
                    t, r = zip(*sel)
                    ax.scatter(t, r, s=22, marker=marker, color=colour, alpha=0.8, linewidths=1.2, zorder=3)
        sector_frame(ax, layout, limbus_mm, r_min, r_max, fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.set_title(f"{name}\n{len(points)} wounds of {n} episodes", fontsize=9)
    handles = [Line2D([], [], ls="", marker="o", color=c, label=k) for k, c in OUTCOME_COLOURS.items()]
    handles.append(Line2D([], [], ls="", marker="x", color="k", label="technique flags"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(f"radius: mm from the optical axis (dashed: limbus, {limbus_mm:.2f} mm)", fontsize=8, y=0.995)
    fig.subplots_adjust(bottom=0.12, top=0.82, wspace=0.35)
    return fig


def learning_curves(
    curves: Mapping[str, Iterable[tuple[float, float]]], xlabel: str = "env steps", ylabel: str = "success rate"
) -> Figure:
    """One line per label of ``curves`` (label -> (env_step, value) pairs)."""
    if not curves:
        raise ValueError("no curves to plot: expected {label: [(env_step, value), ...]}")
    fig = _figure((6.4, 4.0))
    ax = fig.add_subplot()
    for label, points in curves.items():
        xy = np.asarray(list(points), dtype=np.float64)
        if xy.ndim != 2 or xy.shape[0] == 0 or xy.shape[1] != 2:
            raise ValueError(f"curve {label!r} is not accepted: expected a non-empty list of (env_step, value) pairs")
        ax.plot(xy[:, 0], xy[:, 1], label=str(label), lw=1.5)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, frameon=False)
    fig.tight_layout()
    return fig


def save(fig: Figure, path: str | Path, dpi: int = 100) -> Path:
    """Write ``fig`` to ``path`` atomically, in the format its suffix names (PNG without one)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi)
    return path
