"""The evaluation's metrics, tables and figures on hand-made episode records whose SCR and AdSSR are known, the
files written (and left whole when a write fails), and bad input. No env is made."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from mani_skill_cataract.anatomy import EyeParams
from mani_skill_cataract.evaluate import (
    ADSSR_ROWS,
    PAPER,
    PAPER_ADSSR,
    PAPER_SCR,
    RecordError,
    adssr_bars,
    adssr_half,
    adssr_sector,
    adssr_table,
    demo_records,
    learning_curves,
    mean_se,
    quality,
    reasons,
    save,
    scr,
    scr_table,
    wound_polar,
    write_tables,
)
from mani_skill_cataract.evaluate.plots import LIMBUS_RADIUS_MM
from mani_skill_cataract.evaluate.tables import FILES, SCR_ROW
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, SectorLayout
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS

DEMOS = Path(__file__).resolve().parents[1] / "demos"


def record(sector: int | str, success: bool = True, fail: bool = False, flags=(), **measures) -> dict:
    """One episode's incision summary (the demonstration sets' schema); sector -1: no wound."""
    sector = SECTOR_NAMES.index(sector) if isinstance(sector, str) else sector
    wound = sector >= 0
    out = dict(sector=sector, target_sector=sector, half=sector if sector < 0 else sector // 3)
    out.update(
        wound_phi_deg=math.degrees(SectorLayout().sector_center_rad(sector)) if wound else math.nan,
        entry_inside_limbus_mm=0.3 if wound else 0.0,
        external_width_mm=2.8 if wound else 0.0,
        internal_width_mm=2.8 if wound else 0.0,
        tunnel_length_mm=1.8 if wound else 0.0,
        chamber_depth_mm=0.4 if wound else 0.0,
        perforations=int(wound),
        blade_angle_deg=20.0 if wound else None,
    )
    out.update(measures, flags=list(flags), success=success, fail=fail, steps=100)
    return out


def episodes(n: int, **successes: int) -> list[dict]:
    """``n`` episodes: the given numbers of clean successes per sector name, the rest timeouts without a wound."""
    out = [record(s) for s, k in successes.items() for _ in range(k)]
    return out + [record(-1, success=False) for _ in range(n - len(out))]


def ten() -> list[dict]:
    """6 clean successes (4 in left_2, 2 in right_1), a success in left_2 with a technique flag, 2 failures (one
    deep in right_2, one without a wound) and a timeout."""
    return [
        *(record("left_2", tunnel_length_mm=1.6 + 0.1 * i) for i in range(4)),
        record("right_1", tunnel_length_mm=2.0),
        record("right_1", tunnel_length_mm=2.1, blade_angle_deg=None),
        record("left_2", flags=["blade_angle"], tunnel_length_mm=2.2),
        record("right_2", success=False, fail=True, flags=["chamber_too_deep"], tunnel_length_mm=1.0),
        record(-1, success=False, fail=True),
        record(-1, success=False),
    ]


def test_scr_and_adssr_of_known_records():
    recs = ten()
    assert scr(recs) == 0.6  # the flagged success does not count
    assert adssr_sector(recs, "left_2") == 0.4
    assert adssr_sector(recs, 4) == adssr_sector(recs, "L2") == 0.4
    assert adssr_sector(recs, "right_1") == 0.2
    assert adssr_sector(recs, "right_2") == 0.0  # a failure there
    assert adssr_half(recs, "left") == adssr_half(recs, 1) == 0.4
    assert adssr_half(recs, "Right") == adssr_half(recs, 0) == 0.2


def test_reasons_count_outcomes_and_each_flag():
    counts = reasons(ten())
    assert list(counts)[:3] == ["success", "fail", "timeout"]
    assert counts["success"] == 7 and counts["fail"] == 2 and counts["timeout"] == 1
    assert counts["blade_angle"] == 1 and counts["chamber_too_deep"] == 1
    assert all(counts[f] == 0 for f in TECHNIQUE_FLAGS if f not in ("blade_angle", "chamber_too_deep"))
    assert reasons([record(0, flags=["new_flag"])])["new_flag"] == 1


def test_mean_se_on_known_numbers():
    mean, se = mean_se([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2) and se == pytest.approx(0.6454972)
    assert mean_se([0.5]) == (0.5, 0.0)
    assert all(math.isnan(x) for x in mean_se([]))


def test_quality_over_the_wounded_episodes():
    q = quality(ten())
    tunnels = [1.6, 1.7, 1.8, 1.9, 2.0, 2.1, 2.2, 1.0]  # the 8 episodes with a wound
    t = q["tunnel_length_mm"]
    assert t["n"] == 8 and t["mean"] == pytest.approx(np.mean(tunnels))
    assert t["sd"] == pytest.approx(np.std(tunnels, ddof=1))
    assert [t["p10"], t["p50"], t["p90"]] == pytest.approx(np.percentile(tunnels, [10, 50, 90]))
    assert q["blade_angle_deg"]["n"] == 7 and q["blade_angle_deg"]["mean"] == 20.0  # one never opened
    assert set(q) == {"tunnel_length_mm", "external_width_mm", "internal_width_mm", "entry_inside_limbus_mm"} | {
        "blade_angle_deg"
    }
    assert q["external_width_mm"]["sd"] == pytest.approx(0.0)
    none = quality([record(-1, success=False)])["tunnel_length_mm"]
    assert none["n"] == 0 and math.isnan(none["mean"])


def test_demo_records_are_the_sets_incision_summaries():
    recs = demo_records(DEMOS / "left_2-low_poly.json")
    assert recs and all(r["sector"] == SECTOR_NAMES.index("left_2") for r in recs if r["success"])
    assert adssr_sector(recs, "left_2") == adssr_half(recs, "left") == scr(recs) > 0.9


def results() -> dict:
    """HighAdapt adapted to the three left surgeons (left_3 with a third seed), NonAdapt to right_2, a custom
    agent with no episodes at all."""
    return {
        "HighAdapt": {
            "left_1": {0: episodes(10, left_1=2, left_2=1), 1: episodes(10, left_1=4)},
            "left_2": {0: episodes(10, left_2=5), 1: episodes(10, left_2=3, right_1=1)},
            "left_3": {0: episodes(10, left_3=1), 1: episodes(10, left_3=5), 2: episodes(10, left_3=9)},
        },
        "Mine": {"left_1": {0: []}},
        "NonAdapt": {"right_2": {7: episodes(4, right_2=2), 8: episodes(4, right_2=1, right_1=1)}},
    }


def test_adssr_table_cells_and_the_half_rows_average_over_surgeons_per_seed():
    rows = adssr_table(results())
    assert [name for name, _ in rows] == list(ADSSR_ROWS)
    table = dict(rows)
    assert list(table["Left 1 (Upper)"]) == ["NonAdapt", "HighAdapt", "Mine"]  # the paper's agents first
    left_1 = table["Left 1 (Upper)"]["HighAdapt"]  # per seed 0.2 and 0.4
    assert (left_1.mean, left_1.se, left_1.n_seeds) == pytest.approx((0.3, 0.1, 2))
    left_3 = table["Left 3 (Lower)"]["HighAdapt"]  # all three of its seeds
    assert left_3.n_seeds == 3 and left_3.mean == pytest.approx(0.5)
    # Per seed the mean over left_1, left_2, left_3 of AdSSR per half: seed 0 (0.3 + 0.5 + 0.1) / 3 = 0.3, seed 1
    # (0.4 + 0.3 + 0.5) / 3 = 0.4; seed 2 only left_3 has, so it is left out.
    left = table["Left Eye Sector (Any)"]["HighAdapt"]
    assert (left.mean, left.se, left.n_seeds) == pytest.approx((0.35, 0.05, 2))
    right = table["Right Eye Sector (Any)"]["NonAdapt"]  # right_2 alone: 0.5 and 0.5 (its right_1 success counts)
    assert (right.mean, right.se, right.n_seeds) == pytest.approx((0.5, 0.0, 2))
    assert table["Right 2 (Middle)"]["NonAdapt"].mean == pytest.approx(0.375)
    # Missing data: empty cells
    assert table["Left 1 (Upper)"]["NonAdapt"] is None and table["Right 1 (Upper)"]["HighAdapt"] is None
    assert all(cell is None for cell in (c["Mine"] for c in table.values()))


def test_scr_table_pools_each_seeds_surgeons():
    (name, cells), *more = scr_table(results())
    assert name == SCR_ROW and not more
    high = cells["HighAdapt"]  # seed 0: (3 + 5 + 1) / 30, seed 1: (4 + 4 + 5) / 30
    assert (high.mean, high.n_seeds) == (pytest.approx(11 / 30), 2)
    assert high.se == pytest.approx(np.std([9 / 30, 13 / 30], ddof=1) / math.sqrt(2))
    assert cells["NonAdapt"].mean == pytest.approx(0.5) and cells["Mine"] is None


def test_write_tables_writes_all_six_files(tmp_path):
    files = write_tables(results(), tmp_path)
    assert sorted(files) == sorted(FILES) and sorted(p.name for p in tmp_path.iterdir()) == sorted(FILES)
    md = (tmp_path / "adssr.md").read_text()
    assert all(f"| {row} |" in md for row in ADSSR_ROWS)
    assert "| 0.30 ± 0.100 |" in md and "(paper)" not in md
    data = json.loads((tmp_path / "adssr.json").read_text())
    assert data["rows"]["Left 1 (Upper)"]["HighAdapt"] == pytest.approx({"mean": 0.3, "se": 0.1, "n_seeds": 2})
    assert data["rows"]["Left 1 (Upper)"]["NonAdapt"] is None and data["agents"] == ["NonAdapt", "HighAdapt", "Mine"]
    assert "± " in (tmp_path / "scr.md").read_text()
    assert json.loads((tmp_path / "scr.json").read_text())["rows"][SCR_ROW]["NonAdapt"]["mean"] == 0.5
    with open(tmp_path / "adssr.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert len(lines) == len(ADSSR_ROWS) * 3
    cell = next(r for r in lines if r["Sector"] == "Left 1 (Upper)" and r["agent"] == "HighAdapt")
    assert float(cell["mean"]) == pytest.approx(0.3) and cell["n_seeds"] == "2"


def test_write_tables_sets_the_papers_numbers_beside(tmp_path):
    write_tables(results(), tmp_path, paper=PAPER)
    md = (tmp_path / "adssr.md").read_text()
    assert "| HighAdapt | HighAdapt (paper) |" in md and "0.44 ± 0.007" in md  # HighAdapt's left half
    assert "| 0.994 |" in (tmp_path / "scr.md").read_text()
    data = json.loads((tmp_path / "adssr.json").read_text())
    assert data["paper"]["Left Eye Sector (Any)"]["NonAdapt"] == {"mean": 0.28, "se": 0.002}
    assert json.loads((tmp_path / "scr.json").read_text())["paper"][SCR_ROW]["HighAdapt"] is None
    assert set(PAPER_ADSSR) == set(ADSSR_ROWS) and PAPER_ADSSR["Right 3 (Lower)"]["PurelyAdapt"] == (0.27, 0.190)
    assert PAPER_SCR == {"NonAdapt": 0.994, "BalancedAdapt": None, "HighAdapt": None, "PurelyAdapt": 0.835}


def test_a_failed_write_leaves_the_old_files(tmp_path, monkeypatch):
    write_tables(results(), tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def broken(src, dst):
        raise OSError(f"disk full writing {dst}")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        write_tables({"NonAdapt": {"left_1": {0: ten()}}}, tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no temporary file left either


def test_plots_return_figures_and_save_as_png(tmp_path):
    bars = adssr_bars(results())
    (ax,) = bars.axes
    assert len(ax.patches) == 4  # HighAdapt's three left sectors, NonAdapt's right_2
    assert [t.get_text() for t in ax.get_xticklabels()] == list(SECTOR_NAMES)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["NonAdapt", "HighAdapt", "Mine"]

    recs = ten()
    polar = wound_polar({"HighAdapt": recs, "NonAdapt": recs[:3]}, demo_records=recs)
    assert len(polar.axes) == 3 and all(a.name == "polar" for a in polar.axes)
    assert polar.axes[0].get_title() == "HighAdapt\n8 wounds of 10 episodes"
    assert polar.axes[2].get_title().startswith("demonstrations")
    offsets = np.concatenate([c.get_offsets() for c in polar.axes[1].collections])
    assert np.allclose(offsets[:, 1], LIMBUS_RADIUS_MM - 0.3)  # radius: the limbus less the entry's distance
    assert LIMBUS_RADIUS_MM == EyeParams().cornea_diameter_mm / 2

    curves = learning_curves({"ppo": [(0, 0.1), (1000, 0.4)], "gail": [(0, 0.0), (500, 0.2), (1000, 0.5)]})
    assert len(curves.axes[0].lines) == 2
    for name, fig in (("bars.png", bars), ("polar.png", polar), ("curves.png", curves)):
        path = save(fig, tmp_path / name)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.png", "curves.png", "polar.png"]


def _missing(key: str, index: int = 0) -> list[dict]:
    recs = ten()
    del recs[index][key]
    return recs


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: scr([]), ValueError, "no episode records: expected a non-empty list"),
        (lambda: scr(_missing("fail", 3)), RecordError, "record 3 has no key 'fail'"),
        (lambda: adssr_half(_missing("sector"), 0), RecordError, "record 0 has no key 'sector'"),
        (lambda: scr([record(0), "episode"]), RecordError, "record 1 is a str"),
        (lambda: scr([record(0), record(0) | {"sector": 7}]), RecordError, "record 1 has sector 7"),
        (lambda: scr([record(0) | {"sector": 2.0}]), RecordError, "record 0 has sector 2.0"),
        (lambda: scr([record(0) | {"flags": "blade_angle"}]), RecordError, "flags 'blade_angle'"),
        (lambda: adssr_sector(ten(), "left_4"), ValueError, "sector 'left_4' is not accepted.*right_1"),
        (lambda: adssr_sector(ten(), 6), ValueError, "sector 6 is not accepted"),
        (lambda: adssr_half(ten(), "up"), ValueError, "half 'up' is not accepted; use 0 or 'right', 1 or 'left'"),
        (lambda: adssr_half(ten(), 2), ValueError, "half 2 is not accepted"),
        (lambda: adssr_half(ten(), True), ValueError, "half True is not accepted"),
        (lambda: quality(_missing("tunnel_length_mm", 1)), RecordError, "record 1 has a wound but no key 'tunnel"),
        (lambda: adssr_table([ten()]), ValueError, "results is a list: expected a dict"),
        (lambda: adssr_table({"A": ten()}), ValueError, r"results\['A'\] is a list"),
        (lambda: adssr_table({"A": {"left_9": {0: ten()}}}), ValueError, "surgeon sector 'left_9' is not accepted"),
        (lambda: scr_table({"A": {"left_1": ten()}}), ValueError, r"results\['A'\]\['left_1'\] is a list"),
        (lambda: adssr_table({"A": {"left_1": {0: ten()}, "L1": {}}}), ValueError, "surgeon left_1 twice"),
        (
            lambda: adssr_table({"A": {"left_1": {3: _missing("flags", 2)}}}),
            RecordError,
            r"results\['A'\]\['left_1'\]\[3\]: record 2 has no key 'flags'",
        ),
        (lambda: write_tables(results(), "unused", paper={"Left 4": {}}), ValueError, "paper row 'Left 4'"),
        (lambda: adssr_bars({}), ValueError, "no agent to plot"),
        (lambda: wound_polar({}), ValueError, "no records to plot"),
        (lambda: wound_polar({"A": _missing("wound_phi_deg")}), RecordError, "A: record 0 .* no key 'wound_phi_deg'"),
        (lambda: wound_polar({"A": []}), ValueError, "A: no episode records"),
        (lambda: wound_polar({"A": ten()}, layout="round"), ValueError, "sector layout 'round'"),
        (lambda: learning_curves({}), ValueError, "no curves to plot"),
        (lambda: learning_curves({"ppo": []}), ValueError, "curve 'ppo' is not accepted"),
        (lambda: learning_curves({"ppo": [1, 2, 3]}), ValueError, "curve 'ppo' is not accepted"),
    ],
)
def test_bad_input_is_named(call, error, match):
    with pytest.raises(error, match=match):
        call()
