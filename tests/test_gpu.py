"""GPU simulation, rendering and the baselines' batched path (skipped without CUDA; benchmarks/gpu_check.py adds
images and throughput)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest
import torch
from helpers import assert_finite_losses, assert_round_trip, load_baseline

import mani_skill_cataract  # noqa: F401
from mani_skill_cataract.anatomy import EyeParams, build_geometry, tissue_at
from mani_skill_cataract.surgeons import ReferenceSurgeon

ppo = load_baseline("ppo")
gail = load_baseline("gail")
LOW, HIGH = ppo.CURRICULUM
RIGHT_2_HIGH = str(Path(__file__).resolve().parents[1] / "demos" / "right_2-high_poly.h5")
# 16 sub-scenes, 16-step episodes and rollouts: 256 env steps a rollout; 4 evaluation sub-scenes.
GPU_RUN = dict(
    sim_backend="physx_cuda",
    num_envs=16,
    num_steps=16,
    num_minibatches=2,
    update_epochs=2,
    target_kl=None,
    max_episode_steps=16,
    num_eval_envs=4,
    num_eval_episodes=2,
    final_eval_episodes=1,
    eval_freq=256,
    total_timesteps=512,
)

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


@pytest.fixture(scope="module")
def gpu_env():
    env = gym.make("CataractIncision-v1", num_envs=4, sim_backend="physx_cuda", obs_mode="rgb+segmentation")
    yield env
    env.close()


def test_batched_rgb_obs_live_on_the_gpu(gpu_env):
    obs, _ = gpu_env.reset(seed=0)
    for cam in ("top", "side", "corner"):
        rgb = obs["sensor_data"][cam]["rgb"]
        assert rgb.shape == (4, 128, 128, 3) and rgb.dtype == torch.uint8 and rgb.device.type == "cuda"
    obs, *_ = gpu_env.step(torch.zeros((4,) + gpu_env.unwrapped.single_action_space.shape, device="cuda"))
    assert obs["extra"]["edge_to_eye_distance_m"].shape == (4, 1)


def test_partial_reset_changes_only_those_envs(gpu_env):
    gpu_env.reset(seed=0)
    u = gpu_env.unwrapped
    before = u.agent.tcp_pose.raw_pose.clone()
    gpu_env.reset(options=dict(env_idx=torch.tensor([1, 3], device="cuda")))
    changed = (u.agent.tcp_pose.raw_pose - before).abs().amax(dim=1) > 1e-6
    assert changed.tolist() == [False, True, False, True]


def test_the_surgeon_plans_again_only_the_envs_reset_alone(gpu_env):
    gpu_env.reset(seed=0)
    surgeon = ReferenceSurgeon(gpu_env)
    for _ in range(60):
        gpu_env.step(surgeon.act())
    assert not (surgeon.phase == 0).any()  # every env past its approach
    gpu_env.reset(options=dict(env_idx=torch.tensor([1, 3], device="cuda")))
    surgeon.act()
    assert (surgeon.phase == 0).tolist() == [False, True, False, True]  # those start over, the others go on


def test_tissue_labels_agree_between_cpu_and_cuda():
    p = EyeParams()
    pts = (torch.rand(1, 100_000, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.026
    cpu = tissue_at(build_geometry(p), pts)
    gpu = tissue_at(build_geometry(p, device="cuda"), pts.cuda()).cpu()
    assert (cpu != gpu).float().mean() < 1e-4  # float32 rounding exactly at boundaries only


def assert_trained_on_the_gpu(result, steps: int) -> None:
    assert result.global_step == steps
    assert next(result.agent.parameters()).device.type == "cuda"
    assert_finite_losses(result)
    assert result.final["episodes"] == 6  # one per sector, from 4 evaluation sub-scenes
    assert_round_trip(result)


def test_ppo_trains_on_the_batched_gpu_env_with_demonstration_starts(tmp_path):
    """High poly, half the episodes started from recorded states: DemoStarts on the GPU's partial resets."""
    args = ppo.Args(runs_dir=str(tmp_path), env_id=HIGH, demo_starts=(RIGHT_2_HIGH,), **GPU_RUN)
    result = ppo.train(args)
    assert_trained_on_the_gpu(result, 512)
    assert [e["step"] for e in result.evaluations] == [256, 512]


def test_the_curriculum_switches_stages_on_the_gpu(tmp_path):
    args = ppo.Args(runs_dir=str(tmp_path), curriculum=True, curriculum_threshold=0.0, **GPU_RUN)
    result = ppo.train(args)
    assert_trained_on_the_gpu(result, 512)
    assert [(e["step"], e["env_id"]) for e in result.evaluations] == [(256, LOW), (512, HIGH)]


def test_gail_adapts_on_the_batched_gpu_env(surgeon_set, tmp_path):
    args = gail.Args(demos=str(surgeon_set), agent="HighAdapt", runs_dir=str(tmp_path), **GPU_RUN)
    result = gail.train(args)
    assert_trained_on_the_gpu(result, 512)
    assert set(ppo.load_checkpoint(result.run_dir / "final.pt")["reward_model"]) == {"disc", "optimizer"}
