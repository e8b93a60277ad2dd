"""Why the tissue step alone has a second array backend: the cost of small array calls in NumPy and in torch.

    python benchmarks/array_backends.py [--rounds 15] [--episodes 2]

Two measurements, each printed as a ratio against NumPy measured in the same run:

1. **Per call.** Eight operations of the kind the tissue model's batched step is made of (elementwise
   arithmetic, a comparison and mask, a gather, a where, a reduction over a small axis, a small matrix product, a
   scatter-add, a sort) on arrays of the step's sizes (one env: about a hundred points), called directly in NumPy
   and in torch on the CPU, and, where ``array-api-compat`` is installed (it is not a dependency:
   ``pip install array-api-compat``), through its NumPy and torch namespaces, the maintained wrapper that gives
   the two one namespace. It has no scatter operation, so its scatter row uses the backend's own.
2. **Per tissue step.** The poses of reference-surgeon episodes of ``CataractIncision-v1`` (low and high poly, the
   blade cutting whole incisions) replayed through :class:`~mani_skill_cataract.tissue.model.TissueModel` on each
   of its backends (``numba``: compiled, the CPU's default; ``numpy``: the batched step on NumPy views; ``torch``:
   the batched step CUDA runs), one env, at the default 0.05 mm voxels. Only ``TissueModel.step`` is timed.

Rounds interleave the variants (the order rotates) and each figure is the median over rounds, since this
machine is shared and noisy. Torch runs single-threaded, as the tissue step does on the CPU.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.surgeons import ReferenceSurgeon
from mani_skill_cataract.surgeons.reference import CONTROL_MODE
from mani_skill_cataract.tissue.arrays import BACKENDS, NumpyOps, TorchOps
from mani_skill_cataract.tissue.model import TissueModel

POINTS = 96  # one env's swept edge points in a step, about


def op_suite(xp, ops, rng: np.random.Generator) -> list[tuple[str, callable]]:
    """The operations, as closures over arrays of namespace ``xp`` with the project's ``ops`` for scatter."""
    as_array = (lambda a: xp.asarray(a)) if xp is not torch else torch.from_numpy
    a, b = as_array(rng.random((POINTS, 3))), as_array(rng.random((POINTS, 3)))
    m = as_array(rng.random((3, 3)))
    idx = as_array(rng.integers(0, POINTS, POINTS))
    flat = as_array(np.zeros(POINTS))
    v = as_array(rng.random(POINTS))
    where = torch.where if xp is torch else xp.where
    sort = torch.sort if xp is torch else xp.sort
    return [
        ("a * b + a", lambda: a * b + a),
        ("(a > 0.5) & (b < 0.5)", lambda: (a > 0.5) & (b < 0.5)),
        ("gather a[idx]", lambda: a[idx]),
        ("where", lambda: where(a > 0.5, a, b)),
        ("sum over axis 1", lambda: (a * b).sum(1) if xp is torch else xp.sum(a * b, axis=1)),
        ("(N,3) @ (3,3)", lambda: a @ m),
        ("scatter-add", lambda: ops.index_add(flat, idx, v)),
        ("sort", lambda: sort(v)),
    ]


def namespaces() -> dict[str, tuple]:
    """Name -> (namespace, the project's ops for its arrays)."""
    out = {"numpy": (np, NumpyOps), "torch": (torch, TorchOps)}
    if importlib.util.find_spec("array_api_compat") is not None:
        import array_api_compat.numpy as compat_np
        import array_api_compat.torch as compat_torch

        out["array-api-compat numpy"] = (compat_np, NumpyOps)
        out["array-api-compat torch"] = (compat_torch, TorchOps)
    return out


def time_call(f, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n


def per_call(rounds: int, calls: int) -> None:
    spaces = namespaces()
    suites = {name: op_suite(xp, ops, np.random.default_rng(0)) for name, (xp, ops) in spaces.items()}
    times = {name: [[] for _ in suites[name]] for name in suites}
    names = list(suites)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            for i, (_, f) in enumerate(suites[name]):
                times[name][i].append(time_call(f, calls))
    med = {name: [statistics.median(t) * 1e6 for t in times[name]] for name in names}
    print("\n1. Per call (us, median over rounds; ratio = mean over the ops / NumPy's)")
    print(f"{'op':24s}" + "".join(f"{n:>24s}" for n in names))
    for i, (op, _) in enumerate(suites["numpy"]):
        print(f"{op:24s}" + "".join(f"{med[n][i]:24.2f}" for n in names))
    base = statistics.mean(med["numpy"])
    print(f"{'mean':24s}" + "".join(f"{statistics.mean(med[n]):24.2f}" for n in names))
    print(f"{'ratio to numpy':24s}" + "".join(f"{statistics.mean(med[n]) / base:24.2f}" for n in names))
    if len(names) == 2:
        print("(array-api-compat is not installed: pip install array-api-compat to include it)")


def surgeon_poses(stage: str, episodes: int) -> tuple[list, object, object]:
    """The (before, after) tip poses of reference-surgeon episodes, and the env's grid and blade."""
    env = gym.make(
        "CataractIncision-v1", stage=stage, obs_mode="state", render_backend="none", control_mode=CONTROL_MODE
    )
    u = env.unwrapped
    poses = []
    for ep in range(episodes):
        env.reset(seed=ep)
        surgeon = ReferenceSurgeon(u)
        while True:
            before = u.agent.tcp_raw_pose.clone()
            _, _, terminated, truncated, _ = env.step(surgeon.act())
            poses.append((before.double(), u.agent.tcp_raw_pose.clone().double()))
            if bool(terminated.any() or truncated.any()):
                break
    grid, blade = u.tissue.grid, u.agent.blade
    env.close()
    return poses, grid, blade


def per_step(rounds: int, episodes: int) -> None:
    print("\n2. Per tissue step on reference-surgeon episodes (ms, median over rounds; ratio to numba)")
    print(
        f"{'stage':12s}{'steps':>8s}"
        + "".join(f"{b:>12s}" for b in BACKENDS)
        + "".join(f"{b + '/numba':>14s}" for b in BACKENDS[1:])
    )
    for stage in ("low_poly", "high_poly"):
        poses, grid, blade = surgeon_poses(stage, episodes)
        models = {b: TissueModel(grid, blade, 1, backend=b) for b in BACKENDS}
        for m in models.values():  # compile and warm up
            m.step(*poses[0])
        times = {b: [] for b in BACKENDS}
        for r in range(rounds):
            order = BACKENDS[r % 3 :] + BACKENDS[: r % 3]
            for b in order:
                m = models[b]
                m.reset(torch.arange(1))
                t0 = time.perf_counter()
                for before, after in poses:
                    m.step(before, after)
                times[b].append((time.perf_counter() - t0) / len(poses))
        med = {b: statistics.median(times[b]) * 1e3 for b in BACKENDS}
        print(
            f"{stage:12s}{len(poses):8d}"
            + "".join(f"{med[b]:12.3f}" for b in BACKENDS)
            + "".join(f"{med[b] / med['numba']:14.2f}" for b in BACKENDS[1:])
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=15, help="interleaved rounds; figures are medians over them")
    parser.add_argument("--calls", type=int, default=2000, help="calls of each op per round")
    parser.add_argument("--episodes", type=int, default=2, help="reference-surgeon episodes per stage")
    args = parser.parse_args()
    for name, value in vars(args).items():
        if value < 1:
            parser.error(f"--{name} must be at least 1, got {value}")
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, numpy {np.__version__}, torch threads {torch.get_num_threads()}")
    per_call(args.rounds, args.calls)
    per_step(args.rounds, args.episodes)


if __name__ == "__main__":
    main()
