"""Where ManiSkill 3.0.1's ``BaseEnv`` falls short of what a task must give its users, and what this package does.

:class:`BaseEnvFixes` goes between :class:`~mani_skill.envs.sapien_env.BaseEnv` and a task
(``class Task(BaseEnvFixes, BaseEnv)``); each method says what upstream does and why that is not enough. A
task's own overrides call ``super()`` and get these. (The replay tool's control-mode conversion is corrected in
:func:`mani_skill_cataract.agents.keratome.controllers.install_replay_conversion_fix`, next to the controllers it
concerns.)
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


class BaseEnvFixes:
    """ManiSkill 3.0.1 workarounds for a ``BaseEnv`` subclass (see the module docstring)."""

    def get_info(self) -> dict:
        # On the CPU sim ManiSkill hands out its own step counter, which it updates in place, as
        # info["elapsed_steps"]: a kept info (an episode's final one) would change as the env steps on, against
        # gymnasium's rule that every call returns new data. (On the GPU it is a copy already.)
        info = super().get_info()
        if not self.gpu_sim_enabled:
            info["elapsed_steps"] = info["elapsed_steps"].clone()
        return info

    def get_state_dict(self):
        # Without dynamic actors ManiSkill returns an empty "actors" group, which trajectory files drop (and replay
        # then misses): leave it out.
        return {k: v for k, v in super().get_state_dict().items() if not (isinstance(v, dict) and not v)}

    def set_state(self, state, env_idx: torch.Tensor | None = None):
        """Set the state from get_state()'s flat vector, every group of the state dict included.

        ManiSkill's own version only reads actors and articulations (and fails in a scene without dynamic actors);
        this one unflattens along the layout of the state dict itself, so a task's own groups come back too.
        """
        state = torch.as_tensor(state, device=self.device)
        state = state[None] if state.dim() == 1 else state
        start = 0

        def unflatten(template: dict) -> dict:
            nonlocal start
            out = {}
            for key, value in template.items():
                if isinstance(value, dict):
                    out[key] = unflatten(value)
                else:
                    size = value.shape[-1]
                    out[key] = state[:, start : start + size]
                    start += size
            return out

        state_dict = unflatten(self._init_raw_state)
        if start != state.shape[-1]:
            raise ValueError(f"state has {state.shape[-1]} values per env; this env's state has {start}")
        self.set_state_dict(state_dict, env_idx)

    def reset(self, seed=None, options=None):
        # gymnasium's contract (check_env, env.np_random): a seeded reset seeds np_random. BaseEnv.reset keeps its
        # own RNGs and never calls gym.Env.reset.
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(int(np.ravel(seed)[0]))
        return super().reset(seed=seed, options=options)

    def step(self, action):
        # ManiSkill checks an action's shape only with an assert deep in its controllers (gone under python -O, and
        # an unrelated message otherwise), and passes NaN on to the physics.
        if action is not None and not isinstance(action, dict):
            values = torch.as_tensor(action)
            self._check_action_shape(tuple(values.shape))
            if values.is_floating_point() and not torch.isfinite(values).all():
                raise ValueError(f"action contains NaN or infinite values: {action}")
        return super().step(action)

    def _check_action_shape(self, shape: tuple) -> None:
        """A ``ValueError`` for an action that is not one per env (or one unbatched, for one env)."""
        single = tuple(self._orig_single_action_space.shape)
        accepted = [(self.num_envs, *single)] + ([single] if self.num_envs == 1 else [])
        if shape not in accepted:
            hint = (
                "; affine takes its 3x4 matrix [R | t] row-major as 12 numbers" if self.control_mode == "affine" else ""
            )
            raise ValueError(
                f"action of shape {shape} does not fit control_mode={self.control_mode!r} with num_envs={self.num_envs}: "
                f"expected {' or '.join(str(a) for a in accepted)}{hint}"
            )
