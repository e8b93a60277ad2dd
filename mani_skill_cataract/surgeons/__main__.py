"""Success rate of the reference surgeon, sector by stage.

    python -m mani_skill_cataract.surgeons --episodes-per-sector 20 --stages low_poly high_poly [--randomize-anatomy]

Each (stage, sector) gets its own env with ``target_sector`` set; every episode is a reset seed. Prints a table of
the success and in-target rates and counts of the reasons episodes were not good.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import gymnasium as gym
import torch
import tyro

import mani_skill_cataract  # noqa: F401  (registers the env)
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, check_sector
from mani_skill_cataract.surgeons.reference import (
    BAD_INCISIONS,
    CONTROL_MODE,
    ENV_ID,
    SurgeonParams,
    failure_reasons,
    incision_checks,
    run_episode,
)


@dataclass
class Args:
    episodes_per_sector: int = 20
    """episodes (reset seeds seed, seed + 1, ...) per sector and stage"""
    stages: list[Literal["low_poly", "high_poly"]] = field(default_factory=lambda: ["low_poly", "high_poly"])
    sectors: list[str] = field(default_factory=lambda: list(SECTOR_NAMES))
    """sectors (names or indices) to aim at; each gets its own env with target_sector set"""
    seed: int = 0
    """first reset seed"""
    randomize_anatomy: bool = False
    """a new random eye every episode (each builds its meshes and voxel grid: slow)"""
    blade_width_mm: float = 2.75
    sector_layout: Literal["symmetric", "paper"] = "symmetric"
    bad: str | None = None
    """run a BAD_INCISIONS variant instead of the reference"""


def measure(args: Args) -> dict:
    """Per (stage, sector): episode counts of success, in-target and every failure reason."""
    params = dict(BAD_INCISIONS[args.bad]) if args.bad else {}
    table: dict = {}
    for stage in args.stages:
        for sector in (check_sector(int(s) if s.isdigit() else s) for s in args.sectors):
            env = gym.make(
                ENV_ID,
                stage=stage,
                obs_mode="state",
                render_backend="none",
                control_mode=CONTROL_MODE,
                target_sector=sector,
                sector_layout=args.sector_layout,
                blade_width_mm=args.blade_width_mm,
                randomize_anatomy=args.randomize_anatomy,
            )
            row = dict(episodes=0, success=0, in_target=0, good=0, reasons={}, seconds=0.0)
            try:
                for i in range(args.episodes_per_sector):
                    t0 = time.perf_counter()
                    seed = args.seed + i
                    result = run_episode(env, seed, SurgeonParams(seed=seed, **params))
                    checks = incision_checks(env, result)
                    row["episodes"] += 1
                    row["success"] += int(checks["success"][0])
                    row["in_target"] += int(checks["in_target_sector"][0])
                    good = bool(torch.stack(list(checks.values())).all())
                    row["good"] += int(good)
                    if not good:
                        for k, v in failure_reasons(env, result).items():
                            row["reasons"][k] = row["reasons"].get(k, 0) + int(v[0])
                        print(
                            f"  {stage} {SECTOR_NAMES[sector]} seed {seed}: not good: "
                            f"{[k for k, v in failure_reasons(env, result).items() if bool(v[0])]}",
                            flush=True,
                        )
                    row["seconds"] += time.perf_counter() - t0
            finally:
                env.close()
            table[(stage, sector)] = row
            print(
                f"{stage} {SECTOR_NAMES[sector]}: {row['success']}/{row['episodes']} success, "
                f"{row['in_target']}/{row['episodes']} in target ({row['seconds']:.0f} s)",
                flush=True,
            )
    return table


def format_table(table: dict) -> str:
    stages = list(dict.fromkeys(k[0] for k in table))
    sectors = list(dict.fromkeys(k[1] for k in table))
    head = f"{'sector':<9}" + "".join(f"  {st + ' success':>18}  {st + ' in target':>20}" for st in stages)
    lines = [head]
    for s in sectors:
        cells = ""
        for st in stages:
            r = table[(st, s)]
            n = max(r["episodes"], 1)
            cells += f"  {100 * r['success'] / n:>16.0f} %  {100 * r['in_target'] / n:>18.0f} %"
        lines.append(f"{SECTOR_NAMES[s]:<9}" + cells)
    lines.append("")
    lines.append("failure reasons (episodes that were not good, per stage; an episode can have several):")
    for st in stages:
        counts: dict = {}
        for (st2, _), r in table.items():
            if st2 == st:
                for k, v in r["reasons"].items():
                    counts[k] = counts.get(k, 0) + v
        bad = sum(r["episodes"] - r["good"] for (st2, _), r in table.items() if st2 == st)
        total = sum(r["episodes"] for (st2, _), r in table.items() if st2 == st)
        reasons = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"
        lines.append(f"  {st}: {bad}/{total} not good; {reasons}")
    return "\n".join(lines)


def main(args: Args) -> None:
    print(format_table(measure(args)))


if __name__ == "__main__":
    main(tyro.cli(Args))
