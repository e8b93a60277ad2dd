"""Episodes started from demonstration states (mani_skill_cataract.demos.starts): the state is the recorded one, the
episode runs on from it under the task's own rules, draws repeat with the seed, and bad sets are refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

import mani_skill_cataract  # noqa: F401  (registers the envs)
from mani_skill_cataract.demos.files import DemoSetError
from mani_skill_cataract.demos.starts import DemoStarts

REPO = Path(__file__).resolve().parents[1]
HIGH_SET = REPO / "demos" / "right_2-high_poly.h5"
LOW_SET = REPO / "demos" / "right_2-low_poly.h5"


def high_env(**kwargs):
    kwargs = dict(obs_mode="state", render_backend="none", control_mode="pd_joint_pos") | kwargs
    return gym.make("CataractIncisionHighPoly-v1", **kwargs)


def recorded_step(qpos: np.ndarray) -> tuple[str, int]:
    """The trajectory and step of the set whose recorded tool joints are ``qpos``."""
    with h5py.File(HIGH_SET) as f:
        for traj in f:
            joints = f[traj]["env_states/articulations/keratome"][:, 13:19]  # pose (13), then qpos
            hits = np.flatnonzero(np.abs(joints - qpos).max(1) < 1e-7)
            if len(hits):
                return traj, int(hits[0])
    raise AssertionError(f"no recorded state has the tool joints {qpos}")


def test_an_episode_starts_at_a_recorded_state_and_runs_on_to_the_surgeons_success():
    env = DemoStarts(high_env(), [HIGH_SET], fraction=1.0)
    obs, info = env.reset(seed=3)
    assert bool(info["demo_start"][0])
    base = env.unwrapped
    traj, t = recorded_step(base.agent.robot.get_qpos()[0].numpy())
    with h5py.File(HIGH_SET) as f:
        removed = f[traj]["env_states/tissue/removed"][t]
        target = int(f[traj]["env_states/task/target_sector"][t, 0])
        actions = f[traj]["actions"][t:]
    # The whole state, not just the tool: the cut so far and the surgeon's target (the one-hot is observed).
    assert np.array_equal(base.tissue.state_dict()["removed"][0].cpu().numpy(), removed)
    assert int(base.incision.target[0]) == target
    assert torch.equal(torch.as_tensor(obs), base.get_obs())
    for action in actions:  # the surgeon's own remaining actions (its recording's joint targets)
        obs, reward, terminated, truncated, info = env.step(torch.as_tensor(action)[None])
        if terminated.any():
            break
    assert bool(info["success"][0]) and not bool(info["fail"][0])
    assert bool(info["demo_start"][0])
    env.close()


def test_a_share_of_resets_start_from_demonstrations_and_the_draws_repeat_with_the_seed():
    def starts(seed: int) -> list[tuple[bool, float]]:
        env = DemoStarts(high_env(), [HIGH_SET], fraction=0.5)
        out = []
        for i in range(16):
            _, info = env.reset(seed=seed) if i == 0 else env.reset()
            out.append((bool(info["demo_start"][0]), float(env.unwrapped.agent.robot.get_qpos()[0, 0])))
        env.close()
        return out

    first = starts(7)
    assert first == starts(7)
    assert first != starts(8)
    demo = [d for d, _ in first]
    assert 0 < sum(demo) < len(demo)  # both kinds of start


def test_sets_that_do_not_belong_to_the_env_are_refused(tmp_path):
    env = high_env()
    with pytest.raises(DemoSetError, match=r"right_2-low_poly.h5: recorded with stage='low_poly', this env has stage="):
        DemoStarts(env, [LOW_SET])
    wide = tmp_path / "wide.h5"
    shutil.copy(HIGH_SET, wide)
    meta = json.loads(HIGH_SET.with_suffix(".json").read_text())
    meta["env_info"]["env_kwargs"]["blade_width_mm"] = 2.2
    wide.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(DemoSetError, match=r"wide.h5: recorded with blade_width_mm=2.2, this env has"):
        DemoStarts(env, [wide])
    failed = tmp_path / "failed.h5"
    shutil.copy(HIGH_SET, failed)
    meta = json.loads(HIGH_SET.with_suffix(".json").read_text())
    for ep in meta["episodes"]:
        ep["success"] = False
    failed.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(DemoSetError, match="no successful episode with env states"):
        DemoStarts(env, [failed])
    with pytest.raises(DemoSetError, match="missing.json: no such file"):
        DemoStarts(env, [tmp_path / "missing.h5"])
    with pytest.raises(ValueError, match="needs at least one demonstration set"):
        DemoStarts(env, [])
    for fraction in (0, 1.5, True, "half"):
        with pytest.raises(ValueError, match=f"fraction={fraction!r} is not accepted; give a number in"):
            DemoStarts(env, [HIGH_SET], fraction=fraction)
    env.close()
