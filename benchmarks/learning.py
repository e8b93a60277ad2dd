"""Learning speed of the PPO baseline: evaluation success against env steps and wall time, per setting and seed.

    python benchmarks/learning.py [--settings low_poly high_poly curriculum] [--obs-modes state] [--seeds 1 2]
        [--minutes 5] [--eval-freq 8192] [--out runs/learning]

Each run is ``baselines/ppo.py`` (its ``train``, in this process) with its defaults, stopped after ``--minutes`` of
wall time (evaluations included), evaluating every ``--eval-freq`` env steps: deterministic episodes per target
sector, success counted at the first terminal event. Settings:

- ``low_poly``: ``CataractIncisionLowPoly-v1`` from scratch;
- ``high_poly``: ``CataractIncisionHighPoly-v1`` from scratch;
- ``curriculum``: low poly until its evaluation success reaches 0.8, then high poly (``--curriculum``).

``--obs-modes rgb`` runs the pixel variant (at ``--sensor-size``). Writes ``learning.csv`` (one row per evaluation:
setting, obs mode, seed, env id, env steps, wall seconds, success, fail and timeout rates) and ``learning.png``
(success against env steps and against wall time) into ``--out``, and prints, per run, the first wall time and
env step at which evaluation success reached ``--target``. Run it on an otherwise idle machine: it measures time.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "baselines"))
import ppo  # noqa: E402

SETTINGS = {
    "low_poly": dict(env_id="CataractIncisionLowPoly-v1"),
    "high_poly": dict(env_id="CataractIncisionHighPoly-v1"),
    "curriculum": dict(curriculum=True),
}
FIELDS = ("setting", "obs_mode", "seed", "env_id", "step", "elapsed_s", "success_rate", "fail_rate", "timeout_rate")


def run(setting: str, obs_mode: str, seed: int, a: argparse.Namespace) -> list[dict]:
    args = ppo.Args(
        exp_name=f"learning_{setting}_{obs_mode}",
        seed=seed,
        runs_dir=str(a.out / "runs"),
        obs_mode=obs_mode,
        sensor_size=a.sensor_size,
        num_envs=a.workers,
        total_timesteps=10**9,  # the wall-time budget ends the run
        max_train_minutes=a.minutes,
        eval_freq=a.eval_freq,
        num_eval_episodes=a.eval_episodes,
        final_eval_episodes=a.final_episodes,
        save_model=False,
        **SETTINGS[setting],
    )
    result = ppo.train(args)
    rows = [dict(setting=setting, obs_mode=obs_mode, seed=seed, **_row(e)) for e in result.evaluations]
    final = dict(step=result.global_step, env_id=result.env_id, elapsed_s=None, summary=result.final)
    rows.append(dict(setting=setting, obs_mode=obs_mode, seed=seed, **_row(final), final=True))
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


def plot(rows: list[dict], path: Path) -> None:
    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    runs = sorted({(r["setting"], r["obs_mode"], r["seed"]) for r in rows})
    for key in runs:
        mine = [r for r in rows if (r["setting"], r["obs_mode"], r["seed"]) == key and not r.get("final")]
        label = f"{key[0]} {key[1]} seed {key[2]}"
        by_step.plot([r["step"] for r in mine], [r["success_rate"] for r in mine], marker=".", label=label)
        by_time.plot([r["elapsed_s"] / 60 for r in mine], [r["success_rate"] for r in mine], marker=".", label=label)
    by_step.set_xlabel("env steps")
    by_time.set_xlabel("wall time (min)")
    by_step.set_ylabel("evaluation success (first terminal event)")
    by_time.legend(fontsize=7)
    for ax in (by_step, by_time):
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=["low_poly"], choices=list(SETTINGS))
    parser.add_argument("--obs-modes", nargs="+", default=["state"], choices=["state", "rgb"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1])
    parser.add_argument("--minutes", type=float, default=5.0, help="wall-time budget of each run")
    parser.add_argument("--eval-freq", type=int, default=8192, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=2, help="evaluation episodes per target sector")
    parser.add_argument("--final-episodes", type=int, default=5, help="final evaluation episodes per sector")
    parser.add_argument("--workers", type=int, default=2, help="CPU worker processes")
    parser.add_argument("--sensor-size", type=int, default=64, help="camera size of the pixel runs")
    parser.add_argument("--target", type=float, default=0.95, help="success rate whose first time is reported")
    parser.add_argument("--out", type=Path, default=Path("runs/learning"))
    a = parser.parse_args()
    if a.minutes <= 0 or a.eval_freq < 1 or a.workers < 1:
        parser.error("--minutes must be positive, --eval-freq and --workers at least 1")
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for setting in a.settings:
        for obs_mode in a.obs_modes:
            for seed in a.seeds:
                rows += run(setting, obs_mode, seed, a)
                with open(a.out / "learning.csv", "w", newline="") as f:  # after every run: a partial table
                    w = csv.DictWriter(f, fieldnames=FIELDS + ("final",), extrasaction="ignore")
                    w.writeheader()
                    w.writerows(rows)
    plot(rows, a.out / "learning.png")
    print(f"\n{'setting':12s} {'obs':6s} {'seed':>4s} {'evals':>5s} {'best':>6s} {'final':>6s}  first >= {a.target}")
    for key in sorted({(r["setting"], r["obs_mode"], r["seed"]) for r in rows}):
        mine = [r for r in rows if (r["setting"], r["obs_mode"], r["seed"]) == key]
        evals = [r for r in mine if not r.get("final")]
        final = [r for r in mine if r.get("final")][0]
        hit = next((r for r in evals if r["success_rate"] >= a.target), None)
        when = f"{hit['elapsed_s'] / 60:.1f} min, {hit['step']} steps ({hit['env_id']})" if hit else "not reached"
        best = max((r["success_rate"] for r in evals), default=float("nan"))
        print(f"{key[0]:12s} {key[1]:6s} {key[2]:4d} {len(evals):5d} {best:6.2f} {final['success_rate']:6.2f}  {when}")
    print(f"wrote {a.out / 'learning.csv'} and {a.out / 'learning.png'}")


if __name__ == "__main__":
    main()
