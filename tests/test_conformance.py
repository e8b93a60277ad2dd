"""ManiSkill conformance of CataractIncision-v1: the checks of ManiSkill's own env suite (``tests/test_envs.py``,
``test_sim_state.py``, ``test_wrappers.py``, ``test_replay_trajectory.py``), run on this task.

Task behaviour (what the cameras see, how the tool moves per control mode, the tissue's response) is tested in
``test_env.py``, ``test_keratome.py`` and ``test_tissue_env.py``; here the task is held to the interface every
ManiSkill env keeps: observation/reward/control modes and their spaces, seeding, state round trips, time limits,
gymnasium's checker, and record -> replay (``python -m mani_skill_cataract.replay``) with conversions.

Rendering is used only where images are under test; elsewhere ``render_backend="none"`` with state obs keeps
the file fast. Envs are made once per distinct kwargs (``make_env``) and reset before use.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from helpers import INTO, start_at_temporal_limbus  # the cut's start and direction
from mani_skill.trajectory import utils as trajectory_utils
from mani_skill.utils.geometry.rotation_conversions import (
    matrix_to_axis_angle,
    quaternion_to_matrix,
)
from mani_skill.utils.wrappers import CPUGymWrapper, RecordEpisode
from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

import mani_skill_cataract  # noqa: F401  (registers the env and the agents)
from mani_skill_cataract.agents.keratome import CONTROL_MODES
from mani_skill_cataract.envs.cataract_incision import DEFAULT_REWARD
from mani_skill_cataract.incision.technique import TechniqueRules

ENV_ID = "CataractIncision-v1"
STAGES = ("low_poly", "high_poly")
FAST = dict(obs_mode="state", render_backend="none")  # where rendering is not under test
CAMERAS = ("top", "side", "corner")
SIZE = 128
STATE_DIM = (
    6 + 6 + 7 + 9 + 1 + 15 + 15 + 1 + 1
)  # qpos, qvel, tcp_pose, blade axes, edge distance, tissue removed + stress, tip depth, incision opened
TARGETS = ["right_1", "left_2"]  # drawn per episode: the state must carry the draw
# info keys that describe the wound and the task so far (the per-step counts and the stress are of the last
# step only: a restored state has had no step yet, so they read zero; the elastic load relaxes within a step).
STEP_ONLY_INFO = ("elapsed_steps", "tissue_cut_step", "tissue_torn_step", "tissue_stress_m3", "tissue_indentation_mm")


def _assert_same_tree(a, b, exact=True):
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same_tree(a[k], b[k], exact)
    else:
        a, b = torch.as_tensor(a), torch.as_tensor(b)
        assert a.shape == b.shape and a.dtype == b.dtype
        if exact:
            assert torch.equal(a, b) or (
                a.is_floating_point()
                and torch.equal(a.isnan(), b.isnan())
                and torch.equal(a.nan_to_num(), b.nan_to_num())
            )
        else:
            assert torch.allclose(a.double(), b.double(), atol=1e-6, rtol=0, equal_nan=True)


def _leaves(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, f"{prefix}/{k}")
    else:
        yield prefix, tree


# --------------------------------------------------------------------------------------------- observations
OBS_MODES = [
    "state_dict",
    "state",
    "rgb",
    "depth",
    "rgb+depth+segmentation",
    "pointcloud",
    "depth+state",
    "state+rgb+segmentation",
    "sensor_data",
]
# Which per-camera textures each image mode must provide (pointcloud is checked separately). sensor_data is
# SAPIEN's raw pictures: RGBA colour and position (mm, int16) + segmentation.
TEXTURES = {
    "rgb": ("rgb",),
    "depth": ("depth",),
    "rgb+depth+segmentation": ("rgb", "depth", "segmentation"),
    "depth+state": ("depth",),
    "state+rgb+segmentation": ("rgb", "segmentation"),
    "sensor_data": ("Color", "PositionSegmentation"),
}
TEXTURE_SPEC = {
    "rgb": (3, torch.uint8),
    "depth": (1, torch.int16),
    "segmentation": (1, torch.int16),
    "Color": (4, torch.uint8),
    "PositionSegmentation": (4, torch.int16),
}


def _check_batched_obs(obs, mode: str):
    """Keys, shapes and dtypes of a (batched, torch) observation of ``mode``."""
    if mode == "state":
        assert torch.is_tensor(obs) and obs.dtype == torch.float32 and obs.shape == (1, STATE_DIM)
        assert torch.isfinite(obs).all()
        return
    assert isinstance(obs, dict)
    if "state" in mode.split("+") and mode != "state_dict":
        # "<visual>+state": the flat state replaces the agent/extra dicts.
        assert obs["state"].shape == (1, STATE_DIM) and obs["state"].dtype == torch.float32
        assert "agent" not in obs and "extra" not in obs
    else:
        assert obs["agent"]["qpos"].shape == (1, 6) and obs["agent"]["qvel"].shape == (1, 6)
        assert obs["extra"]["tcp_pose"].shape == (1, 7) and obs["extra"]["tcp_pose"].dtype == torch.float32
        assert obs["extra"]["edge_to_eye_distance_m"].shape == (1, 1)
        assert obs["extra"]["edge_to_eye_distance_m"].dtype == torch.float32
        assert torch.allclose(obs["extra"]["tcp_pose"][:, 3:].norm(dim=1), torch.ones(1), atol=1e-5)  # unit quaternion
    if mode == "state_dict":
        assert set(obs) == {"agent", "extra"}
        return
    assert set(obs["sensor_param"]) == set(CAMERAS)
    if mode == "pointcloud":
        pc = obs["pointcloud"]
        n = len(CAMERAS) * SIZE * SIZE
        assert pc["xyzw"].shape == (1, n, 4) and pc["xyzw"].dtype == torch.float32
        assert pc["rgb"].shape == (1, n, 3) and pc["rgb"].dtype == torch.uint8
        assert pc["segmentation"].shape == (1, n, 1) and pc["segmentation"].dtype == torch.int16
        return
    assert set(obs["sensor_data"]) == set(CAMERAS)
    shapes = set()
    for cam in CAMERAS:
        data = obs["sensor_data"][cam]
        assert set(data) == set(TEXTURES[mode])
        for tex, (channels, dtype) in TEXTURE_SPEC.items():
            if tex in TEXTURES[mode]:
                assert data[tex].shape == (1, SIZE, SIZE, channels), (cam, tex)
                assert data[tex].dtype == dtype, (cam, tex)
                shapes.add(data[tex].shape[1:3])
        assert obs["sensor_param"][cam]["intrinsic_cv"].shape == (1, 3, 3)
    assert shapes == {(SIZE, SIZE)}  # all cameras share one resolution


def _batched_matches_space(obs, space):
    """Every leaf of the batched torch obs has exactly its (batched) space's keys, shape and dtype."""
    if isinstance(space, gym.spaces.Dict):
        assert isinstance(obs, dict) and set(obs) == set(space.spaces)
        for k in obs:
            _batched_matches_space(obs[k], space[k])
        return
    assert torch.is_tensor(obs), type(obs)
    assert tuple(obs.shape) == space.shape and np.dtype(str(obs.dtype).removeprefix("torch.")) == space.dtype


def _unbatched_shapes_match(obs, space):
    """Every leaf of the CPUGymWrapper obs is numpy, unbatched, and has its space's shape and dtype."""
    if isinstance(space, gym.spaces.Dict):
        assert isinstance(obs, dict) and set(obs) == set(space.spaces)
        for k in obs:
            _unbatched_shapes_match(obs[k], space[k])
    else:
        assert isinstance(obs, np.ndarray), type(obs)
        assert obs.shape == space.shape and obs.dtype == space.dtype


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("mode", OBS_MODES)
def test_obs_modes(make_env, mode, stage):
    env = make_env(obs_mode=mode, stage=stage)
    obs, _ = env.reset(seed=0)
    _check_batched_obs(obs, mode)
    _batched_matches_space(obs, env.observation_space)
    env.action_space.seed(0)
    for _ in range(2):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        _check_batched_obs(obs, mode)
        _batched_matches_space(obs, env.observation_space)
    assert terminated.shape == (1,) and truncated.shape == (1,)

    # The same env behind CPUGymWrapper: numpy, no batch dimension, inside the observation space.
    wrapped = CPUGymWrapper(env)
    obs, _ = wrapped.reset(seed=0)
    _unbatched_shapes_match(obs, wrapped.observation_space)
    assert wrapped.observation_space.contains(obs)
    obs, reward, terminated, truncated, _ = wrapped.step(wrapped.action_space.sample())
    _unbatched_shapes_match(obs, wrapped.observation_space)
    assert wrapped.observation_space.contains(obs)
    assert isinstance(terminated, (bool, np.bool_)) and isinstance(truncated, (bool, np.bool_))
    assert isinstance(reward, (float, np.floating)) and math.isfinite(reward)
    if mode == "state":
        assert obs.shape == (STATE_DIM,) and obs.dtype == np.float32
    if mode == "rgb":
        assert obs["sensor_data"]["top"]["rgb"].shape == (SIZE, SIZE, 3)
        assert obs["extra"]["tcp_pose"].shape == (7,) and obs["extra"]["edge_to_eye_distance_m"].shape == (1,)


# --------------------------------------------------------------------------------------------- spaces per stage
@pytest.mark.parametrize("control_mode", CONTROL_MODES)
def test_stages_share_spaces(make_env, control_mode):
    """A policy trained on one curriculum stage runs on the other: same obs and action spaces per control mode."""
    low = make_env(**FAST, stage="low_poly", control_mode=control_mode)
    high = make_env(**FAST, stage="high_poly", control_mode=control_mode)
    assert low.action_space == high.action_space
    assert low.unwrapped.single_action_space == high.unwrapped.single_action_space
    assert low.observation_space == high.observation_space
    assert low.unwrapped.single_observation_space == high.unwrapped.single_observation_space


def test_stages_share_image_spaces(make_env):
    low = make_env(obs_mode="rgb", stage="low_poly")
    high = make_env(obs_mode="rgb", stage="high_poly")
    assert low.observation_space == high.observation_space


# --------------------------------------------------------------------------------------------- control modes
@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("control_mode", CONTROL_MODES)
def test_control_modes_take_random_actions(make_env, control_mode, stage):
    env = make_env(**FAST, stage=stage, control_mode=control_mode)
    u = env.unwrapped
    assert u.control_mode == control_mode
    obs, _ = env.reset(seed=1)
    q0 = u.agent.robot.get_qpos().clone()
    env.action_space.seed(1)
    for _ in range(5):
        action = env.action_space.sample()
        assert env.action_space.contains(action)
        obs, reward, terminated, truncated, info = env.step(action)
        assert obs.shape == (1, STATE_DIM) and torch.isfinite(obs).all()
        assert reward.shape == (1,) and torch.isfinite(reward).all()
    assert not torch.allclose(u.agent.robot.get_qpos(), q0)  # random actions move the tool


# --------------------------------------------------------------------------------------------- reward modes
REWARD_MODES = ("dense", "normalized_dense", "sparse", "none", "technique_dense", "normalized_technique_dense")


PLUNGE_PITCH = 1.2  # rad: steep, so that moving along the blade goes down into the tissue edge first
_d = np.array([-math.cos(PLUNGE_PITCH), 0.0, -math.sin(PLUNGE_PITCH)])
PLUNGE = np.r_[_d / np.abs(_d).max(), 0.0, 0.0, 0.0].astype(np.float32)  # along the blade, full speed


def _above_the_limbus_edge(env) -> None:
    """Tip 0.3 mm above the eye 0.8 mm outside the limbus (temporal), pitched steeply: the next cut is wrong tissue."""
    u = env.unwrapped
    x = float(u.eye.geometry.r_l[0]) + 0.8e-3
    z = torch.linspace(0.0, 0.02, 4001)
    labels = u.eye.tissue_at(torch.stack([torch.full_like(z, x), torch.zeros_like(z), z], dim=1)[None])[0]
    top = float(z[labels != 0].max())  # the eye's surface there (label 0 is air)
    u.agent.robot.set_qpos(torch.tensor([[x, 0.0, top + 0.3e-3, math.pi, PLUNGE_PITCH, 0.0]]))


def _reward_episode(env):
    """Random moves in the air, then a plunge into limbus and sclera: (rewards, fails, successes) per step."""
    env.reset(seed=3)
    env.action_space.seed(3)
    rewards, fails, successes = [], [], []

    def step(a):
        _, r, _, _, info = env.step(a)
        rewards.append(r.clone())
        fails.append(bool(info["fail"]))
        successes.append(bool(info["success"]))

    for _ in range(3):
        step(env.action_space.sample())
    _above_the_limbus_edge(env)
    for _ in range(6):
        step(PLUNGE)
    return torch.cat(rewards), fails, successes


@pytest.mark.parametrize("stage", STAGES)
def test_reward_modes(make_env, stage):
    got = {}
    for mode in REWARD_MODES:
        env = make_env(**FAST, stage=stage, control_mode="pd_ee_delta_pose", reward_mode=mode)
        assert env.unwrapped.reward_mode == mode
        rewards, fails, successes = _reward_episode(env)
        assert rewards.dtype == torch.float32 and rewards.shape == (9,) and torch.isfinite(rewards).all()
        got[mode] = rewards
    assert fails[-1] and not fails[0]  # the episode did reach a failure (the sclera is wrong tissue in both stages)
    scale = make_env(**FAST, stage=stage, control_mode="pd_ee_delta_pose", reward_mode="dense").unwrapped.reward_scale
    for paper, normalized in (("dense", "normalized_dense"), ("technique_dense", "normalized_technique_dense")):
        assert (got[normalized].abs() <= 1).all()
        torch.testing.assert_close(got[normalized], got[paper] / scale)
    # Technique shaping replaces only the paper's shaping: the failure costs the same.
    assert got["technique_dense"][-1].item() == pytest.approx(DEFAULT_REWARD["reward_fail"])
    assert set(got["sparse"].tolist()) <= {-1.0, 0.0, 1.0}
    expected_sparse = torch.tensor(successes, dtype=torch.float32) - torch.tensor(fails, dtype=torch.float32)
    assert torch.equal(got["sparse"], expected_sparse)
    assert got["dense"][-1].item() == pytest.approx(DEFAULT_REWARD["reward_fail"])
    assert torch.equal(got["none"], torch.zeros(9))


def test_unknown_reward_mode_is_rejected():
    with pytest.raises(Exception, match="reward_mode|Unsupported|not supported"):
        gym.make(ENV_ID, **FAST, reward_mode="shaped")


# --------------------------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("mode", ["state", "rgb"])
def test_seeded_reset_reproduces_obs(make_env, mode):
    env = make_env(**FAST) if mode == "state" else make_env(obs_mode=mode, stage="low_poly")
    a, _ = env.reset(seed=2000)
    env.step(env.action_space.sample())
    b, _ = env.reset(seed=2000)
    _assert_same_tree(a, b)
    c, _ = env.reset(seed=2001)
    if mode == "state":
        assert not torch.equal(a, c)  # the seed matters
    else:
        assert not torch.equal(a["sensor_data"]["top"]["rgb"], c["sensor_data"]["top"]["rgb"])


def test_seeded_action_sequence_reproduces_obs(make_env):
    env = make_env(**FAST)

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(10):
            out.append(env.step(env.action_space.sample())[0])
        return torch.cat(out)

    first, second = rollout(7), rollout(7)
    assert torch.equal(first, second)
    assert not torch.equal(first[1:] - first[:1], torch.zeros_like(first[1:]))  # the tool did move
    assert not torch.equal(first, rollout(8))


def test_seeded_action_sequence_reproduces_obs_across_auto_resets():
    """As ManiSkill's test_envs: a seeded reset then auto-resets (every 4 steps) repeat the same episodes.

    The auto-resets are unseeded; ManiSkill draws their episode seeds from the main RNG the first reset
    seeded, so the task's own randomness (start pose, target sector) must come from ManiSkill's RNGs too.
    """

    def rollout():
        env = ManiSkillVectorEnv(
            gym.make(ENV_ID, **FAST, max_episode_steps=4), auto_reset=True, ignore_terminations=True
        )
        try:
            obs, _ = env.reset(seed=11)
            env.action_space.seed(11)
            out, truncs = [obs], []
            for _ in range(10):
                obs, _, _, truncated, info = env.step(env.action_space.sample())
                out.append(obs)
                truncs.append(bool(truncated))
            return torch.cat(out), truncs
        finally:
            env.close()

    first, truncs = rollout()
    torch.rand(7)  # the global torch RNG moves between rollouts, as it does in any program
    second, _ = rollout()
    assert truncs.count(True) == 2  # two auto-resets happened (steps 4 and 8)
    assert torch.equal(first[:4], second[:4])  # the seeded episode (step 4 returns the first auto-reset's obs)
    assert torch.equal(first, second)  # and the auto-reset ones


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_raises(make_env, bad):
    env = make_env(**FAST)
    u = env.unwrapped
    env.reset(seed=0)
    q0 = u.agent.robot.get_qpos().clone()
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    action[1] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(action)
    assert torch.equal(u.agent.robot.get_qpos(), q0)  # rejected before anything moved


@pytest.mark.parametrize("mode", CONTROL_MODES)
def test_an_action_of_the_wrong_shape_raises_naming_the_shapes(make_env, mode):
    """Checked by the env itself (ManiSkill's own check is an ``assert``, gone under ``python -O``): too long, too
    short, a batch of two for one env, and the affine matrix as (1, 3, 4) instead of its 12 numbers."""
    env = make_env(**{**FAST, "control_mode": mode})
    u = env.unwrapped
    env.reset(seed=0)
    q0 = u.agent.robot.get_qpos().clone()
    d = env.action_space.shape[-1]
    for shape in ((1, d + 1), (1, d - 1), (2, d), (1, 3, 4)):
        if shape == (1, 3, 4) and mode != "affine":
            continue
        expected = rf"expected \(1, {d}\) or \({d},\)"
        with pytest.raises(
            ValueError, match=rf"action of shape \({', '.join(map(str, shape))},?\) .*control_mode='{mode}'.*{expected}"
        ):
            env.step(np.zeros(shape, dtype=np.float32))
    assert torch.equal(u.agent.robot.get_qpos(), q0)  # rejected before anything moved
    env.step(np.zeros((1, d), dtype=np.float32))
    env.step(np.zeros(d, dtype=np.float32))


# --------------------------------------------------------------------------------------------- state round trips
def test_state_dict_round_trip(make_env):
    env = make_env(**FAST)
    u = env.unwrapped
    env.reset(seed=5)
    env.action_space.seed(5)
    actions = [env.action_space.sample() for _ in range(8)]
    for a in actions[:2]:
        env.step(a)
    snapshot = u.get_state_dict()
    obs_then = u.get_obs()
    future = [env.step(a)[0] for a in actions[2:]]
    assert not torch.allclose(future[-1], obs_then)
    u.set_state_dict(snapshot)
    _assert_same_tree(u.get_obs(), obs_then, exact=False)
    # Stepping on from the restored state repeats the same future.
    again = [env.step(a)[0] for a in actions[2:]]
    for x, y in zip(future, again):
        assert torch.allclose(x, y, atol=1e-6)


def _seeds_with_different_targets(env) -> tuple[int, int]:
    targets = {}
    for seed in range(20):
        env.reset(seed=seed)
        targets.setdefault(int(env.unwrapped.get_info()["target_sector"]), seed)
        if len(targets) == 2:
            return tuple(targets.values())
    raise AssertionError(f"20 seeds all drew the same target sector from {TARGETS}: {targets}")


@pytest.mark.parametrize("flat", [False, True], ids=["state_dict", "flat_state"])
def test_state_round_trip_restores_wound_and_target(make_env, flat):
    """Cut, save, cut on, reset to an episode with another target, restore: obs, wound, info and target return."""
    env = make_env(**FAST, control_mode="pd_ee_delta_pose", target_sector=TARGETS, observe_target=True)
    u = env.unwrapped
    seed_a, seed_b = _seeds_with_different_targets(env)
    env.reset(seed=seed_a)
    start_at_temporal_limbus(env)
    for _ in range(8):
        env.step(INTO)
    saved = u.get_state() if flat else u.get_state_dict()
    obs_then, info_then, wound_then = u.get_obs(), u.get_info(), u.wound_geometry()
    assert info_then["tissue_cut"].sum() > 0 and not torch.isnan(wound_then["external_width_m"]).any()  # it cut
    for _ in range(6):
        env.step(INTO)
    assert not torch.equal(u.wound_geometry()["external_width_m"], wound_then["external_width_m"])  # the wound grew
    env.reset(seed=seed_b)
    assert int(u.get_info()["target_sector"]) != int(info_then["target_sector"])

    u.set_state(saved) if flat else u.set_state_dict(saved)
    _assert_same_tree(u.get_obs(), obs_then, exact=False)  # tcp pose, target one-hot, tissue summary
    _assert_same_tree(u.wound_geometry(), wound_then)
    info = u.get_info()
    for k in info_then:
        if k not in STEP_ONLY_INFO:
            _assert_same_tree(info[k], info_then[k], exact=False)
    assert int(info["target_sector"]) == int(info_then["target_sector"])


# --------------------------------------------------------------------------------------------- time limit
def test_time_limit_truncates_with_bool_tensors(make_env):
    env = make_env(**FAST, max_episode_steps=3)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    truncs = []
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(zero)
        assert truncated.dtype == torch.bool and truncated.shape == (1,)
        assert terminated.dtype == torch.bool and terminated.shape == (1,)
        truncs.append(bool(truncated))
    assert truncs == [False, False, True]
    assert int(info["elapsed_steps"]) == 3
    # Behind CPUGymWrapper, python/numpy bools.
    wrapped = CPUGymWrapper(env)
    wrapped.reset(seed=0)
    flags = [wrapped.step(zero)[3] for _ in range(3)]
    assert all(isinstance(f, (bool, np.bool_)) for f in flags) and [bool(f) for f in flags] == [False, False, True]


def test_registered_time_limit_truncates_at_200(make_env):
    from mani_skill.utils.registration import REGISTERED_ENVS

    assert REGISTERED_ENVS[ENV_ID].max_episode_steps == 200
    env = make_env(**FAST)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    truncs = [bool(env.step(zero)[3]) for _ in range(200)]
    assert truncs == [False] * 199 + [True]


# --------------------------------------------------------------------------------------------- gymnasium
@pytest.mark.filterwarnings("ignore::UserWarning")  # unbounded Box warnings: state obs have no finite bounds
def test_gymnasium_env_checker_passes():
    """gymnasium's check_env: spaces, reset/step types, seeded-reset and step determinism, unshared buffers.

    Its close check remakes the env from ``env.spec``, which ManiSkill's own TimeLimitWrapper cannot be rebuilt
    from (it does not record its constructor arguments): that check is done by hand below instead.
    """
    env = gym.make(ENV_ID, **FAST)
    check_env(CPUGymWrapper(env), skip_render_check=True, skip_close_check=True)
    env.close()
    env.close()  # closing twice is allowed


@pytest.mark.parametrize("obs_mode", ["state", "state_dict"])
def test_every_call_returns_new_info_and_obs_tensors(obs_mode):
    """gymnasium's rule that no two calls share returned data, checked on the batched tensors: through
    CPUGymWrapper the per-env entries become NumPy scalars (copies), which hides shared (B,) tensors."""
    env = gym.make(ENV_ID, **{**FAST, "obs_mode": obs_mode})
    calls = [env.reset(seed=0)]
    for _ in range(3):  # the tool moves in the air: nothing of the task's state changes
        obs, _, _, _, info = env.step(torch.zeros(env.action_space.shape))
        calls.append((obs, info))
    storages = []
    for obs, info in calls:
        leaves = dict(_leaves({"obs": obs, "info": info}))
        storages.append(
            {x.untyped_storage().data_ptr(): k for k, x in leaves.items() if isinstance(x, torch.Tensor) and x.numel()}
        )
    for i in range(len(calls)):
        for j in range(i + 1, len(calls)):
            shared = [storages[i][p] for p in storages[i].keys() & storages[j].keys()]
            assert not shared, f"calls {i} and {j} return the same data: {shared}"
    env.close()


def test_make_by_module_path_in_a_fresh_process():
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'mani_skill_cataract' not in sys.modules\n"
        f"env = gym.make('mani_skill_cataract:{ENV_ID}', obs_mode='state', render_backend='none')\n"
        "obs, _ = env.reset(seed=0)\n"
        "obs, *_ = env.step(env.action_space.sample())\n"
        "print(type(env.unwrapped).__module__, tuple(obs.shape))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == f"mani_skill_cataract.envs.cataract_incision (1, {STATE_DIM})"


# --------------------------------------------------------------------------------------------- record -> replay
# Recordings are made in pd_joint_pos, the mode ManiSkill converts from, in the cheap-to-render low-poly stage.
# "cut": two episodes (seeds 3, 4) that jump the tool, in two steps above the eye, to the temporal limbus and cut
# along the blade; state obs, render backend left to its default so that -o rgb can render it later.
# "moves": one episode of small joint moves in the air (inside every delta mode's per-step limit, 0.2 mm and
# 2 deg, so that no converted step needs clipping) for the control-mode conversions.
CUT_KWARGS = dict(obs_mode="state", stage="low_poly", control_mode="pd_joint_pos", target_sector=TARGETS)
CUT_SEEDS = (3, 4)
CUT_STEPS = 12
MOVES_KWARGS = dict(FAST, stage="low_poly", control_mode="pd_joint_pos")
MOVES_PER_STEP = np.array([0.12e-3, -0.1e-3, 0.08e-3, math.radians(0.8), math.radians(-0.6), math.radians(0.7)])
MOVES_STEPS = 12


def _record_cut(env, seed: int) -> None:
    u = env.unwrapped
    env.reset(seed=seed)
    q0 = u.agent.robot.get_qpos()[0].double().numpy()
    start_at_temporal_limbus(env)  # only to read that pose: put the tool back where the episode started
    at_limbus = u.agent.robot.get_qpos()[0].double().numpy()
    u.agent.robot.set_qpos(torch.tensor(q0[None], dtype=torch.float32))
    at_limbus[3] = math.pi if q0[3] >= 0 else -math.pi  # the same yaw, the near way round
    above = at_limbus.copy()
    above[2] = q0[2]  # across at the start height (above the apex), then down: the path stays outside the eye
    path = [above, at_limbus]
    step = 0.2e-3 * INTO[:3]  # along the blade, as a cut
    path += [np.r_[at_limbus[:3] + step * (i + 1), at_limbus[3:]] for i in range(CUT_STEPS)]
    for q in path:
        env.step(q.astype(np.float32))


def _record_moves(env) -> None:
    env.reset(seed=0)
    q0 = env.unwrapped.agent.robot.get_qpos()[0].double().numpy()
    for i in range(MOVES_STEPS):
        env.step((q0 + MOVES_PER_STEP * (i + 1)).astype(np.float32))


REPLAYS = {  # name: (recording, flags, the output's suffix <obs mode>.<control mode>.<backend>)
    "env_states": ("cut", ("--use-env-states", "-n", "2"), "state.pd_joint_pos.physx_cpu"),
    "rgb": ("cut", ("--use-env-states", "-o", "rgb", "--count", "1"), "rgb.pd_joint_pos.physx_cpu"),
    "pd_ee_delta_pose": ("moves", ("-c", "pd_ee_delta_pose"), "state.pd_ee_delta_pose.physx_cpu"),
    "pd_ee_delta_pos": ("moves", ("-c", "pd_ee_delta_pos"), "state.pd_ee_delta_pos.physx_cpu"),
    "pd_joint_delta_pos": ("moves", ("-c", "pd_joint_delta_pos"), "state.pd_joint_delta_pos.physx_cpu"),
}
CONVERSIONS = ("pd_ee_delta_pose", "pd_ee_delta_pos", "pd_joint_delta_pos")


def _args(folder, name: str) -> list[str]:
    rec, flags, _ = REPLAYS[name]
    return ["--traj-path", str(folder / f"{rec}.h5"), "--save-traj", "--allow-failure", *flags]


@pytest.fixture(scope="module")
def replays(tmp_path_factory):
    """Record, then replay in two concurrent processes; returns the folder and each replay's outcome.

    ``python -m mani_skill_cataract.replay`` renders the rgb conversion; the env-state replay (over two worker
    processes, -n 2) and the three control-mode conversions share one more process through the module's
    ``main(argv)`` (a fresh process pays about 5 s of imports on this machine's 2 cores).
    """
    folder = tmp_path_factory.mktemp("replay")
    env = RecordEpisode(gym.make(ENV_ID, **CUT_KWARGS), output_dir=str(folder), trajectory_name="cut", save_video=False)
    for seed in CUT_SEEDS:
        _record_cut(env, seed)
    env.close()  # flushes the last episode
    env = RecordEpisode(
        gym.make(ENV_ID, **MOVES_KWARGS), output_dir=str(folder), trajectory_name="moves", save_video=False
    )
    _record_moves(env)
    env.close()

    def run(cmd):
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    in_one = ("env_states",) + CONVERSIONS
    code = "from mani_skill_cataract.replay import main\n" + "".join(f"main({_args(folder, c)!r})\n" for c in in_one)
    procs = {
        ("rgb",): run([sys.executable, "-m", "mani_skill_cataract.replay"] + _args(folder, "rgb")),
        in_one: run([sys.executable, "-c", code]),
    }
    results = {}
    for names, proc in procs.items():
        out, err = proc.communicate(timeout=400)
        for name in names:
            rec, _, suffix = REPLAYS[name]
            results[name] = (proc.returncode, out, err, folder / f"{rec}.{suffix}.h5")
    return folder, results


def _replayed(replays, name: str):
    _, results = replays
    rc, out, err, path = results[name]
    assert rc == 0, (name, err[-3000:])
    assert path.exists(), (name, sorted(p.name for p in path.parent.iterdir()))
    return path


def test_recording_lists_the_task_constants_in_env_kwargs(replays):
    folder, _ = replays
    meta = json.loads((folder / "cut.json").read_text())
    kwargs = meta["env_info"]["env_kwargs"]
    for name, value in DEFAULT_REWARD.items():
        assert kwargs[name] == value, name  # not passed to gym.make, recorded all the same
    assert kwargs["technique_rules"] == TechniqueRules().to_dict()
    assert [e["episode_seed"] for e in meta["episodes"]] == list(CUT_SEEDS)
    assert all(e["control_mode"] == "pd_joint_pos" for e in meta["episodes"])


def _dataset_names(group: h5py.Group) -> list[str]:
    names: list[str] = []
    group.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return names


def test_replay_with_env_states_reproduces_every_state_and_obs(replays):
    """Two episodes over two worker processes (-n 2): the plugin must register in the workers too.

    The replayed file's first env state is skipped: ManiSkill 3.0.1's replay_cpu_sim writes the recording's
    *second* state there (it drops the first from its list, then copies ``ori_env_states[0]``); the first obs,
    which it takes from the env after setting the first state, is compared.
    """
    folder, _ = replays
    path = _replayed(replays, "env_states")
    with h5py.File(folder / "cut.h5") as a, h5py.File(path) as b:
        assert sorted(a.keys()) == sorted(b.keys()) == [f"traj_{i}" for i in range(len(CUT_SEEDS))]
        for traj in a:
            group = a[traj]
            names = _dataset_names(group)
            assert {"env_states/tissue/removed", "env_states/task/target_sector", "obs", "actions"} <= set(names)
            for name in names:
                if name.split("/")[0] not in ("env_states", "obs", "actions", "success", "fail"):
                    continue
                first = 1 if name.startswith("env_states/") else 0
                x, y = a[traj][name][first:], b[traj][name][first:]
                if np.issubdtype(x.dtype, np.floating):
                    # Poses and velocities agree to 1e-12 (measured): each replayed step starts from a restored
                    # state, without the solver's warm-start data of the recording's own run.
                    np.testing.assert_allclose(x, y, rtol=0, atol=1e-6, err_msg=f"{traj}/{name}")
                else:  # the tissue's bit words, the counts, the target, the flags: exact
                    np.testing.assert_array_equal(x, y, err_msg=f"{traj}/{name}")
            assert a[f"{traj}/env_states/tissue/removed"][-1].any()  # the episode did cut


def test_replay_converts_state_recording_to_rgb(replays):
    folder, _ = replays
    path = _replayed(replays, "rgb")
    with h5py.File(folder / "cut.h5") as a, h5py.File(path) as b:
        n = a["traj_0/actions"].shape[0]
        for cam in CAMERAS:
            rgb = b[f"traj_0/obs/sensor_data/{cam}/rgb"]
            assert rgb.shape == (n + 1, SIZE, SIZE, 3) and rgb.dtype == np.uint8
            assert rgb[()].std() > 5  # a real picture, not a blank frame
        # The states it rendered are the recorded ones: the joint positions agree (to float32 rounding: the replay
        # steps from a restored state, which lacks the solver's warm-start data of the recording's own run).
        np.testing.assert_allclose(b["traj_0/obs/agent/qpos"][()], a["traj_0/obs"][:, :6], rtol=0, atol=1e-7)


def _final_tool_pose(make_env, h5_path, last=True):
    """Tip position (m) and rotation matrix at the end (or start) of traj_0, read by loading that env state."""
    env = make_env(**FAST, stage="low_poly")
    with h5py.File(h5_path) as f:
        state = trajectory_utils.dict_to_list_of_dicts(f["traj_0/env_states"])[-1 if last else 0]
    env.reset(seed=0)
    env.unwrapped.set_state_dict(state)
    pose = env.unwrapped.agent.tcp_pose
    return pose.p[0].double().numpy(), quaternion_to_matrix(pose.q)[0].double().numpy()


@pytest.mark.parametrize("target", ["pd_ee_delta_pose", "pd_ee_delta_pos", "pd_joint_delta_pos"])
def test_replay_converts_control_mode_and_ends_at_the_same_tool_pose(replays, make_env, target):
    """pd_joint_pos -> each mode ManiSkill 3.0.1 converts it to (not affine: replay targets only *ee* and joint
    delta modes; pd_joint_delta_pos -> pd_joint_pos crashes in ManiSkill itself).

    Tolerance: 1 um and 0.01 deg (measured: 0.004 um and 0.001 deg after 2.1 mm and 12.9 deg of motion). The
    converted run steers to the recording's joint targets, which the drive reaches within a step (natural
    frequency 316 rad/s against a 50 ms step); a converted run one step behind would be 0.1-0.2 mm off, a wrong
    rotation sign degrees off.
    pd_ee_delta_pos cannot turn the tool: there only the position is compared.
    """
    folder, _ = replays
    path = _replayed(replays, target)
    with h5py.File(folder / "moves.h5") as a, h5py.File(path) as b:
        n_rec, n_conv = a["traj_0/actions"].shape[0], b["traj_0/actions"].shape[0]
        assert n_conv == n_rec  # no step needed clipping (the recording respects the per-step limits)
        assert (
            b["traj_0/actions"].shape[1]
            == {"pd_ee_delta_pose": 6, "pd_ee_delta_pos": 3, "pd_joint_delta_pos": 6}[target]
        )
    p_rec, r_rec = _final_tool_pose(make_env, folder / "moves.h5")
    p, r = _final_tool_pose(make_env, path)
    p_start, _ = _final_tool_pose(make_env, folder / "moves.h5", last=False)
    assert np.linalg.norm(p_rec - p_start) > 1e-3  # the recording did move the tool (2.1 mm)
    assert np.linalg.norm(p - p_rec) < 1e-6, (p, p_rec)
    if target != "pd_ee_delta_pos":
        angle = np.linalg.norm(matrix_to_axis_angle(torch.from_numpy(r @ r_rec.T)[None])[0].numpy())
        assert angle < math.radians(0.01), math.degrees(angle)
