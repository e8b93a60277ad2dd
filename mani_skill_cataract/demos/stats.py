"""Statistics of demonstration sets, from the incision summaries their ``.json`` carries (no replay needed)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from mani_skill_cataract.demos.files import read_meta, set_paths
from mani_skill_cataract.demos.record import summaries
from mani_skill_cataract.incision.sectors import SECTOR_NAMES

CONTROL_HZ = 20  # the task's control frequency: a step is 50 ms
COLUMNS = (
    "set",
    "surgeon",
    "stage",
    "episodes",
    "success",
    "sectors",
    "tunnel mm",
    "external width mm",
    "internal width mm",
    "entry mm",
    "duration s",
    "flags",
)


def set_statistics(path: str | Path) -> dict:
    """One set's row: its surgeon and stage, episode count, success rate, sector histogram (counts per
    sector name), means of tunnel length, widths, entry offset and duration, and the flags raised (counts)."""
    meta = read_meta(path)
    rows = summaries(meta)
    kwargs = meta["env_info"]["env_kwargs"]
    mean = lambda k: float(np.mean([r[k] for r in rows])) if rows else float("nan")  # noqa: E731
    sectors = Counter(SECTOR_NAMES[r["sector"]] if r["sector"] >= 0 else "none" for r in rows)
    flags = Counter(f for r in rows for f in r["flags"])
    return {
        "set": set_paths(path)[0].stem,
        "surgeon": (meta.get("surgeon") or {}).get("name", "?"),
        "stage": kwargs.get("stage", "high_poly"),
        "episodes": len(meta["episodes"]),
        "success": float(np.mean([r["success"] for r in rows])) if rows else float("nan"),
        "sectors": dict(sorted(sectors.items(), key=lambda kv: (list(SECTOR_NAMES) + ["none"]).index(kv[0]))),
        "tunnel mm": mean("tunnel_length_mm"),
        "external width mm": mean("external_width_mm"),
        "internal width mm": mean("internal_width_mm"),
        "entry mm": mean("entry_inside_limbus_mm"),
        "duration s": mean("steps") / CONTROL_HZ,
        "flags": dict(flags),
        "clean": bool(meta.get("clean", True)),
    }


def _cell(key: str, value) -> str:
    if key == "sectors":
        return " ".join(f"{k}:{v}" for k, v in value.items())
    if key == "flags":
        return " ".join(f"{k}:{v}" for k, v in value.items()) or "-"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def markdown_table(paths: list[str | Path]) -> str:
    """The sets' statistics as a Markdown table, one row per set (clean sets first)."""
    stats = sorted((set_statistics(p) for p in paths), key=lambda s: (not s["clean"], s["set"]))
    lines = ["| " + " | ".join(COLUMNS) + " |", "| " + " | ".join("---" for _ in COLUMNS) + " |"]
    lines += ["| " + " | ".join(_cell(k, s[k]) for k in COLUMNS) + " |" for s in stats]
    return "\n".join(lines)


def find_sets(folder: str | Path) -> list[Path]:
    """The ``.h5`` sets in ``folder`` that have a ``.json`` beside them (replays' outputs included)."""
    return sorted(p for p in Path(folder).glob("*.h5") if p.with_suffix(".json").is_file())
