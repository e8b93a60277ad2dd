"""How well the task tolerates a real hand: the reference surgeon's success against tremor, and behaviour cloning.

    python benchmarks/robustness.py                       # the full table (about 15 minutes on 2 cores)
    python benchmarks/robustness.py --episodes 4 --amplitudes-um 0 40 --no-bc     # a quick look

1. Tremor: the reference surgeon (:mod:`mani_skill_cataract.surgeons.reference`) with a hand tremor of its own, a
   zero-mean displacement of the tool from its plan drawn afresh every step, of ``A`` um per axis and ``A / 100``
   degrees per axis of rotation about the tip (0.1 deg per 10 um), while the edge is in the eye ("tissue") or in
   every phase ("every"), per stage. Goals: >= 90 % success at 40 um, >= 50 % at 80 um (high poly).
2. Behaviour cloning: an MLP fitted (mean squared error) to ``--bc-demos`` reference-surgeon episodes of the
   high-poly stage (state observations, ``pd_ee_delta_pose``), then run for ``--bc-episodes`` episodes of new
   seeds. Goal: >= 50 % success.

Each row: successes out of episodes and the reasons of the rest (technique flags, ``fail`` for wrong tissue or a
terminal complication, ``timeout``). The figure to read is the success rate; the 0 um row is the baseline of the
same run. Writes ``runs/robustness/robustness.csv``.
"""

from __future__ import annotations

import csv
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import gymnasium as gym
import torch
import tyro

import mani_skill_cataract  # noqa: F401  (registers the env)
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS
from mani_skill_cataract.surgeons.reference import CONTROL_MODE, ENV_ID, ReferenceSurgeon, SurgeonParams, run_episode


@dataclass
class Args:
    amplitudes_um: list[float] = field(default_factory=lambda: [0.0, 10.0, 20.0, 40.0, 80.0])
    """tremor standard deviations per axis (um); the rotation's is a hundredth of it in degrees"""
    modes: list[Literal["tissue", "every"]] = field(default_factory=lambda: ["tissue", "every"])
    """tremble while the edge is in the eye, or in every phase"""
    stages: list[Literal["low_poly", "high_poly"]] = field(default_factory=lambda: ["low_poly", "high_poly"])
    episodes: int = 20
    """episodes per cell (reset seeds seed, seed + 1, ...)"""
    seed: int = 0
    target_sector: int = 1
    """the sector aimed at (1: Right 2, the temporal one)"""
    voxel_size_m: float = 0.05e-3
    bc: bool = True
    """also measure behaviour cloning"""
    bc_demos: int = 50
    bc_episodes: int = 30
    bc_epochs: int = 300
    out: Path = Path("runs/robustness")


def make_env(args: Args, stage: str):
    return gym.make(
        ENV_ID,
        stage=stage,
        obs_mode="state",
        render_backend="none",
        control_mode=CONTROL_MODE,
        target_sector=args.target_sector,
        voxel_size_m=args.voxel_size_m,
    )


def outcome(info: dict, truncated: bool) -> str:
    """'success', or the reason an episode fell short."""
    if bool(info["success"]):
        return "success"
    flags = [f for f in TECHNIQUE_FLAGS if bool(info[f"technique_{f}"])]
    if bool(info["fail"]):
        return "fail" + (f" ({', '.join(flags)})" if flags else " (wrong tissue)")
    # Neither success nor failure: the time limit, or (the surgeon holding still after a flag) not ended.
    return ", ".join(flags) if flags else ("timeout" if truncated else "not ended")


def tremor_rows(args: Args) -> list[dict]:
    rows = []
    for stage in args.stages:
        env = make_env(args, stage)
        for mode in args.modes:
            for amp in args.amplitudes_um:
                if amp == 0 and mode != args.modes[0]:
                    continue  # no tremor is the same in every mode
                reasons, t0 = Counter(), time.perf_counter()
                for i in range(args.episodes):
                    seed = args.seed + i
                    params = SurgeonParams(
                        tremor_m=amp * 1e-6,
                        tremor_rad=math.radians(amp / 100),
                        tremor_everywhere=mode == "every",
                        seed=seed,
                    )
                    r = run_episode(env, seed=seed, params=params)
                    reasons[outcome(r["info"], bool(r["truncated"][0]))] += 1
                rows.append(
                    dict(
                        test="tremor",
                        stage=stage,
                        mode=mode if amp else "-",
                        amplitude_um=amp,
                        successes=reasons.pop("success", 0),
                        episodes=args.episodes,
                        reasons="; ".join(f"{k} {v}" for k, v in reasons.most_common()),
                        seconds=round(time.perf_counter() - t0, 1),
                    )
                )
                print(format_row(rows[-1]), flush=True)
        env.close()
    return rows


def state_obs(obs) -> torch.Tensor:
    return torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)


def bc_row(args: Args) -> dict:
    """Fit an MLP to reference-surgeon episodes of the high-poly stage, then run it on new seeds."""
    env = make_env(args, "high_poly")
    u = env.unwrapped
    t0 = time.perf_counter()
    obs_list, act_list = [], []
    for i in range(args.bc_demos):
        obs, info = env.reset(seed=args.seed + 10_000 + i)
        surgeon = ReferenceSurgeon(env, SurgeonParams(seed=i))
        surgeon.reset(args.seed + 10_000 + i, info)
        for _ in range(u.spec.max_episode_steps or 200):
            action = surgeon.act()
            if bool(surgeon.done.all()):
                break
            obs_list.append(state_obs(obs))
            act_list.append(action.reshape(1, -1).float())
            obs, _, term, trunc, info = env.step(action)
            if bool(term | trunc):
                break
    x, y = torch.cat(obs_list), torch.cat(act_list)
    mean, std = x.mean(0), x.std(0).clamp(min=1e-6)
    torch.manual_seed(args.seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, y.shape[1]),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    xn = (x - mean) / std
    for _ in range(args.bc_epochs):
        for idx in torch.randperm(len(xn)).split(256):
            loss = torch.nn.functional.mse_loss(net(xn[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    reasons = Counter()
    for i in range(args.bc_episodes):
        obs, info = env.reset(seed=args.seed + 20_000 + i)
        truncated = False
        for _ in range(u.spec.max_episode_steps or 200):
            with torch.no_grad():
                action = net((state_obs(obs) - mean) / std).clamp(-1, 1)
            obs, _, term, trunc, info = env.step(action)
            truncated = bool(trunc)
            if bool(term | trunc):
                break
        reasons[outcome(info, truncated)] += 1
    env.close()
    row = dict(
        test=f"bc ({args.bc_demos} demos, {len(x)} transitions, loss {float(loss):.1e})",
        stage="high_poly",
        mode="-",
        amplitude_um=0.0,
        successes=reasons.pop("success", 0),
        episodes=args.bc_episodes,
        reasons="; ".join(f"{k} {v}" for k, v in reasons.most_common()),
        seconds=round(time.perf_counter() - t0, 1),
    )
    print(format_row(row), flush=True)
    return row


def format_row(row: dict) -> str:
    return (
        f"{row['test']:<10} {row['stage']:<9} {row['mode']:<6} {row['amplitude_um']:>5.0f} um  "
        f"{row['successes']:>3}/{row['episodes']:<3} ({row['successes'] / row['episodes']:.2f})  "
        f"{row['seconds']:>6.1f} s  {row['reasons']}"
    )


def main(args: Args) -> None:
    if args.episodes < 1 or args.bc_demos < 1 or args.bc_episodes < 1:
        raise ValueError(
            f"episodes ({args.episodes}), bc_demos ({args.bc_demos}) and bc_episodes ({args.bc_episodes}) must be >= 1"
        )
    rows = tremor_rows(args)
    if args.bc:
        rows.append(bc_row(args))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "robustness.csv"
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)  # atomic: a stopped run leaves the last complete table
    print(f"wrote {path}")


if __name__ == "__main__":
    main(tyro.cli(Args))
