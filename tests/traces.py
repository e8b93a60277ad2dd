"""Recorded traces of the task, so that a change of the code's shape can be shown not to change its behaviour.

    python tests/traces.py          # (re)record tests/data/traces/*.npz from the current code

Each case is one seeded episode of ``CataractIncision-v1`` (state obs): the reference surgeon in both stages, a
random-action episode in both stages, and each of the surgeon's bad incisions in the high-poly stage. A trace holds,
per step, the reward, the obs, every info entry and the env state; the tissue's removed-voxel bits as a digest
(their full words would take tens of MB). ``tests/test_traces.py`` runs every case again and compares.
Re-record only when behaviour is meant to change, and say so in the commit.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import mani_skill_cataract  # noqa: F401  (registers the env)
from mani_skill_cataract.surgeons.reference import (
    BAD_INCISIONS,
    CONTROL_MODE,
    DEFAULT_MAX_STEPS,
    ReferenceSurgeon,
    SurgeonParams,
)

TRACE_DIR = Path(__file__).parent / "data" / "traces"
SEED = 3
RANDOM_STEPS = 60
CASES: dict[str, dict] = {
    "surgeon_low_poly": dict(stage="low_poly"),
    "surgeon_high_poly": dict(stage="high_poly"),
    "random_low_poly": dict(stage="low_poly", random=True),
    "random_high_poly": dict(stage="high_poly", random=True),
    **{f"bad_{name}": dict(stage="high_poly", bad=name) for name in BAD_INCISIONS},
}


def _flat_state(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for key, value in state.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat_state(value, name + "/"))
        elif name == "tissue/removed":
            out[name + "_sha256"] = np.frombuffer(hashlib.sha256(value.cpu().numpy().tobytes()).digest(), np.uint8)
        else:
            out[name] = value.cpu().numpy().copy()
    return out


def record(case: str) -> dict[str, np.ndarray]:
    """One case's episode as arrays stacked over its steps (the reset first)."""
    spec = CASES[case]
    env = gym.make(
        "CataractIncision-v1",
        stage=spec["stage"],
        obs_mode="state",
        render_backend="none",
        control_mode=CONTROL_MODE,
        target_sector=1,
    )
    u = env.unwrapped
    obs, info = env.reset(seed=SEED)
    rows = [dict(reward=np.zeros(1, np.float32), obs=obs, info=info, state=_flat_state(u.get_state_dict()))]
    surgeon = None
    if not spec.get("random"):
        surgeon = ReferenceSurgeon(env, SurgeonParams(seed=SEED, **BAD_INCISIONS.get(spec.get("bad"), {})))
        surgeon.reset(SEED, info)
    env.action_space.seed(SEED)
    for _ in range(RANDOM_STEPS if surgeon is None else DEFAULT_MAX_STEPS):
        action = env.action_space.sample() if surgeon is None else surgeon.act()
        obs, reward, terminated, truncated, info = env.step(action)
        rows.append(dict(reward=reward, obs=obs, info=info, state=_flat_state(u.get_state_dict())))
        if bool(terminated | truncated) or (surgeon is not None and bool(surgeon.done.all())):
            break
    out: dict[str, list] = {}
    for row in rows:
        values = {"reward": row["reward"], "obs": row["obs"], **{f"info/{k}": v for k, v in row["info"].items()}}
        values = {k: torch.as_tensor(v).cpu().numpy().copy() for k, v in values.items()}
        values.update({f"state/{k}": v for k, v in row["state"].items()})
        for k, v in values.items():
            out.setdefault(k, []).append(v)
    env.close()
    return {k: np.stack(v) for k, v in out.items()}


def main() -> None:
    TRACE_DIR.mkdir(parents=True, exist_ok=True)
    for case in sys.argv[1:] or CASES:
        trace = record(case)
        path = TRACE_DIR / f"{case}.npz"
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(tmp, **trace)
        tmp.replace(path)
        print(f"{case}: {len(trace['reward'])} steps -> {path}")


if __name__ == "__main__":
    main()
