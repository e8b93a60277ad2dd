"""Evaluate trained agents against surgeons: SCR, AdSSR per sector and half, incision quality, reasons, plots.

    python -m mani_skill_cataract.evaluate runs/<gail run> [runs/<run> ...] --episodes 5 --out runs/eval

Each argument is a run folder (its ``final.pt``) or a checkpoint of ``baselines/ppo.py`` or ``baselines/gail.py``.
A checkpoint knows its env, observations, seed and (GAIL) its agent preset and surgeon: it is evaluated for
``--episodes`` deterministic episodes per target sector (mean action, first terminal event, fixed seeds) and its
episodes' incision summaries become ``results[agent][surgeon][training seed]``. A PPO run (no surgeon) counts as
agent ``PPO`` for every surgeon of ``--surgeons``; one that observes the target sector (``--observe-target``) as
agent ``Conditioned``, one policy told each surgeon's sector in turn (6 x ``--episodes`` episodes with that target).
An agent that chooses its own target (``--choose-target``, the study's adapted agents) is told the sector it chose
most often in every episode, on the same seeds. Written into ``--out``:

- ``adssr.{md,csv,json}``, ``scr.{md,csv,json}``: the reference paper's Table II and SCR, mean +- standard error
  over training seeds, beside the paper's numbers;
- ``quality.md``: tunnel, widths, entry and blade angle of each agent's wounds against its surgeon's demonstrations;
  ``reasons.md``: how the episodes ended and the technique flags raised;
- ``adssr.png``, ``wounds_<surgeon>.png`` (each agent's wounds and the surgeon's demonstrations), ``learning.png``
  (each run's evaluation success against env steps);
- ``episodes.json``: every record, so that tables and plots can be remade (``--from-episodes``) without the envs.

The checkpoints' policies are rebuilt by the baselines' own code (``--baselines``, the repository's ``baselines/``
by default): the package holds the task, the baselines hold the networks.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import tyro

from mani_skill_cataract.demos.files import REPO_DEMOS, atomic_path, write_json
from mani_skill_cataract.evaluate.metrics import MEASURES, demo_records, quality, reasons
from mani_skill_cataract.evaluate.plots import adssr_bars, learning_curves, save, wound_polar
from mani_skill_cataract.evaluate.tables import PAPER, check_results, write_tables
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, check_sector

REPO_BASELINES = Path(__file__).resolve().parents[2] / "baselines"


def load_baselines(folder: Path):
    """``baselines/ppo.py`` as a module (it imports nothing of the repository but this package)."""
    path = folder / "ppo.py"
    if not path.is_file():
        raise SystemExit(f"--baselines {folder}: no ppo.py there (the folder of baselines/ppo.py and gail.py)")
    loaded = sys.modules.get("ppo")
    if loaded is not None and Path(getattr(loaded, "__file__", "")).resolve() == path.resolve():
        return loaded  # baselines/gail.py imported it already
    spec = importlib.util.spec_from_file_location("ppo", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["ppo"] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def checkpoint_path(run: Path) -> Path:
    run = Path(run)
    path = run / "final.pt" if run.is_dir() else run
    if not path.is_file():
        raise SystemExit(f"{run}: no checkpoint (give a run folder with final.pt, or a .pt file)")
    return path


def describe(ppo, path: Path, surgeons: list[str]):
    """(agent, its surgeons, training seed, stage, the run's ppo.Args) of a checkpoint, from its saved flags."""
    saved = ppo.load_checkpoint(path)["args"]
    args = ppo.Args(**{k: v for k, v in saved.items() if k in ppo.Args.__dataclass_fields__})
    args.env_id = ppo.CURRICULUM[-1] if saved.get("curriculum") else saved["env_id"]  # a curriculum ends in high poly
    args.curriculum, args.capture_video = False, False
    if "surgeon" in saved:
        name, own = saved["agent"], [saved["surgeon"]]
    else:  # told the target sector, a policy is told the surgeon's: one policy for all surgeons
        told = saved.get("observe_target") and not saved.get("choose_target")
        name, own = ("Conditioned" if told else "PPO"), surgeons
    if own[0] not in SECTOR_NAMES:
        raise SystemExit(
            f"{path}: adapted to {own[0]!r}, not a one-sector surgeon {SECTOR_NAMES}: the tables are per sector"
        )
    stage = ppo.env_stage(args.env_id)
    return name, own, int(saved["seed"]), stage, args


def run_episodes(
    ppo, path: Path, args, episodes: int, targets: list[int] | None = None
) -> tuple[list[dict], list[tuple[int, float]]]:
    """The checkpoint's evaluation episodes' incision summaries (per target sector, or ``targets`` only), and its
    run's learning curve (if its report is there)."""
    evaluator = ppo.Evaluator(args, args.env_id, ppo.torch.device("cpu"))
    try:  # an agent that chooses its own target (ppo.py --choose-target) is told the sector it chose
        _, outcomes = evaluator.run(ppo.load_agent(path), episodes, targets=targets, told=ppo.chosen_target(path))
    finally:
        evaluator.close()
    report = path.parent / "final_eval.json"
    curve = []
    if report.is_file():
        curve = [(e["step"], e["summary"]["success_rate"]) for e in json.loads(report.read_text())["evaluations"]]
    return [o["incision"] for o in outcomes], curve


def quality_markdown(results: dict, stage: str) -> str:
    lines = ["| agent | surgeon | measure | agent mean (sd) | surgeon mean (sd) |", "| --- | --- | --- | --- | --- |"]
    for agent, by_surgeon in results.items():
        for surgeon, by_seed in by_surgeon.items():
            mine = quality([r for records in by_seed.values() for r in records])
            demos = REPO_DEMOS / f"{surgeon}-{stage}.json"
            theirs = quality(demo_records(demos)) if demos.is_file() else {}
            for key in MEASURES:
                a, s = mine[key], theirs.get(key)
                ref = f"{s['mean']:.2f} ({s['sd']:.2f})" if s and s["n"] else ""
                cell = f"{a['mean']:.2f} ({a['sd']:.2f})" if a["n"] else "no wound"
                lines.append(f"| {agent} | {surgeon} | {key} | {cell} | {ref} |")
    return "\n".join(lines) + "\n"


def reasons_markdown(results: dict) -> str:
    rows = {
        (agent, surgeon): reasons([r for records in by_seed.values() for r in records])
        for agent, by_surgeon in results.items()
        for surgeon, by_seed in by_surgeon.items()
    }
    keys = [k for k in next(iter(rows.values()))]
    lines = ["| agent | surgeon | " + " | ".join(keys) + " |", "| --- | --- |" + " --- |" * len(keys)]
    lines += [f"| {a} | {s} | " + " | ".join(str(c[k]) for k in keys) + " |" for (a, s), c in rows.items()]
    return "\n".join(lines) + "\n"


def write_report(results: dict, curves: dict, stage: str, out: Path) -> list[Path]:
    """Every table and figure of ``results`` (``results[agent][surgeon name][seed] = records``) into ``out``."""
    check_results(results)
    out.mkdir(parents=True, exist_ok=True)
    written = list(write_tables(results, out, paper=PAPER).values())
    for name, text in (("quality.md", quality_markdown(results, stage)), ("reasons.md", reasons_markdown(results))):
        path = out / name
        with atomic_path(path) as tmp:
            tmp.write_text(text)
        written.append(path)
    written.append(save(adssr_bars(results), out / "adssr.png"))
    for surgeon in sorted({s for by_surgeon in results.values() for s in by_surgeon}):
        by_agent = {
            a: [r for records in results[a][surgeon].values() for r in records]
            for a in results
            if surgeon in results[a]
        }
        demos = REPO_DEMOS / f"{surgeon}-{stage}.json"
        figure = wound_polar(by_agent, demo_records(demos) if demos.is_file() else None)
        written.append(save(figure, out / f"wounds_{surgeon}.png"))
    if any(curves.values()):
        written.append(save(learning_curves({k: v for k, v in curves.items() if v}), out / "learning.png"))
    return written


def main(
    runs: tyro.conf.Positional[tuple[Path, ...]] = (),
    episodes: int = 5,
    surgeons: tuple[str, ...] = tuple(SECTOR_NAMES),
    out: Path = Path("runs/eval"),
    baselines: Path = REPO_BASELINES,
    from_episodes: Path | None = None,
) -> None:
    """Evaluate checkpoints, or remake the report from an earlier episodes.json.

    Args:
        runs: run folders (their final.pt) or checkpoints of baselines/ppo.py and baselines/gail.py.
        episodes: deterministic episodes per target sector and checkpoint.
        surgeons: the surgeons a PPO run (adapted to none) is measured against.
        out: folder of the tables and figures.
        baselines: the folder of ppo.py, whose code rebuilds the policies.
        from_episodes: no envs: the tables and figures of this episodes.json.
    """
    out, baselines = Path(out), Path(baselines)
    if from_episodes is not None:
        saved = json.loads(Path(from_episodes).read_text())
        paths = write_report(saved["results"], saved["curves"], saved["stage"], out)
    else:
        if not runs:
            raise SystemExit("give run folders or checkpoints to evaluate (or --from-episodes episodes.json)")
        if episodes < 1:
            raise SystemExit(f"--episodes {episodes} is not accepted: give at least 1 per target sector")
        for s in surgeons:
            try:
                check_sector(s)
            except ValueError as e:
                raise SystemExit(f"--surgeons: {e}") from None
        ppo = load_baselines(baselines)
        jobs, seen = [], set()
        for run in runs:  # every checkpoint described and checked before the first env is made
            path = checkpoint_path(run)
            name, own, seed, stage, args = describe(ppo, path, list(surgeons))
            for surgeon in own:
                if (name, surgeon, seed) in seen:
                    raise SystemExit(f"{path}: a second {name} run for {surgeon} with seed {seed}: give one per seed")
                seen.add((name, surgeon, seed))
            jobs.append((path, name, own, seed, stage, args))
        stages = {job[4] for job in jobs}
        if len(stages) > 1:
            raise SystemExit(f"the checkpoints are of stages {sorted(stages)}: evaluate one stage at a time")
        results: dict = {}
        curves: dict = {}
        for path, name, own, seed, _, args in jobs:
            if name == "Conditioned":  # told each surgeon's sector in turn, as many episodes as the others have
                for surgeon in own:
                    target = [check_sector(surgeon)]
                    records, curve = run_episodes(ppo, path, args, episodes * len(SECTOR_NAMES), target)
                    results.setdefault(name, {}).setdefault(surgeon, {})[seed] = records
            else:
                records, curve = run_episodes(ppo, path, args, episodes)
                for surgeon in own:
                    results.setdefault(name, {}).setdefault(surgeon, {})[seed] = records
            curves[f"{name} {own[0] if len(own) == 1 else 'all surgeons'} seed {seed}"] = curve
        stage = stages.pop()
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "episodes.json", dict(results=results, curves=curves, stage=stage))
        paths = write_report(results, curves, stage, out)
    for path in paths:
        print(f"wrote {path}")


if __name__ == "__main__":
    tyro.cli(main)
