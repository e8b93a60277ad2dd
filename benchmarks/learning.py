"""Learning speed of the PPO baseline: evaluation success against env steps and wall time, per setting and seed.

    python benchmarks/learning.py [--settings low_poly high_poly curriculum] [--obs-modes state] [--seeds 1 2]
        [--minutes 5] [--steps N] [--eval-freq 8192] [--out runs/learning]

Each run is ``baselines/ppo.py`` (its ``train``, in this process) with its defaults, stopped after ``--minutes`` of
wall time (evaluations included) or ``--steps`` env steps, evaluating every ``--eval-freq`` env steps: deterministic
episodes per target sector, success counted at the first terminal event. Settings:

- ``low_poly``, ``high_poly``: ``CataractIncisionLowPoly-v1`` / ``CataractIncisionHighPoly-v1`` from scratch on the
  paper's reward (``normalized_dense``);
- ``low_poly_technique``, ``high_poly_technique``: the same on ``normalized_technique_dense`` (potential-based
  shaping along a textbook incision);
- ``high_poly_bc``: high poly, technique reward, warm-started by behaviour cloning on the bundled
  ``temporal_right_handed-high_poly`` demonstrations (converted once per ``--out`` by ``demos convert``, a step
  not counted in the run's time);
- ``high_poly_teacher``: high poly told the target sector, cloned on the
  bundled ``teacher-high_poly`` set (12000 steps at 1e-3, log-std -3), then PPO at 5e-5 with the cloning term;
- ``high_poly_teacher_starts``: the same, half the training episodes started from the teacher's recorded states
  (``--demo-starts``): ``baselines/study.py``'s pre-training;
- ``curriculum``: low poly until its evaluation success reaches 0.8 or for 100k env steps, then high poly
  (``--curriculum``), technique reward;
- ``high_poly_starts``, ``curriculum_starts``: ``high_poly_technique`` and ``curriculum`` with half the high-poly
  training episodes started from the teacher's recorded states (``--demo-starts``), no cloning: whether the
  low-poly stage helps once high poly shows the whole incision.

``--obs-modes rgb`` runs the pixel variant (at ``--sensor-size``). Writes ``learning.csv`` (one row per evaluation:
setting, obs mode, seed, env id, env steps, wall seconds, success, fail and timeout rates) and ``learning.png``
(success against env steps and against wall time) into ``--out``, and prints, per run, the first wall time and
env step at which evaluation success reached ``--target``, and the share of CPU time the host stole meanwhile (a
shared virtual machine's load). Run it on an otherwise idle machine: it measures time.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "baselines"))
import ppo  # noqa: E402

from mani_skill_cataract.demos.convert import convert_set  # noqa: E402
from mani_skill_cataract.demos.files import atomic_path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PAPER, TECHNIQUE = "normalized_dense", "normalized_technique_dense"
BC_SET = "temporal_right_handed-high_poly"  # the bundled set cloned by high_poly_bc
TEACHER_SET = "teacher-high_poly"
TEACHER_STARTS = (str(REPO / "demos" / f"{TEACHER_SET}.h5"),)  # --demo-starts: its recorded states
# baselines/study.py's pre-training recipe (its FINE_TUNE_LR and cloning), on the teacher's set, without its starts
TEACHER = dict(
    env_id="CataractIncisionHighPoly-v1",
    reward_mode=TECHNIQUE,
    bc=TEACHER_SET,
    observe_target=True,
    bc_steps=12_000,
    bc_learning_rate=1e-3,
    bc_log_std=-3.0,
    bc_coef=1.0,
    learning_rate=5e-5,
)
SETTINGS = {
    "low_poly": dict(env_id="CataractIncisionLowPoly-v1", reward_mode=PAPER),
    "low_poly_technique": dict(env_id="CataractIncisionLowPoly-v1", reward_mode=TECHNIQUE),
    "high_poly": dict(env_id="CataractIncisionHighPoly-v1", reward_mode=PAPER),
    "high_poly_technique": dict(env_id="CataractIncisionHighPoly-v1", reward_mode=TECHNIQUE),
    "high_poly_bc": dict(env_id="CataractIncisionHighPoly-v1", reward_mode=TECHNIQUE, bc=BC_SET),
    "high_poly_teacher": TEACHER,
    "high_poly_teacher_starts": dict(TEACHER, demo_starts=TEACHER_STARTS),
    "curriculum": dict(curriculum=True, curriculum_steps=100_000, reward_mode=TECHNIQUE),
    "high_poly_starts": dict(env_id="CataractIncisionHighPoly-v1", reward_mode=TECHNIQUE, demo_starts=TEACHER_STARTS),
    "curriculum_starts": dict(
        curriculum=True, curriculum_steps=100_000, reward_mode=TECHNIQUE, demo_starts=TEACHER_STARTS
    ),
}


def bc_demos(out: Path, name: str, observe_target: bool) -> str:
    """The bundled set ``name`` converted into state observations (with the target's one-hot if the run observes
    it), pd_ee_delta_pose actions and the technique reward (what ppo.py's --bc-demos takes), once per --out."""
    obs = "state+target" if observe_target else "state"
    converted = out / "demos" / f"{name}.{obs}.pd_ee_delta_pose.physx_cpu.h5"
    if not converted.exists():
        started = time.perf_counter()
        convert_set(
            REPO / "demos" / f"{name}.h5", "pd_ee_delta_pose", out / "demos", "state", TECHNIQUE, observe_target
        )
        print(f"converted {name} for cloning in {time.perf_counter() - started:.0f} s (not in the runs' times)")
    return str(converted)


# kind "eval": the policy's mean action on fixed seeds (first terminal event); "train": the episodes the sampled
# policy finished in one rollout while it trained.
FIELDS = (
    "setting",
    "obs_mode",
    "seed",
    "kind",
    "env_id",
    "step",
    "elapsed_s",
    "success_rate",
    "fail_rate",
    "timeout_rate",
)


def cpu_times() -> list[int] | None:
    """This machine's CPU time counters (Linux /proc/stat: user, nice, system, idle, iowait, irq, softirq, steal)."""
    try:
        return [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:9]]
    except (OSError, ValueError, IndexError):
        return None


def steal_share(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of CPU time the hypervisor gave to other machines between two readings (a shared host's load:
    the run's wall time stretches by about 1 / (1 - steal))."""
    if before is None or after is None or sum(after) == sum(before):
        return None
    return (after[7] - before[7]) / (sum(after) - sum(before))


def run(setting: str, obs_mode: str, seed: int, a: argparse.Namespace) -> list[dict]:
    args = ppo.Args(
        exp_name=f"learning_{setting}_{obs_mode}",
        seed=seed,
        runs_dir=str(a.out / "runs"),
        obs_mode=obs_mode,
        sensor_size=a.sensor_size,
        num_envs=a.workers,
        total_timesteps=a.steps or 10**9,  # else the wall-time budget ends the run
        max_train_minutes=a.setting_minutes.get(setting, a.minutes),
        eval_freq=a.eval_freq,
        num_eval_episodes=a.eval_episodes,
        final_eval_episodes=a.final_episodes,
        save_model=a.save_model,
        **{k: v for k, v in SETTINGS[setting].items() if k != "bc"},
    )
    if SETTINGS[setting].get("bc"):
        args.bc_demos = (bc_demos(a.out, SETTINGS[setting]["bc"], args.observe_target),)
    before = cpu_times()
    result = ppo.train(args)
    steal = steal_share(before, cpu_times())
    key = dict(setting=setting, obs_mode=obs_mode, seed=seed)
    rows = [dict(key, kind="eval", **_row(e)) for e in result.evaluations]
    final = dict(step=result.global_step, env_id=result.env_id, elapsed_s=None, summary=result.final)
    rows.append(dict(key, kind="eval", **_row(final), final=True, cpu_steal=steal))
    rows += [dict(key, kind="train", **{k: t[k] for k in FIELDS if k in t}) for t in result.training]
    return rows


def _row(evaluation: dict) -> dict:
    s = evaluation["summary"]
    return dict(
        env_id=evaluation["env_id"],
        step=evaluation["step"],
        elapsed_s=evaluation["elapsed_s"],
        success_rate=s["success_rate"],
        fail_rate=s["fail_rate"],
        timeout_rate=s["timeout_rate"],
    )


def first_hit(rows: list[dict], target: float) -> str:
    hit = next((r for r in rows if r["success_rate"] >= target), None)
    return (
        f"{hit['elapsed_s'] / 60:.1f} min, {hit['step'] / 1000:.0f}k steps ({hit['env_id']})" if hit else "not reached"
    )


def plot(rows: list[dict], path: Path) -> None:
    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(11, 6), sharey=True)
    runs = sorted({(r["setting"], r["obs_mode"], r["seed"]) for r in rows})
    settings = sorted({key[:2] for key in runs})  # one colour per setting, one marker per seed
    seeds = sorted({key[2] for key in runs})
    palette = plt.get_cmap("tab10" if len(settings) <= 10 else "tab20")  # distinct colours past ten settings
    for key in runs:
        colour, marker = palette(settings.index(key[:2])), "o^sDvP*X"[seeds.index(key[2]) % 8]
        for kind, style in (("eval", "-"), ("train", ":")):
            mine = [r for r in rows if (r["setting"], r["obs_mode"], r["seed"]) == key and r["kind"] == kind]
            mine = [r for r in mine if not r.get("final")]
            label = f"{key[0]} {key[1]} seed {key[2]}" if kind == "eval" else None  # the sampled curve: same colour
            steps, times = [r["step"] for r in mine], [r["elapsed_s"] / 60 for r in mine]
            success = [r["success_rate"] for r in mine]
            style_kw = dict(color=colour, marker=marker if kind == "eval" else None, markersize=3, label=label)
            by_step.plot(steps, success, style, **style_kw)
            by_time.plot(times, success, style, **style_kw)
    by_step.set_xlabel("env steps")
    by_time.set_xlabel("wall time (min)")
    by_step.set_ylabel("success rate")
    by_step.set_title("solid: evaluation, mean action; dotted: training, sampled actions (same colour)", fontsize=8)
    handles, labels = by_step.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=6)  # below the panels, not over the curves
    for ax in (by_step, by_time):
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    fig.tight_layout(rect=(0, 0.07 + 0.014 * math.ceil(len(labels) / 3), 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=["low_poly"], choices=list(SETTINGS))
    parser.add_argument("--obs-modes", nargs="+", default=["state"], choices=["state", "rgb"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1])
    parser.add_argument("--minutes", type=float, default=5.0, help="wall-time budget of each run")
    parser.add_argument(
        "--steps", type=int, help="env-step budget of each run as well (the first reached ends it): on a loaded host"
    )
    parser.add_argument(
        "--setting-minutes", nargs="*", default=[], metavar="SETTING=MIN", help="budgets of some settings' runs"
    )
    parser.add_argument("--eval-freq", type=int, default=8192, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=2, help="evaluation episodes per target sector")
    parser.add_argument("--final-episodes", type=int, default=5, help="final evaluation episodes per sector")
    parser.add_argument("--workers", type=int, default=2, help="CPU worker processes (1: one env in this process)")
    parser.add_argument("--sensor-size", type=int, default=64, help="camera size of the pixel runs")
    parser.add_argument("--target", type=float, default=0.95, help="success rate whose first time is reported")
    parser.add_argument("--out", type=Path, default=Path("runs/learning"))
    parser.add_argument(
        "--save-model", action="store_true", help="keep each run's checkpoints (under --out/runs), e.g. to adapt from"
    )
    parser.add_argument("--from-csv", type=Path, help="no runs: the plot and table of this learning.csv, into --out")
    a = parser.parse_args()
    if a.from_csv is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        return report(read_csv(a.from_csv), a.out, a.target)
    if a.minutes <= 0 or a.eval_freq < 1 or a.workers < 1 or (a.steps is not None and a.steps < 1):
        parser.error("--minutes must be positive, --steps, --eval-freq and --workers at least 1")
    budgets = {}
    for item in a.setting_minutes:
        name, _, value = item.partition("=")
        try:
            minutes = float(value)
        except ValueError:
            minutes = -1.0
        if name not in SETTINGS or not minutes > 0:
            parser.error(
                f"--setting-minutes {item!r}: give SETTING=MINUTES, a setting of {list(SETTINGS)}, minutes > 0"
            )
        budgets[name] = minutes
    a.setting_minutes = budgets
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for setting in a.settings:
        for obs_mode in a.obs_modes:
            for seed in a.seeds:
                rows += run(setting, obs_mode, seed, a)
                with atomic_path(a.out / "learning.csv") as tmp, open(tmp, "w", newline="") as f:  # after every run
                    w = csv.DictWriter(f, fieldnames=FIELDS + ("final", "cpu_steal"), extrasaction="ignore")
                    w.writeheader()
                    w.writerows(rows)
    report(rows, a.out, a.target)


def read_csv(path: Path) -> list[dict]:
    """The rows of a learning.csv, typed again."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["seed"], r["step"] = int(r["seed"]), int(r["step"])
        for key in ("elapsed_s", "success_rate", "fail_rate", "timeout_rate", "cpu_steal"):
            r[key] = float(r[key]) if r.get(key) not in ("", "None", None) else None
        r["final"] = r.get("final") == "True"
    return rows


def report(rows: list[dict], out: Path, target: float) -> None:
    """learning.png, and the table per run (printed and as learning.md)."""
    plot(rows, out / "learning.png")
    lines = [
        f"| setting | obs | seed | env steps | wall min | best eval | final eval | sampled, last 10 rollouts | "
        f"first eval >= {target} | first sampled rollout >= {target} | CPU steal |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key in sorted({(r["setting"], r["obs_mode"], r["seed"]) for r in rows}):
        mine = [r for r in rows if (r["setting"], r["obs_mode"], r["seed"]) == key]
        evals = [r for r in mine if r["kind"] == "eval" and not r.get("final")]
        final = [r for r in mine if r.get("final")][0]
        train = [r for r in mine if r["kind"] == "train"]
        # The sampled policy's success over its last ten rollouts: one rollout holds only a few episodes.
        late = float(np.mean([r["success_rate"] for r in train[-10:]])) if train else float("nan")
        best = max((r["success_rate"] for r in evals), default=float("nan"))
        minutes = max((r["elapsed_s"] for r in mine if r["elapsed_s"] is not None), default=0.0) / 60
        cells = [*key, f"{final['step'] / 1000:.0f}k", f"{minutes:.1f}", f"{best:.2f}"]
        cells += [f"{final['success_rate']:.2f} (fail {final['fail_rate']:.2f})", f"{late:.2f}"]
        steal = final.get("cpu_steal")
        cells += [first_hit(evals, target), first_hit(train, target), "-" if steal is None else f"{steal:.2f}"]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    table = "\n".join(lines) + "\n"
    with atomic_path(out / "learning.md") as tmp:
        tmp.write_text(table)
    print(table)
    print(f"wrote {out / 'learning.png'} and {out / 'learning.md'}")


if __name__ == "__main__":
    main()
