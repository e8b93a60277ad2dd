"""The reference paper's result tables: AdSSR per sector and per half (its Table II) and SCR, per agent, as mean
± standard error over training seeds, written as Markdown, CSV and JSON beside the paper's own numbers.

Results are nested dicts, ``results[agent][surgeon][seed] = records``: ``agent`` any name (the paper's four reward
mixes, :data:`AGENT_MIXES`, come first in the tables when present, others after them in their order), ``surgeon``
the sector of the surgeon whose demonstrations the agent was adapted to (a name or index that
:func:`~mani_skill_cataract.incision.sectors.check_sector` accepts), ``seed`` any key, ``records`` the evaluation
episodes' records (:mod:`mani_skill_cataract.evaluate.metrics`). Missing agents, surgeons or seeds (an empty
record list too) leave empty cells.

A sector row's cell is the AdSSR per sector of the agent adapted to that sector's surgeon, per seed, then mean ± SE
over the seeds. A half row ("Any") takes the agents adapted to each of the half's three sector surgeons: per seed
the mean of their AdSSR per half, then mean ± SE over seeds. The SCR of a seed pools the episodes of all of the
agent's surgeons. Where several surgeons are combined, only the seeds that every one of them has count, so each
seed's value covers the same surgeons.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from collections.abc import Hashable, Mapping
from pathlib import Path
from typing import NamedTuple

from mani_skill_cataract.demos.files import atomic_path
from mani_skill_cataract.evaluate.metrics import RecordError, adssr_half, adssr_sector, check_records, mean_se, scr
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, check_sector

# (lambda_gail, lambda_env) of the paper's agents: the reward r = lambda_gail r_gail + lambda_env r_env
AGENT_MIXES: dict[str, tuple[float, float]] = {
    "NonAdapt": (0.0, 1.0),
    "BalancedAdapt": (0.5, 0.5),
    "HighAdapt": (0.7, 0.3),
    "PurelyAdapt": (1.0, 0.0),
}
AGENTS: tuple[str, ...] = tuple(AGENT_MIXES)
_POSITIONS = ("Upper", "Middle", "Lower")
SECTOR_ROWS: dict[int, str] = {
    i: f"{name.split('_')[0].title()} {name[-1]} ({_POSITIONS[int(name[-1]) - 1]})"
    for i, name in enumerate(SECTOR_NAMES)
}
HALF_ROWS: dict[int, str] = {0: "Right Eye Sector (Any)", 1: "Left Eye Sector (Any)"}
# Table II's order: the left half, then the right, each its "Any" row then its sectors upper to lower
ADSSR_ROWS: tuple[str, ...] = tuple(
    row for half in (1, 0) for row in (HALF_ROWS[half], *(SECTOR_ROWS[s] for s in range(3 * half, 3 * half + 3)))
)
SCR_ROW = "Surgery Completion Rate (SCR)"

# Gomaa et al., Table II: (mean, SE) over seeds
PAPER_ADSSR: dict[str, dict[str, tuple[float, float]]] = {
    row: dict(zip(AGENTS, cells))
    for row, cells in {
        "Left Eye Sector (Any)": ((0.28, 0.002), (0.28, 0.002), (0.44, 0.007), (0.70, 0.012)),
        "Left 1 (Upper)": ((0.07, 0.019), (0.07, 0.019), (0.11, 0.062), (0.18, 0.099)),
        "Left 2 (Middle)": ((0.11, 0.014), (0.12, 0.014), (0.18, 0.040), (0.28, 0.070)),
        "Left 3 (Lower)": ((0.10, 0.015), (0.10, 0.015), (0.15, 0.050), (0.24, 0.080)),
        "Right Eye Sector (Any)": ((0.72, 0.001), (0.72, 0.001), (0.80, 0.010), (0.84, 0.011)),
        "Right 1 (Upper)": ((0.19, 0.042), (0.19, 0.042), (0.21, 0.170), (0.22, 0.200)),
        "Right 2 (Middle)": ((0.30, 0.038), (0.30, 0.034), (0.33, 0.160), (0.35, 0.180)),
        "Right 3 (Lower)": ((0.23, 0.040), (0.24, 0.034), (0.26, 0.170), (0.27, 0.190)),
    }.items()
}
# The paper's text gives the SCR of its two extreme agents only (a mean, no SE)
PAPER_SCR: dict[str, float | None] = {"NonAdapt": 0.994, "BalancedAdapt": None, "HighAdapt": None, "PurelyAdapt": 0.835}
# Both, by row name, as write_tables takes them
PAPER: dict[str, Mapping] = {**PAPER_ADSSR, SCR_ROW: PAPER_SCR}
FILES: tuple[str, ...] = tuple(f"{table}.{ext}" for table in ("adssr", "scr") for ext in ("md", "csv", "json"))


class Cell(NamedTuple):
    """One table cell: the mean and standard error over ``n_seeds`` seeds."""

    mean: float
    se: float
    n_seeds: int


Rows = list[tuple[str, dict[str, Cell | None]]]  # (row name, {agent: cell, None where there is no data})
Checked = dict[str, dict[int, dict[Hashable, list]]]  # agent -> surgeon sector index -> seed -> records


def check_results(results: Mapping) -> Checked:
    """``results`` with the surgeons as sector indices and empty record lists left out, every record checked;
    raises ``ValueError`` naming the agent, surgeon and seed where the nesting or a record is wrong."""
    if not isinstance(results, Mapping):
        raise ValueError(
            f"results is a {type(results).__name__}: expected a dict, results[agent][surgeon sector][seed] = records"
        )
    out: Checked = {}
    for agent, by_surgeon in results.items():
        if not isinstance(by_surgeon, Mapping):
            raise ValueError(
                f"results[{agent!r}] is a {type(by_surgeon).__name__}: expected a dict of surgeon sector -> seeds"
            )
        out[agent] = {}
        for surgeon, by_seed in by_surgeon.items():
            try:
                sector = check_sector(surgeon)
            except ValueError as e:
                raise ValueError(f"results[{agent!r}]: surgeon {e}") from None
            if sector in out[agent]:
                raise ValueError(f"results[{agent!r}] names surgeon {SECTOR_NAMES[sector]} twice (as {surgeon!r})")
            if not isinstance(by_seed, Mapping):
                raise ValueError(
                    f"results[{agent!r}][{surgeon!r}] is a {type(by_seed).__name__}: expected a dict of seed -> records"
                )
            seeds = {}
            for seed, records in by_seed.items():
                records = list(records)
                if not records:
                    continue
                try:
                    seeds[seed] = check_records(records)
                except RecordError as e:
                    raise RecordError(f"results[{agent!r}][{surgeon!r}][{seed!r}]: {e}") from None
            if seeds:
                out[agent][sector] = seeds
    return out


def agent_order(results: Mapping) -> list[str]:
    """The agents of ``results``: the paper's (:data:`AGENTS`) first in its order, then the others in theirs."""
    return [a for a in AGENTS if a in results] + [a for a in results if a not in AGENTS]


def _cell(values: list[float]) -> Cell | None:
    return Cell(*mean_se(values), len(values)) if values else None


def _common_seeds(by_sector: dict[int, dict[Hashable, list]], sectors: list[int]) -> list[Hashable]:
    first = by_sector[sectors[0]]
    return [seed for seed in first if all(seed in by_sector[s] for s in sectors[1:])]


def _half_cell(by_sector: dict[int, dict[Hashable, list]], half: int) -> Cell | None:
    sectors = [s for s in range(3 * half, 3 * half + 3) if s in by_sector]
    if not sectors:
        return None
    seeds = _common_seeds(by_sector, sectors)
    return _cell([sum(adssr_half(by_sector[s][seed], half) for s in sectors) / len(sectors) for seed in seeds])


def adssr_table(results: Mapping) -> Rows:
    """Table II: a row per :data:`ADSSR_ROWS`, a column per agent (:func:`agent_order`), each cell mean ± SE over
    seeds of the AdSSR of the agent(s) adapted to the row's surgeon(s), or None where there is no data."""
    checked = check_results(results)
    agents = agent_order(checked)
    rows: Rows = []
    for half in (1, 0):
        rows.append((HALF_ROWS[half], {a: _half_cell(checked[a], half) for a in agents}))
        for s in range(3 * half, 3 * half + 3):
            cells = {a: _cell([adssr_sector(r, s) for r in checked[a].get(s, {}).values()]) for a in agents}
            rows.append((SECTOR_ROWS[s], cells))
    return rows


def scr_table(results: Mapping) -> Rows:
    """One row (:data:`SCR_ROW`), a column per agent: mean ± SE over seeds of the SCR of each seed's episodes,
    pooled over the agent's surgeons."""
    checked = check_results(results)
    cells = {}
    for agent in agent_order(checked):
        by_sector = checked[agent]
        sectors = list(by_sector)
        seeds = _common_seeds(by_sector, sectors) if sectors else []
        cells[agent] = _cell([scr([r for s in sectors for r in by_sector[s][seed]]) for seed in seeds])
    return [(SCR_ROW, cells)]


def _paper_value(value) -> tuple[float, float | None] | None:
    """A paper cell as (mean, SE or None): given as (mean, se), a bare mean, or None."""
    if value is None:
        return None
    if isinstance(value, (tuple, list)):
        mean, se = value
        return float(mean), None if se is None else float(se)
    return float(value), None


def _text(value: tuple[float, float | None] | None, digits: int) -> str:
    if value is None:
        return ""
    mean, se = value
    return f"{mean:.{digits}f}" if se is None else f"{mean:.{digits}f} ± {se:.3f}"


def markdown(title: str, row_header: str, rows: Rows, paper: Mapping | None = None, digits: int = 2) -> str:
    """A table as Markdown: cells ``mean ± SE`` (the mean to ``digits`` decimals, the SE to 3, as the paper gives
    them); with ``paper`` (row -> agent -> value) each agent's column is followed by the paper's."""
    agents = list(rows[0][1]) if rows else []
    columns = [c for a in agents for c in ((a, f"{a} (paper)") if paper is not None else (a,))]
    n_seeds = sorted({c.n_seeds for _, cells in rows for c in cells.values() if c is not None})
    lines = [
        f"# {title}",
        "",
        f"Mean ± standard error over seeds (seeds per cell: {', '.join(map(str, n_seeds)) or 'none'}); "
        "an empty cell has no episodes." + (" Paper: Gomaa et al., Table II and text." if paper is not None else ""),
        "",
        "| " + " | ".join([row_header, *columns]) + " |",
        "| " + " | ".join(["---"] + ["---:"] * len(columns)) + " |",
    ]
    for name, cells in rows:
        texts = []
        for a in agents:
            cell = cells[a]
            texts.append(_text(None if cell is None else (cell.mean, cell.se), digits))
            if paper is not None:
                texts.append(_text(_paper_value((paper.get(name) or {}).get(a)), digits))
        lines.append("| " + " | ".join([name, *texts]) + " |")
    return "\n".join(lines) + "\n"


def csv_text(row_header: str, rows: Rows, paper: Mapping | None = None) -> str:
    """A table in long form: one line per row and agent (``mean``, ``se``, ``n_seeds``; empty without data), with
    ``paper_mean`` and ``paper_se`` columns when ``paper`` is given."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [row_header, "agent", "mean", "se", "n_seeds"] + (["paper_mean", "paper_se"] if paper is not None else [])
    )
    for name, cells in rows:
        for agent, cell in cells.items():
            line = [name, agent, *(("", "", "") if cell is None else (repr(cell.mean), repr(cell.se), cell.n_seeds))]
            if paper is not None:
                value = _paper_value((paper.get(name) or {}).get(agent))
                line += ["", ""] if value is None else [value[0], "" if value[1] is None else value[1]]
            writer.writerow(line)
    return buf.getvalue()


def json_data(metric: str, rows: Rows, paper: Mapping | None = None) -> dict:
    """A table as JSON-ready numbers: ``rows[row][agent]`` = {mean, se, n_seeds} or None; ``paper[row][agent]`` =
    {mean, se} or None when ``paper`` is given."""
    data = {
        "metric": metric,
        "agents": list(rows[0][1]) if rows else [],
        "rows": {
            name: {a: None if c is None else dict(mean=c.mean, se=c.se, n_seeds=c.n_seeds) for a, c in cells.items()}
            for name, cells in rows
        },
    }
    if paper is not None:
        data["paper"] = {
            name: {
                a: None if (v := _paper_value((paper.get(name) or {}).get(a))) is None else dict(mean=v[0], se=v[1])
                for a in cells
            }
            for name, cells in rows
        }
    return data


def write_tables(results: Mapping, out_dir: str | Path, paper: Mapping | None = None) -> dict[str, Path]:
    """Write :data:`FILES` (``adssr`` and ``scr`` as ``.md``, ``.csv`` and ``.json``) into ``out_dir``, each
    atomically (a file is whole or as it was); returns them by file name. ``paper``: the paper's values by row name
    (as :data:`PAPER`, the rows of either table), shown beside the results."""
    if paper is not None:
        unknown = [row for row in paper if row not in (*ADSSR_ROWS, SCR_ROW)]
        if unknown:
            raise ValueError(f"paper row {unknown[0]!r} is not a table row; use one of: {', '.join(PAPER)}")
    # (metric, title, row header, rows, the mean's decimals: the paper gives SCR to 3, AdSSR to 2)
    tables = {
        "adssr": ("AdSSR", "AdSSR (adaptive surgery success rate)", "Sector", adssr_table(results), 2),
        "scr": ("SCR", "SCR (surgery completion rate)", "Metric", scr_table(results), 3),
    }
    texts = {}
    for name, (metric, title, header, rows, digits) in tables.items():
        texts[f"{name}.md"] = markdown(title, header, rows, paper, digits)
        texts[f"{name}.csv"] = csv_text(header, rows, paper)
        texts[f"{name}.json"] = json.dumps(json_data(metric, rows, paper), indent=2, allow_nan=False) + "\n"
    files = {name: Path(out_dir) / name for name in FILES}
    # Every file is complete before the first replaces its old self.
    with contextlib.ExitStack() as stack:
        for name, path in files.items():
            stack.enter_context(atomic_path(path)).write_text(texts[name])
    return files
