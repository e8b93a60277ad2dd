"""Episodes that start from the states of recorded demonstrations (reference state initialisation).

A long task with one narrow way through (here: orient the blade, enter inside the limbus, tunnel, open, withdraw)
is hard to explore from its start alone: the learner seldom sees the states past the entry, so it cannot learn what
they are worth. Starting some episodes from states the surgeons passed through, anywhere along their incisions,
shows it every phase from the first rollout on (Peng et al. 2018, DeepMimic's reference state initialisation; Nair
et al. 2018 and Salimans and Chen 2018 reset to demonstration states the same way). The task itself is unchanged:
each such episode runs on from the recorded state, with the env's own reward, success and failure, and the
evaluation starts from the env's own resets only.

:class:`DemoStarts` wraps a ``CataractIncision-v1`` env (one env, or ManiSkill's batched GPU env, whose auto-resets
pass ``options=dict(env_idx=...)``): each reset first resets as usual, then moves each reset sub-scene, with
probability ``fraction``, to a state drawn uniformly from the sets' successful episodes (the whole env state: tool,
tissue, incision and target sector), before the first observation. ``info["demo_start"]`` (B, bool) says which
episodes started so, for statistics that should count the env's own starts alone.
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from mani_skill_cataract.agents.keratome.blade import DEFAULT_BLADE_WIDTH_MM
from mani_skill_cataract.demos.files import DemoSetError, open_set, read_meta, set_paths

# Env kwargs a recorded state depends on: a set recorded with others holds states of another eye, blade or task.
MATCHED_KWARGS = ("stage", "blade_width_mm", "eye_params", "voxel_size_m", "technique_rules")


def _leaves(group, prefix: str = "") -> dict[str, object]:
    out = {}
    for k, v in group.items():
        out.update(_leaves(v, f"{prefix}{k}/") if hasattr(v, "items") else {prefix + k: v})
    return out


def _nest(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for key, value in flat.items():
        *path, leaf = key.split("/")
        node = tree
        for p in path:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def recorded_stage(path: str | Path) -> str:
    """The stage a set was recorded in (its env kwargs leave out the default, high poly)."""
    return read_meta(path)["env_info"]["env_kwargs"].get("stage", "high_poly")


def check_fraction(fraction: float) -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0 < fraction <= 1:
        raise ValueError(f"demo start fraction={fraction!r} is not accepted; give a number in (0, 1]")
    return float(fraction)


class DemoStarts(gym.Wrapper):
    """Start a share of ``env``'s episodes from states of the demonstration ``sets`` (paths of trajectory files
    with env states, as the recorder writes them; see the module docstring).

    The sets are checked when the wrapper is made: readable, of this task, recorded with this env's stage, blade,
    eye, voxel size and technique rules, and holding at least one successful episode with env states. States are
    read from the files when drawn (a high-poly state holds the tissue's bit per voxel), never all at once.
    """

    def __init__(self, env: gym.Env, sets: list[str | Path] | tuple[str | Path, ...], fraction: float = 0.5):
        super().__init__(env)
        self.fraction = check_fraction(fraction)
        if not sets:
            raise ValueError("DemoStarts needs at least one demonstration set (trajectory .h5 with env states)")
        base = env.unwrapped
        self._episodes: list[tuple[Path, str, int]] = []  # (h5 path, trajectory, number of states to draw from)
        for path in sets:
            h5_path = set_paths(path)[0]
            with open_set(path) as (f, meta):
                self._check_kwargs(h5_path, meta["env_info"]["env_kwargs"], base)
                for ep in meta["episodes"]:
                    traj = f"traj_{ep['episode_id']}"
                    if not ep.get("success", False) or "env_states" not in f[traj]:
                        continue
                    # The last state is the finished incision (already a success): not a start.
                    self._episodes.append((h5_path, traj, int(f[traj]["actions"].shape[0])))
        if not self._episodes:
            raise DemoSetError(
                f"no successful episode with env states in {[str(s) for s in sets]}: record the sets with "
                "python -m mani_skill_cataract.demos record (it saves env states)"
            )
        self._files: dict[Path, object] = {}  # opened on first use: the wrapper is made before worker processes fork
        self._rng = np.random.default_rng()
        self.demo_start = torch.zeros(base.num_envs, dtype=torch.bool, device=base.device)

    @staticmethod
    def _check_kwargs(h5_path: Path, recorded: dict, base) -> None:
        have = dict(
            stage=base.stage,
            blade_width_mm=base.agent.blade.width_m * 1e3,
            eye_params=base.eye_overrides,
            voxel_size_m=base.voxel_size_m,
            technique_rules=base.technique_rules.to_dict(),
        )
        # what a recording leaves out is the env default (the voxel size: CataractIncision-v1's DEFAULT_VOXEL_SIZE_M)
        defaults = dict(stage="high_poly", blade_width_mm=DEFAULT_BLADE_WIDTH_MM, eye_params={}, voxel_size_m=0.05e-3)
        for key in MATCHED_KWARGS:
            want = recorded.get(key, defaults.get(key, have[key]))
            same = math.isclose(want, have[key]) if isinstance(want, float) else want == have[key]
            if not same:
                raise DemoSetError(
                    f"{h5_path}: recorded with {key}={want!r}, this env has {key}={have[key]!r}; its states "
                    "belong to another task: give sets recorded with this env's kwargs"
                )
        if base.randomize_anatomy:
            raise ValueError("DemoStarts is not accepted with randomize_anatomy: recorded states belong to one eye")

    def _draw(self) -> dict:
        path, traj, steps = self._episodes[self._rng.integers(len(self._episodes))]
        if path not in self._files:
            import h5py

            self._files[path] = h5py.File(path, "r")
        t = int(self._rng.integers(steps))  # states 0 .. steps - 1: every state before the finished one
        return {k: np.asarray(v[t]) for k, v in _leaves(self._files[path][traj]["env_states"]).items()}

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:  # seeded like the env: a seeded reset repeats its draws
            first = seed[0] if isinstance(seed, (list, tuple)) else seed
            self._rng = np.random.default_rng([int(first), 0x5EED])
        base = self.env.unwrapped
        env_idx = (options or {}).get("env_idx")
        envs = torch.arange(base.num_envs) if env_idx is None else torch.as_tensor(env_idx).reshape(-1).cpu()
        chosen = envs[torch.as_tensor(self._rng.random(len(envs)) < self.fraction)]
        self.demo_start[envs.to(self.demo_start.device)] = False
        if len(chosen):
            draws = [self._draw() for _ in range(len(chosen))]
            state = _nest({k: np.stack([d[k] for d in draws]) for k in draws[0]})
            state = _to_tensors(state, base.device)
            base.set_state_dict(state, chosen.to(base.device))
            self.demo_start[chosen.to(self.demo_start.device)] = True
            obs = base.get_obs()
        info = dict(info, demo_start=self.demo_start.clone())
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["demo_start"] = self.demo_start.clone()
        return obs, reward, terminated, truncated, info

    def close(self):
        for f in self._files.values():
            f.close()
        self._files.clear()
        return self.env.close()


def _to_tensors(tree, device):
    if isinstance(tree, dict):
        return {k: _to_tensors(v, device) for k, v in tree.items()}
    return torch.as_tensor(tree, device=device)
