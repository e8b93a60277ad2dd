"""Transitions of a demonstration set for learning: (obs, action, next obs, terminated), as torch tensors.

A set straight from the recorder holds no observations; replay makes them in the obs mode a learner needs::

    python -m mani_skill.trajectory.replay_trajectory --traj-path demos/left_2-high_poly.h5 \\
        --use-env-states -o state --save-traj            # -> demos/left_2-high_poly.state.pd_joint_pos.physx_cpu.h5

Observations are read as the replay wrote them: a flat array (``state``) or a nested dict (``state_dict``, ``rgb``,
``pointcloud``, ...), kept as a dict of tensors with the same keys. Unlike ManiSkill's
``ManiSkillTrajectoryDataset`` it keeps each step's next observation, which GAIL's discriminator and off-policy
learners need.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import torch
from mani_skill.trajectory.dataset import load_h5_data
from torch.utils.data import Dataset

from mani_skill_cataract.demos.files import DemoSetError, open_set, set_paths


def _map(tree, fn):
    return {k: _map(v, fn) for k, v in tree.items()} if isinstance(tree, dict) else fn(tree)


def _cat(trees: list):
    if isinstance(trees[0], dict):
        return {k: _cat([t[k] for t in trees]) for k in trees[0]}
    return np.concatenate(trees, axis=0)


class DemoTransitions(Dataset):
    """All transitions of a replayed set (``success_only``: of its successful episodes), in memory.

    ``obs_mode`` and ``control_mode`` name what the caller expects; a set made in another mode is refused with
    the modes it has (a policy trained on state observations or joint-target actions would otherwise learn from
    the wrong numbers). Items are ``dict(obs=..., action=..., next_obs=..., terminated=...)``; ``obs`` a tensor or
    a dict of tensors.
    """

    def __init__(
        self,
        path: str | Path,
        obs_mode: str,
        control_mode: str,
        success_only: bool = True,
        device: str | torch.device = "cpu",
    ):
        h5_path = set_paths(path)[0]
        with open_set(path) as (f, meta):
            kwargs = meta["env_info"]["env_kwargs"]
            have_obs = kwargs.get("obs_mode", "state_dict")
            if have_obs != obs_mode:
                raise DemoSetError(
                    f"{h5_path}: its observations are {have_obs!r}, not obs_mode={obs_mode!r}; replay it with "
                    f"python -m mani_skill.trajectory.replay_trajectory --traj-path {h5_path} --use-env-states "
                    f"-o {obs_mode} --save-traj"
                )
            episodes = [e for e in meta["episodes"] if e.get("success", True) or not success_only]
            modes = sorted({e["control_mode"] for e in meta["episodes"]})
            if any(e["control_mode"] != control_mode for e in episodes):
                raise DemoSetError(
                    f"{h5_path}: its actions are in control mode {modes}, not control_mode={control_mode!r}; "
                    f"convert it with replay_trajectory -c {control_mode} (or mani_skill_cataract.demos convert)"
                )
            self.reward_mode = kwargs.get("reward_mode")
            obs, next_obs, actions, terminated, rewards = [], [], [], [], []
            for ep in episodes:
                group = f[f"traj_{ep['episode_id']}"]
                if "obs" not in group:
                    raise DemoSetError(f"{h5_path}: traj_{ep['episode_id']} has no observations")
                o = group["obs"][()] if isinstance(group["obs"], h5py.Dataset) else load_h5_data(group["obs"])
                obs.append(_map(o, lambda x: x[:-1]))
                next_obs.append(_map(o, lambda x: x[1:]))
                actions.append(group["actions"][()])
                terminated.append(group["terminated"][()])
                if "rewards" in group:
                    rewards.append(group["rewards"][()])
        if not episodes:
            raise DemoSetError(f"{h5_path}: no {'successful ' if success_only else ''}episodes")
        tensor = lambda x: torch.as_tensor(x, device=device)  # noqa: E731
        self.obs = _map(_cat(obs), tensor)
        self.next_obs = _map(_cat(next_obs), tensor)
        self.actions = tensor(np.concatenate(actions))
        self.terminated = tensor(np.concatenate(terminated))
        # Rewards as the recorder or replay computed them (in ``reward_mode``), when the set has them.
        self.rewards = tensor(np.concatenate(rewards)).float() if len(rewards) == len(episodes) else None
        self.lengths = [len(a) for a in actions]
        self.episodes = len(episodes)
        self.obs_mode, self.control_mode = obs_mode, control_mode

    def returns(self, gamma: float) -> torch.Tensor:
        """Each step's discounted return to the end of its episode (a value target), from the set's rewards."""
        if self.rewards is None:
            raise DemoSetError(
                "the set has no rewards: replay it with --record-rewards (and --reward-mode) to store them"
            )
        out = torch.empty_like(self.rewards)
        end = 0
        for n in self.lengths:
            start, end = end, end + n
            acc = 0.0
            for t in range(end - 1, start - 1, -1):
                acc = float(self.rewards[t]) + gamma * acc
                out[t] = acc
        return out

    def __len__(self) -> int:
        return len(self.actions)

    def __getitem__(self, i):
        return dict(
            obs=_map(self.obs, lambda x: x[i]),
            action=self.actions[i],
            next_obs=_map(self.next_obs, lambda x: x[i]),
            terminated=self.terminated[i],
        )
