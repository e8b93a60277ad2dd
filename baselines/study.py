"""The reference paper's study as one command: pre-train, adapt the four agents to surgeons, evaluate, report.

    python baselines/study.py                     # the laptop budget (2 surgeons, 1 seed; see LAPTOP) on 2 CPU cores
    python baselines/study.py --budget full       # all six one-sector surgeons, 3 seeds, longer runs (FULL)
    python baselines/study.py --budget full --sim-backend physx_cuda --num-envs 256 --num-steps 100
    python baselines/study.py --out runs/study    # again, after an interruption: it goes on where it stopped
    python baselines/study.py --from-checkpoints checkpoints/study   # the report from bundled agents, no training
    python baselines/study.py --bundle checkpoints/study             # (re)make the bundled agents from a study
    python baselines/study.py --pretrained runs/<a longer ppo.py run>  # adapt from your own pre-trained agent

Stages, each run in a fixed folder under ``--out``:

1. ``pretrain/seed_<s>``: the general agent (``baselines/ppo.py``): high poly, told the target sector
   (``observe_target``), warm-started by cloning the teacher's demonstrations (the textbook incision in every
   sector with a trembling hand, :data:`~mani_skill_cataract.surgeons.SURGEONS` ``teacher``) with a cloning term in
   the loss (``--bc-demos``, ``--bc-coef``), then PPO on the technique reward at learning rate 5e-5, half its
   training episodes started from states along the teacher's incisions (``--demo-starts``). (The paper
   pre-trains by PPO through the curriculum; here that reaches no high-poly success yet, see
   benchmarks/RESULTS.md.)
2. ``adapt/<surgeon>/<agent>/seed_<s>``: GAIL (``baselines/gail.py``) from the pre-trained checkpoint, for each of the
   paper's four reward mixes and each surgeon. An adapted agent is not told the surgeon's sector: it picks the
   sector of each episode itself (``--choose-target``: a bandit over the six valued by the episodes' mixed returns;
   the discriminator never sees the sector), so the surgeon's discriminator draws it to the surgeon's sector and
   the env's reward alone (NonAdapt) leaves it where it succeeds most. It is evaluated in the sector it chose.
3. ``report/``: ``python -m mani_skill_cataract.evaluate`` over the pre-trained (as ``Conditioned``) and adapted
   runs (Table II, SCR, quality, reasons, plots) and ``report/README.md``, which says the budget it was made with.

A run whose ``final.pt`` is there is skipped; one with checkpoints but no ``final.pt`` (interrupted) is resumed from
its last checkpoint (``--resume``); budgets are env steps, so a resumed run ends where an uninterrupted one would.
The demonstration sets are converted once into ``<out>/demos``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Literal

import torch
import tyro
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gail  # noqa: E402
import ppo  # noqa: E402

from mani_skill_cataract.demos.convert import convert_set  # noqa: E402
from mani_skill_cataract.demos.files import REPO_DEMOS, atomic_path  # noqa: E402
from mani_skill_cataract.evaluate.__main__ import checkpoint_path  # noqa: E402
from mani_skill_cataract.evaluate.__main__ import main as evaluate  # noqa: E402
from mani_skill_cataract.evaluate.tables import AGENTS  # noqa: E402
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, check_sector  # noqa: E402
from mani_skill_cataract.surgeons import SURGEONS  # noqa: E402

ENV_ID = "CataractIncisionHighPoly-v1"
# PPO's step size on a clone: at ppo.py's 3e-4 its training success fell from 0.14-0.25 to 0 within 2-3 rollouts,
# at 5e-5 it held (benchmarks/RESULTS.md).
FINE_TUNE_LR = 5e-5
REWARD = "normalized_technique_dense"
# What the general agent is cloned from: the teacher (every sector, the entry mid-band, corrections shown). The
# surgeons' own sets enter 0.12-0.27 mm inside the limbus, at the band's edge, and show one path each: their clone
# raised entry_too_posterior and blunt_tear and succeeded in 0.11 (benchmarks/RESULTS.md).
PRETRAIN_SETS = ("teacher",)


@dataclass(frozen=True)
class Budget:
    surgeons: tuple[str, ...]
    seeds: tuple[int, ...]
    pretrain_steps: int
    adapt_steps: int
    eval_episodes: int  # per target sector and agent


# Pre-training for 262k env steps: where the recipe's evaluation first reached 0.92 (benchmarks/learning.py's
# high_poly_teacher_starts): the adapted agents start from it and complete their incisions no better than it does.
LAPTOP = Budget(surgeons=("right_2", "left_2"), seeds=(1,), pretrain_steps=262_144, adapt_steps=20_480, eval_episodes=2)
FULL = Budget(
    surgeons=tuple(SECTOR_NAMES), seeds=(1, 2, 3), pretrain_steps=1_000_000, adapt_steps=300_000, eval_episodes=10
)
BUDGETS = dict(laptop=LAPTOP, full=FULL)


@dataclass
class Args:
    out: Path = Path("runs/study")
    """folder of the study: its runs, converted demonstrations and report"""
    budget: Literal["laptop", "full"] = "laptop"
    """laptop: 2 surgeons, 1 seed, short runs; full: the six one-sector surgeons, 3 seeds"""
    surgeons: tuple[str, ...] | None = None
    """the surgeons to adapt to (one-sector surgeons: right_1 ... left_3); default: the budget's"""
    seeds: tuple[int, ...] | None = None
    """training seeds; default: the budget's"""
    agents: tuple[str, ...] = AGENTS
    """the reward mixes to adapt with (the paper's four)"""
    pretrain_steps: int | None = None
    """env steps of PPO after the warm start; default: the budget's"""
    adapt_steps: int | None = None
    """env steps of each GAIL run; default: the budget's"""
    eval_episodes: int | None = None
    """deterministic evaluation episodes per target sector and agent; default: the budget's"""
    sim_backend: Literal["physx_cpu", "physx_cuda"] = "physx_cpu"
    """physx_cpu: worker processes; physx_cuda: one batched GPU env"""
    num_envs: int = 2
    """parallel envs of every training run"""
    num_steps: int = 1024
    """env steps per env per PPO rollout"""
    max_episode_steps: int | None = None
    """episode limit of every run and evaluation (default: the env's, 200)"""
    demos_dir: Path = REPO_DEMOS
    """folder of the recorded demonstration sets (<surgeon>-high_poly.h5)"""
    pretrain_sets: tuple[str, ...] = PRETRAIN_SETS
    """the surgeons whose demonstrations the general agent clones (default: the teacher)"""
    pretrained: tuple[Path, ...] = ()
    """adapt from these pre-trained agents instead of pre-training (run folders with final.pt, or checkpoints; one
    per seed, in --seeds' order): ppo.py runs on CataractIncisionHighPoly-v1 told the target sector
    (--observe-target), e.g. longer than the budget's. They are evaluated as Conditioned and bundled as
    pretrain/seed_<s>"""
    bc_steps: int = 12_000
    """gradient steps of the pre-training's cloning warm start (learning rate 1e-3)"""
    gail_reward: Literal["logit", "positive"] = "logit"
    """the GAIL reward's form (baselines/gail.py --gail-reward)"""
    bundle: Path | None = None
    """after the study, write its agents' policies (no optimizer or discriminator) and final evaluations into this
    folder in the study's layout, for --from-checkpoints (the repository's: checkpoints/study)"""
    from_checkpoints: Path | None = None
    """no training: evaluate the agents of this study folder (pretrain/seed_<s>/final.pt,
    adapt/<surgeon>/<agent>/seed_<s>/final.pt; the bundled ones: checkpoints/study) and report into --out"""


def resolved(args: Args) -> Budget:
    """The budget with ``args``' overrides, checked before anything runs."""
    base = BUDGETS[args.budget]
    budget = dataclasses.replace(
        base,
        **{f.name: getattr(args, f.name) for f in dataclasses.fields(Budget) if getattr(args, f.name) is not None},
    )
    for s in budget.surgeons:
        try:
            check_sector(s)
        except ValueError as e:
            raise ValueError(f"--surgeons {s!r}: one-sector surgeons only (the tables are per sector): {e}") from None
    strangers = [name for name in args.pretrain_sets if name not in SURGEONS]
    if strangers or not args.pretrain_sets:
        raise ValueError(f"--pretrain-sets {strangers or '()'}: give some of {', '.join(SURGEONS)}")
    unknown = [a for a in args.agents if a not in AGENTS]
    if unknown:
        raise ValueError(f"--agents {unknown} are not accepted; give some of {', '.join(AGENTS)}")
    for name in ("pretrain_steps", "adapt_steps", "eval_episodes"):
        if getattr(budget, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(budget, name)} is not accepted: give at least 1")
    if not budget.seeds:
        raise ValueError("--seeds is empty: give at least one training seed")
    if args.pretrained:
        if len(args.pretrained) != len(budget.seeds):
            raise ValueError(
                f"--pretrained: {len(args.pretrained)} agent(s) for seeds {budget.seeds}: give one per seed"
            )
        if args.from_checkpoints is not None:
            raise ValueError("--pretrained with --from-checkpoints is not accepted: the checkpoints hold their own")
        for path in args.pretrained:
            saved = ppo.load_checkpoint(checkpoint_path(path))["args"]
            if saved.get("curriculum") or saved["env_id"].split(":")[-1] != ENV_ID or not saved["observe_target"]:
                raise ValueError(
                    f"--pretrained {path}: trained on {saved['env_id']} (curriculum {saved.get('curriculum')}, "
                    f"observe_target {saved['observe_target']}); give a {ENV_ID} run told the target sector"
                )
    return budget


def converted_demos(args: Args, names: list[str]) -> dict[str, str]:
    """Each surgeon's high-poly set as the study's runs read it (state with the target's one-hot, pd_ee_delta_pose
    actions, the technique reward), converted once into ``<out>/demos``, ``--num-envs`` sets at a time (CPU)."""
    paths, todo = {}, []
    for name in names:
        source = Path(args.demos_dir) / f"{name}-high_poly.h5"
        if not source.is_file():
            raise FileNotFoundError(f"{source}: no recorded set of surgeon {name!r} (--demos-dir {args.demos_dir})")
        path = Path(args.out) / "demos" / f"{name}-high_poly.state+target.pd_ee_delta_pose.physx_cpu.h5"
        paths[name] = str(path)
        if not path.exists():
            todo.append(source)
    if todo:
        convert = partial(convert_set, control_mode="pd_ee_delta_pose", out_dir=Path(args.out) / "demos")
        convert = partial(convert, obs_mode="state", reward_mode=REWARD, observe_target=True)
        context = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(min(args.num_envs, len(todo)), mp_context=context) as pool:
            list(tqdm(pool.map(convert, todo), total=len(todo), desc="demonstrations", unit="set"))
    return paths


def common(args: Args, seed: int, run_dir: Path, steps: int) -> dict:
    return dict(
        seed=seed,
        env_id=ENV_ID,
        observe_target=True,
        reward_mode=REWARD,
        sim_backend=args.sim_backend,
        num_envs=args.num_envs,
        num_steps=args.num_steps,
        total_timesteps=steps,
        learning_rate=FINE_TUNE_LR,
        max_episode_steps=args.max_episode_steps,
        eval_freq=max(steps // 4, args.num_envs * args.num_steps),
        num_eval_episodes=1,
        final_eval_episodes=1,  # the study's own evaluation comes after
        run_dir=str(run_dir),
    )


def run_once(train, run_args, run_dir: Path) -> Path:
    """Train unless ``run_dir`` holds the run's final.pt; go on from its last checkpoint if it stopped half-way."""
    final = run_dir / "final.pt"
    if final.exists():
        return final
    checkpoints = sorted(run_dir.glob("ckpt_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    if checkpoints:
        run_args.resume, run_args.checkpoint = str(checkpoints[-1]), None
    train(run_args)
    return final


def bundle(runs: dict[Path, Path], dest: Path) -> None:
    """Small copies of ``runs`` (each a study folder's place, relative, and the checkpoint there) into ``dest``:
    what evaluation needs of a checkpoint (the policy, its configuration, the run's flags and progress, an own
    target's values) and the run's final_eval.json (its learning curve)."""
    for place, checkpoint in runs.items():
        target = dest / place
        target.mkdir(parents=True, exist_ok=True)
        saved = ppo.load_checkpoint(checkpoint)
        with atomic_path(target / "final.pt") as tmp:
            kept = ("agent", "agent_config", "args", "progress", "target_choice")
            torch.save({k: saved[k] for k in kept if k in saved}, tmp)
        report = checkpoint.parent / "final_eval.json"
        if report.is_file():  # (a given pre-trained checkpoint's run may not have finished)
            with atomic_path(target / "final_eval.json") as tmp:
                tmp.write_text(report.read_text())


def write_readme(out: Path, args: Args, budget: Budget, timings: dict[str, float]) -> Path:
    """The study's report: what ran, at what budget, then the evaluation's tables and figures."""
    report = out / "report"
    parts = [
        "# Adapting agents to surgeons: the study\n",
        f"Made by `python baselines/study.py --budget {args.budget}`"
        + (f" from the checkpoints in `{args.from_checkpoints}`" if args.from_checkpoints else "")
        + f" on {platform.node()} ({platform.processor() or platform.machine()}, torch {torch.__version__}).\n",
        f"- Budget: surgeons {', '.join(budget.surgeons)}; seeds {', '.join(map(str, budget.seeds))}; agents "
        f"{', '.join(args.agents)} (GAIL reward {args.gail_reward}); pre-training "
        + (
            f"{budget.pretrain_steps} env steps after cloning"
            if not args.pretrained
            else f"given (--pretrained {' '.join(map(str, args.pretrained))})"
        )
        + "; each GAIL run "
        f"{budget.adapt_steps} env steps; evaluation: {budget.eval_episodes} episode(s) per target sector and agent "
        f"({args.num_envs} envs, {args.sim_backend}).",
        "- The paper adapts to every sector's surgeon over more seeds and far longer runs"
        + (
            ": this budget is a small version of it, its numbers are not the paper's."
            if args.budget == "laptop"
            else "."
        ),
        "- Wall time of this invocation (runs it found done were not rerun): "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items())
        + ".\n",
    ]
    for name, heading in (
        ("scr.md", None),
        ("adssr.md", None),
        ("reasons.md", "# How the episodes ended (counts; technique flags raised)\n"),
        ("quality.md", "# The wounds against the surgeon's demonstrations\n"),
    ):
        if (report / name).exists():
            parts += ([heading] if heading else []) + [(report / name).read_text()]
    figures = ["adssr.png", *sorted(p.name for p in report.glob("wounds_*.png")), "learning.png"]
    parts += [f"![{name}]({name})\n" for name in figures if (report / name).exists()]
    path = report / "README.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(parts))
    return path


def study(args: Args) -> Path:
    """Run the study (or report from checkpoints); returns the report's README."""
    budget = resolved(args)
    out = Path(args.out)
    timings: dict[str, float] = {}
    root = Path(args.from_checkpoints) if args.from_checkpoints is not None else out
    pretrained = {seed: root / "pretrain" / f"seed_{seed}" for seed in budget.seeds}
    given = dict(zip(budget.seeds, args.pretrained))  # --pretrained: these instead
    adapted = {
        (s, a, seed): root / "adapt" / s / a / f"seed_{seed}"
        for s in budget.surgeons
        for a in args.agents
        for seed in budget.seeds
    }
    # each run's place in the study folder and its checkpoint; the pre-trained agent is told the target: "Conditioned"
    checkpoints = {run.relative_to(root): run / "final.pt" for run in [*pretrained.values(), *adapted.values()]}
    checkpoints.update({pretrained[seed].relative_to(root): checkpoint_path(given[seed]) for seed in given})
    runs = list(checkpoints.values())
    if args.from_checkpoints is not None:
        missing = [str(r.parent) for r in runs if not r.is_file()]
        if missing:
            raise FileNotFoundError(f"--from-checkpoints {root}: no final.pt in {', '.join(missing)}")
    else:
        started = time.perf_counter()
        demos = converted_demos(args, list(dict.fromkeys([*args.pretrain_sets, *budget.surgeons])))
        timings["demonstrations"] = time.perf_counter() - started
        jobs = [("pretrain", seed, pretrained[seed]) for seed in budget.seeds if seed not in given] + [
            ("adapt", key, run_dir) for key, run_dir in adapted.items()
        ]
        for kind, key, run_dir in tqdm(jobs, desc="study", unit="run"):
            started = time.perf_counter()
            if kind == "pretrain":
                run_args = ppo.Args(
                    exp_name="pretrain",
                    bc_demos=tuple(demos[name] for name in args.pretrain_sets),
                    bc_steps=args.bc_steps,
                    bc_learning_rate=1e-3,
                    bc_log_std=-3.0,  # 10 um a step: the cornea tears under the default's 0.2 mm
                    bc_coef=1.0,
                    # half the episodes start along the cloned incisions: evaluations 0.42 -> 0.67-0.83 in 10
                    # minutes against 0.53 without (benchmarks/learning.py's teacher settings)
                    demo_starts=tuple(str(Path(args.demos_dir) / f"{n}-high_poly.h5") for n in args.pretrain_sets),
                    **common(args, key, run_dir, budget.pretrain_steps),
                )
                run_once(ppo.train, run_args, run_dir)
            else:
                surgeon, agent, seed = key
                run_args = gail.Args(
                    exp_name=f"{agent}_{surgeon}",
                    surgeon=surgeon,
                    agent=agent,
                    gail_reward=args.gail_reward,
                    demos=demos[surgeon],
                    checkpoint=str(checkpoints[pretrained[seed].relative_to(root)]),
                    choose_target=True,  # not told the surgeon's sector: the agent picks its own
                    **common(args, seed, run_dir, budget.adapt_steps),
                )
                run_once(gail.train, run_args, run_dir)
            timings[kind] = timings.get(kind, 0.0) + time.perf_counter() - started
    started = time.perf_counter()
    evaluate(
        runs=runs,
        episodes=budget.eval_episodes,
        surgeons=list(budget.surgeons),
        out=out / "report",
    )
    timings["evaluation"] = time.perf_counter() - started
    readme = write_readme(out, args, budget, timings)
    if args.bundle is not None:
        bundle(checkpoints, Path(args.bundle))
    with atomic_path(out / "report" / "study.json") as tmp:
        tmp.write_text(json.dumps(dict(args=str(args), budget=dataclasses.asdict(budget), timings=timings), indent=2))
    print(f"wrote {readme}")
    return readme


def main(argv: list[str] | None = None) -> Path:
    return study(tyro.cli(Args, args=argv))


if __name__ == "__main__":
    main()
