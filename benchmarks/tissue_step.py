"""Cost of the voxel tissue model of CataractIncision-v1: memory, grid build time, and time per env step.

    MANI_SKILL_CATARACT_CACHE=/tmp/msc_cache python benchmarks/tissue_step.py [--sizes-mm 0.1 0.05 0.02 0.01] [--rounds 15] [--torch-threads 1] [--backend numba]

For each voxel size it reports:

- memory: the per-environment cut state (``TissueModel.removed``, one bit per tissue voxel) and the grid's
  static runs shared by all environments (``VoxelGrid.static_bytes``), and the number of tissue voxels;
- the grid's build time (``grid_for_eye``), and whether it came from the cache (``$MANI_SKILL_CATARACT_CACHE``
  or ~/.cache/mani_skill_cataract): a first build at 0.01 mm takes minutes, a cached one under a second;
- env.step throughput during a realistic incision, as a ratio to the same env with the model off
  (``CataractScene-v1``), measured in the same run: obs_mode="state", render_backend="none", reward_mode="none",
  control_mode="pd_ee_delta_pose", one env. The tip starts 0.3 mm outside the temporal limbus, blade pointing
  at the axis and pitched 25 deg, and moves along the blade at full speed (0.2 mm/step) for ``--cut-steps``
  steps (through the cornea), then back out as many steps. Only env.step calls are timed;
- the same for an approach: the tool ``--approach-mm`` further back along the blade's line, moving towards the
  eye without reaching the grid's box (the model's fast path, which looks nothing up; the "written" column
  counts the steps that did not take it);
- the model's own time per step (``TissueModel.step``, timed by wrapping the env's model's method), in ms, and
  as a share of the model-off step ("model share": 0.10 = the model's step adds 10 %). The env-step ratio also
  includes what the task computes from the model (wound measures, technique rules, info), which
  benchmarks/env_step.py measures as part of the complete task.

Shared machines are noisy, so the environments are stepped in turns, round after round (the order rotates),
and each ratio is the median over rounds of the per-round ratio of mean step times (model on / model off,
so 1.10 = the model adds 10 %). On the CPU the model's step is compiled (``TissueModel(..., backend="numba")``,
the default there); ``--backend numpy`` or ``torch`` measures the batched step instead (the one CUDA runs). The
task's own per-step work is many small torch ops: on a busy machine torch's intra-op threads can stall on each
other and multiply its time; ``--torch-threads 1`` shows the cost without that (the threads in use are
printed). Goals: at the default 0.05 mm the model adds at most 10 % to a
state-obs step; at 0.01 mm a model step costs at most 2 ms for one environment.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.paths import cache_dir
from mani_skill_cataract.tissue.arrays import BACKENDS
from mani_skill_cataract.tissue.model import TissueModel
from mani_skill_cataract.tissue.store import grid_for_eye

ENV_ID = "CataractIncision-v1"
TILT = 0.44  # rad: the blade's plane about 25 deg from the iris plane
INTO = np.array([-math.cos(TILT), 0.0, -math.sin(TILT), 0.0, 0.0, 0.0], dtype=np.float32)  # along the blade
GOAL_SHARE_DEFAULT = 0.10  # at 0.05 mm: the model's step time / the step time without it
GOAL_MS_FINEST = 2.0  # at 0.01 mm: ms per model step, one env


def start_pose(env, back_m: float = 0.0) -> torch.Tensor:
    """qpos with the tip 0.3 mm outside the temporal limbus (then ``back_m`` further back along the blade)."""
    u = env.unwrapped
    g = u.eye.geometry
    x = float(g.r_l[0]) + 0.3e-3
    z = float(g.z_ca[0] + torch.sqrt(g.R_a**2 - (g.r_l[0] - 0.5e-3) ** 2)) + 0.3e-3
    x += back_m * math.cos(TILT)
    z += back_m * math.sin(TILT)
    return torch.tensor([[x, 0.0, z, math.pi, TILT, 0.0]])


class Timed:
    """Wraps an env's ``tissue.step`` (an instance attribute shadows the method) to time each call, and counts
    the steps that wrote any state (the others took the fast path, which looks nothing up)."""

    def __init__(self, model):
        self.model, self.inner, self.times = model, model.step, []
        self.written = 0
        model.step = self

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.inner(*args, **kwargs)
        self.times.append(time.perf_counter() - t0)
        self.written += self.model._step_written
        return out


def run_steps(env, action: np.ndarray, n: int) -> float:
    """Seconds for n env.step calls (only the steps are timed)."""
    total = 0.0
    for _ in range(n):
        t0 = time.perf_counter()
        env.step(action)
        total += time.perf_counter() - t0
    return total


def episode(env, timed: Timed | None, args) -> dict:
    """One round for one env: approach (fast path), then incision in and out. Mean seconds per step."""
    u = env.unwrapped
    out = {}
    env.reset(seed=0)
    u.agent.robot.set_qpos(start_pose(env, args.approach_mm * 1e-3))
    if timed:
        timed.times.clear()
        timed.written = 0
    out["approach_s"] = run_steps(env, INTO, args.approach_steps) / args.approach_steps
    if timed:
        out["approach_model_s"] = sum(timed.times) / len(timed.times)
        out["approach_written"] = timed.written
        timed.times.clear()
    env.reset(seed=0)
    u.agent.robot.set_qpos(start_pose(env))
    t = run_steps(env, INTO, args.cut_steps) + run_steps(env, -INTO, args.cut_steps)
    out["cut_s"] = t / (2 * args.cut_steps)
    if timed:
        out["cut_model_s"] = sum(timed.times) / len(timed.times)
        out["cut_model_max_s"] = max(timed.times)
        m = timed.model
        out["cut_voxels"] = int(m.cut_count.sum())
        out["torn_voxels"] = int(m.torn_count.sum())
    return out


def mb(n: int) -> str:
    return f"{n / 2**20:.2f} MB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes-mm", nargs="+", type=float, default=[0.1, 0.05, 0.02, 0.01])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--cut-steps", type=int, default=12, help="steps in along the blade (then as many out)")
    parser.add_argument("--approach-steps", type=int, default=12)
    parser.add_argument("--approach-mm", type=float, default=6.0, help="approach start, behind the incision start")
    parser.add_argument("--control-mode", default="pd_ee_delta_pose")
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=None,
        help="torch.set_num_threads (default: torch's own); 1 avoids thread stalls on a busy machine",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="numba",
        help="the tissue model's step: compiled (the CPU's default) or batched NumPy / torch",
    )
    args = parser.parse_args()
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)

    # reward_mode "none" for both: the scene alone has no reward, and the reward is not the model's cost.
    def make(h):
        return gym.make(
            "CataractScene-v1" if h is None else ENV_ID,
            obs_mode="state",
            render_backend="none",
            reward_mode="none",
            control_mode=args.control_mode,
            **({} if h is None else dict(voxel_size_m=h)),
        )

    print(
        f"{ENV_ID} tissue model, 1 env, CPU sim, obs state, render_backend none, control {args.control_mode}, "
        f"torch threads {torch.get_num_threads()}, model step {args.backend}"
    )
    print(f"grid cache: {cache_dir()}")

    # 1. Grids: build (or load) each one first, before any timing, so a build does not disturb the rounds.
    params = EyeParams.from_overrides({})
    grids_dir = cache_dir() / "grids"
    build = {}
    for mm in args.sizes_mm:
        before = set(grids_dir.glob("*.pt")) if grids_dir.is_dir() else set()
        t0 = time.perf_counter()
        grid = grid_for_eye(params, mm * 1e-3)
        seconds = time.perf_counter() - t0
        cached = set(grids_dir.glob("*.pt")) == before
        build[mm] = dict(
            seconds=seconds,
            cached=cached,
            voxels=grid.num_voxels,
            static=grid.static_bytes,
            runs=len(grid.run_key),
            shape=grid.shape,
        )
        print(
            f"  grid {mm:g} mm: {'loaded from cache' if cached else 'built'} in {seconds:.1f} s, "
            f"{grid.num_voxels / 1e6:.2f}M voxels, {len(grid.run_key) / 1e6:.2f}M runs, shape {grid.shape}",
            flush=True,
        )
        del grid

    # 2. Envs: the model off, and one per size (their grids now come from the cache).
    envs, timers = {"off": make(None)}, {}
    for mm in args.sizes_mm:
        t0 = time.perf_counter()
        envs[mm] = make(mm * 1e-3)
        envs[mm].reset(seed=0)
        build[mm]["env_s"] = time.perf_counter() - t0
        u = envs[mm].unwrapped
        if args.backend != u.tissue.backend:  # the same model with another step (its state is still clear)
            u.tissue = TissueModel(
                u.tissue.grid, u.agent.blade, u.num_envs, u.device, u.elastic_limit_m, backend=args.backend
            )
        model = u.tissue
        build[mm]["state"] = model.removed.numel() * model.removed.element_size()
        timers[mm] = Timed(model)
    for name, env in envs.items():  # warm-up
        episode(env, timers.get(name), argparse.Namespace(**{**vars(args), "cut_steps": 2, "approach_steps": 2}))

    names = list(envs)
    results = {name: [] for name in names}
    print(
        f"{len(names)} envs x {args.rounds} rounds: {args.approach_steps} approach + 2 x {args.cut_steps} incision steps",
        flush=True,
    )
    for r in range(args.rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            results[name].append(episode(envs[name], timers.get(name), args))

    off = results["off"]
    print("\nmemory and build")
    print(
        f"  {'voxel':>7s} {'tissue voxels':>14s} {'cut state/env':>14s} {'grid static':>12s} {'grid build':>11s} {'cached':>7s} {'env make':>9s}"
    )
    for mm in args.sizes_mm:
        b = build[mm]
        print(
            f"  {mm:5g}mm {b['voxels'] / 1e6:13.2f}M {mb(b['state']):>14s} {mb(b['static']):>12s} "
            f"{b['seconds']:10.1f}s {'yes' if b['cached'] else 'no':>7s} {b['env_s']:8.1f}s"
        )

    def ratio(rows, key):
        return statistics.median(row[key] / o[key] for row, o in zip(rows, off))

    def med(rows, key, scale=1.0):
        return statistics.median(row[key] for row in rows) * scale

    print("\nenv.step, model off vs on (medians over rounds; time ratio = step time on / off)")
    print(
        f"  {'':7s} {'---------------- incision ----------------':>52s} {'-------------- approach (fast path) -----------':>48s}"
    )
    print(
        f"  {'voxel':>7s} {'steps/s':>8s} {'time ratio':>11s} {'model ms':>9s} {'share':>6s} {'max ms':>7s} {'cut':>9s} {'torn':>5s} "
        f"{'steps/s':>9s} {'time ratio':>11s} {'model ms':>9s} {'written':>8s}"
    )
    print(
        f"  {'off':>7s} {1 / med(off, 'cut_s'):8.1f} {'':>11s} {'':>9s} {'':>6s} {'':>7s} {'':>9s} {'':>5s} {1 / med(off, 'approach_s'):9.1f}"
    )
    summary = {}
    for mm in args.sizes_mm:
        rows = results[mm]
        share = statistics.median(row["cut_model_s"] / o["cut_s"] for row, o in zip(rows, off))
        summary[mm] = dict(ratio=ratio(rows, "cut_s"), model_ms=med(rows, "cut_model_s", 1e3), share=share)
        print(
            f"  {mm:5g}mm {1 / med(rows, 'cut_s'):8.1f} {summary[mm]['ratio']:11.3f} {summary[mm]['model_ms']:9.3f} {share:6.3f} "
            f"{med(rows, 'cut_model_max_s', 1e3):7.2f} {rows[-1]['cut_voxels']:9d} {rows[-1]['torn_voxels']:5d} "
            f"{1 / med(rows, 'approach_s'):9.1f} {ratio(rows, 'approach_s'):11.3f} {med(rows, 'approach_model_s', 1e3):9.4f} "
            f"{max(row['approach_written'] for row in rows):8d}"
        )
    print("  (share: model ms / the model-off step; time ratio: the env step, task measures included, on / off;")
    print("   cut/torn: voxels removed over one incision; max ms: median over rounds of the slowest model step;")
    print("   written: approach steps that wrote state (looked voxels up), 0 = the fast path every step)")

    print("\ngoals")
    for mm, label, met, value in (
        (
            0.05,
            f"at 0.05 mm the model adds <= {GOAL_SHARE_DEFAULT:.0%} to a state-obs step",
            lambda s: s["share"] <= GOAL_SHARE_DEFAULT,
            lambda s: f"adds {s['share']:+.1%}; with the task's measures the step takes x{s['ratio']:.2f}",
        ),
        (
            0.01,
            f"at 0.01 mm a model step costs <= {GOAL_MS_FINEST:g} ms (1 env)",
            lambda s: s["model_ms"] <= GOAL_MS_FINEST,
            lambda s: f"{s['model_ms']:.2f} ms",
        ),
    ):
        s = summary.get(mm)
        verdict = (
            "not measured (size not in --sizes-mm)" if s is None else f"{'MET' if met(s) else 'NOT MET'} ({value(s)})"
        )
        print(f"  {label}: {verdict}")
    for env in envs.values():
        env.close()


if __name__ == "__main__":
    main()
