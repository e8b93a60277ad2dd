"""The reference paper's evaluation metrics, computed from episode records (one incision summary per episode).

A record is the dict each episode of a demonstration set carries as ``incision``
(:func:`~mani_skill_cataract.demos.record.episode_summary`): ``sector`` (-1: no wound), the wound's measures,
``flags`` (technique flags raised), ``success``, ``fail``, ``steps``. An episode *succeeds* when it completes the
incision without damage and with proper technique: ``success and not fail and not flags``. Then

- SCR, the surgery completion rate, is the share of episodes that succeed;
- AdSSR, the adaptive surgery success rate for the surgeon an agent was adapted to, is the share of episodes that
  succeed with the wound in that surgeon's sector (per sector) or in the surgeon's half (per half).

Every function checks its records first and names the record and the key that is wrong, so a malformed results
file stops the evaluation with a message instead of a wrong number.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from mani_skill_cataract.demos.files import read_meta
from mani_skill_cataract.demos.record import summaries
from mani_skill_cataract.incision.sectors import HALF_NAMES, NO_SECTOR, SECTOR_NAMES, check_sector
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS

REQUIRED_KEYS: tuple[str, ...] = ("sector", "flags", "success", "fail")  # what SCR and AdSSR read
MEASURES: tuple[str, ...] = (
    "tunnel_length_mm",
    "external_width_mm",
    "internal_width_mm",
    "entry_inside_limbus_mm",
    "blade_angle_deg",
)
OUTCOMES: tuple[str, ...] = ("success", "fail", "timeout")


class RecordError(ValueError):
    """Episode records that cannot be evaluated: the message names the record (by index) and what is wrong."""


def check_records(records: Iterable[Mapping], keys: Sequence[str] = REQUIRED_KEYS) -> list[Mapping]:
    """``records`` as a list, each checked to be a dict holding ``keys`` with a sector index -1..5 and a list of
    flag names; raises :class:`RecordError` naming the first wrong record, ``ValueError`` on an empty list."""
    records = list(records)
    if not records:
        raise ValueError(
            "no episode records: expected a non-empty list of incision summaries (dicts with "
            f"{', '.join(repr(k) for k in REQUIRED_KEYS)})"
        )
    for i, r in enumerate(records):
        if not isinstance(r, Mapping):
            raise RecordError(f"record {i} is a {type(r).__name__}, not a dict (an episode's incision summary)")
        missing = [k for k in keys if k not in r]
        if missing:
            raise RecordError(f"record {i} has no key {missing[0]!r} (it has: {', '.join(map(repr, r))})")
        if "sector" in keys and not _is_sector(r["sector"]):
            raise RecordError(f"record {i} has sector {r['sector']!r}: expected an index 0-5, or -1 for no wound")
        if "flags" in keys and (isinstance(r["flags"], str) or not all(isinstance(f, str) for f in r["flags"])):
            raise RecordError(f"record {i} has flags {r['flags']!r}: expected a list of flag names")
    return records


def _is_sector(value) -> bool:
    if isinstance(value, bool):
        return False
    try:
        return NO_SECTOR <= operator.index(value) < len(SECTOR_NAMES)  # ints and NumPy integers, not floats
    except TypeError:
        return False


def check_half(half: int | str) -> int:
    """The index (0 right, 1 left) of a half given by index or by name (``"right"``, ``"Left"``)."""
    if isinstance(half, str):
        if half.strip().lower() in HALF_NAMES:
            return HALF_NAMES.index(half.strip().lower())
    elif not isinstance(half, bool):
        try:
            index = operator.index(half)
        except TypeError:
            index = NO_SECTOR
        if 0 <= index < len(HALF_NAMES):
            return index
    raise ValueError(f"half {half!r} is not accepted; use 0 or 'right', 1 or 'left'")


def half_of(sector: int) -> int:
    """The half (0 right, 1 left) of a sector index; no wound (-1) stays -1. The rule of
    :func:`~mani_skill_cataract.incision.sectors.half_of_sector`, for plain ints."""
    return sector if sector < 0 else sector // 3


def succeeded(record: Mapping) -> bool:
    """Whether an episode completed the incision without damage and with proper technique (SCR's condition)."""
    return bool(record["success"]) and not bool(record["fail"]) and not record["flags"]


def outcome(record: Mapping) -> str:
    """``"fail"`` (damage: the episode ended as a failure), ``"success"`` (the task's success, flags or not) or
    ``"timeout"`` (neither: the episode ran out of steps)."""
    if record["fail"]:
        return "fail"
    return "success" if record["success"] else "timeout"


def scr(records: Iterable[Mapping]) -> float:
    """Surgery completion rate: the share of episodes that succeed (:func:`succeeded`)."""
    records = check_records(records)
    return float(np.mean([succeeded(r) for r in records]))


def adssr_sector(records: Iterable[Mapping], sector: int | str) -> float:
    """AdSSR per sector: the share of episodes that succeed with the wound in ``sector`` (index 0-5 or name)."""
    sector = check_sector(sector)
    records = check_records(records)
    return float(np.mean([succeeded(r) and r["sector"] == sector for r in records]))


def adssr_half(records: Iterable[Mapping], half: int | str) -> float:
    """AdSSR per half: the share of episodes that succeed with the wound in ``half`` (0 / ``"right"``,
    1 / ``"left"``). The half is taken from each record's sector, so a record needs no ``half`` key."""
    half = check_half(half)
    records = check_records(records)
    return float(np.mean([succeeded(r) and half_of(int(r["sector"])) == half for r in records]))


def reasons(records: Iterable[Mapping]) -> dict[str, int]:
    """How the episodes ended: counts of ``success``, ``fail`` and ``timeout`` (:func:`outcome`; a success that
    also failed counts as a failure), then of each technique flag (the task's flags in their order, each listed,
    then any other flag names found)."""
    records = check_records(records)
    counts = {k: 0 for k in OUTCOMES} | {f: 0 for f in TECHNIQUE_FLAGS}
    for r in records:
        counts[outcome(r)] += 1
        for f in r["flags"]:
            counts[f] = counts.get(f, 0) + 1
    return counts


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    """(mean, standard error) of ``values``: SE = sample standard deviation (ddof=1) / sqrt(n), 0.0 for a single
    value; (NaN, NaN) for none."""
    x = np.asarray(list(values), dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), 0.0
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))


def quality(records: Iterable[Mapping]) -> dict[str, dict[str, float]]:
    """Per wound measure (:data:`MEASURES`), over the episodes that made a wound (sector >= 0) and have a value for
    it (``blade_angle_deg`` is None when the wound never opened): ``n``, ``mean``, ``sd`` (ddof=1; 0.0 for one
    value), ``p10``, ``p50``, ``p90``; NaN statistics where ``n`` is 0."""
    records = check_records(records, ("sector",))
    wounded = [(i, r) for i, r in enumerate(records) if r["sector"] >= 0]
    out = {}
    for key in MEASURES:
        values = []
        for i, r in wounded:
            if key not in r:
                raise RecordError(f"record {i} has a wound but no key {key!r}")
            if r[key] is not None and math.isfinite(r[key]):
                values.append(float(r[key]))
        x = np.asarray(values)
        stats = dict(n=len(values), mean=math.nan, sd=math.nan, p10=math.nan, p50=math.nan, p90=math.nan)
        if values:
            p10, p50, p90 = np.percentile(x, [10, 50, 90])
            sd = float(x.std(ddof=1)) if x.size > 1 else 0.0
            stats.update(mean=float(x.mean()), sd=sd, p10=float(p10), p50=float(p50), p90=float(p90))
        out[key] = stats
    return out


def demo_records(path: str | Path) -> list[dict]:
    """The episode records (incision summaries) of a demonstration set, from its checked ``.json``."""
    return summaries(read_meta(path))
