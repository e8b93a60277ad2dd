"""The PPO baseline (baselines/ppo.py): its counting and advantages on hand-made data, and short CPU smoke runs."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_finite_losses, assert_round_trip, load_baseline

from mani_skill_cataract.demos.dataset import DemoTransitions
from mani_skill_cataract.demos.files import DemoSetError
from mani_skill_cataract.demos.record import SUMMARY_KEYS

REPO = Path(__file__).resolve().parents[1]
ppo = load_baseline("ppo")
LOW, HIGH = ppo.CURRICULUM
# Tiny runs: 16-step episodes, 32-step rollouts, one evaluation episode per sector.
TINY = dict(
    num_envs=1,
    num_steps=32,
    num_minibatches=2,
    update_epochs=2,
    target_kl=None,  # every epoch runs: the number of optimizer steps is known
    max_episode_steps=16,
    num_eval_episodes=1,
    final_eval_episodes=1,
    eval_freq=32,
    total_timesteps=64,
)


def tiny(tmp_path: Path, **overrides) -> ppo.Args:
    return ppo.Args(**(TINY | dict(runs_dir=str(tmp_path)) | overrides))


def updates(args: ppo.Args, steps: int) -> int:
    """Optimizer steps of ``steps`` env steps of training."""
    return steps // (args.num_envs * args.num_steps) * args.update_epochs * args.num_minibatches


def adam_step(optimizer: torch.optim.Optimizer) -> int:
    steps = {int(state["step"]) for state in optimizer.state.values()}
    assert len(steps) == 1
    return steps.pop()


def assert_first_event_rates(summary: dict, episodes: int) -> None:
    """Each episode has exactly one outcome, taken at its first terminal event."""
    assert summary["episodes"] == episodes
    total = summary["success_rate"] + summary["fail_rate"] + summary["timeout_rate"]
    assert total == pytest.approx(1.0)
    assert sum(summary["wound_sector"].values()) == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------------ hand-made
def record(success, fail, truncated=None, target=0, opened=None, **extra):
    n = len(success)
    wound = {k: np.full(n, 0.5) for k in SUMMARY_KEYS}  # the wound's measures, per step
    return wound | dict(
        success=np.array(success, bool),
        fail=np.array(fail, bool),
        truncated=np.zeros(n, bool) if truncated is None else np.array(truncated, bool),
        reward=np.arange(1.0, n + 1),
        sector=np.arange(n),
        half=np.zeros(n, int),
        perforations=np.ones(n, int),
        in_target_sector=np.zeros(n, bool),
        target_sector=np.full(n, target),
        incision_opened=np.zeros(n, bool) if opened is None else np.array(opened, bool),
        blade_angle_deg=10.0 * np.arange(n),
        **extra,
    )


def test_a_success_after_a_failure_counts_as_a_failure():
    # Fails at step 2, "succeeds" at step 4 (a batched env runs on past an episode's end): success_once would say 1.
    out = ppo.episode_outcome(record([0, 0, 0, 0, 1, 1], [0, 0, 1, 0, 0, 0], technique_blade_angle=[0, 0, 1, 1, 1, 1]))
    assert (out["success"], out["fail"], out["timeout"]) == (False, True, False)
    assert out["length"] == 3 and out["ret"] == 1 + 2 + 3 and out["sector"] == 2
    assert out["technique_blade_angle"] is True


def test_a_success_as_the_first_event_counts_even_if_a_failure_follows():
    out = ppo.episode_outcome(record([0, 1, 0, 0], [0, 0, 1, 1], technique_blade_angle=[0, 0, 1, 1]))
    assert (out["success"], out["fail"], out["timeout"]) == (True, False, False)
    assert out["length"] == 2 and out["ret"] == 3 and out["technique_blade_angle"] is False


def test_an_outcome_carries_the_incision_summary_of_the_demonstration_sets():
    out = ppo.episode_outcome(
        record([0, 0, 1, 1], [0, 0, 0, 0], opened=[0, 1, 1, 1], technique_blade_angle=[0, 0, 1, 1], target=4)
    )
    incision = out["incision"]
    assert set(incision) == set(SUMMARY_KEYS) | {"blade_angle_deg", "flags", "success", "fail", "steps"}
    assert incision["blade_angle_deg"] == 10.0  # when the wound opened (step 1), not at the end
    assert incision["flags"] == ["blade_angle"] and incision["sector"] == 2 and incision["steps"] == 3
    assert incision["success"] and not incision["fail"] and out["target_sector"] == 4
    never = ppo.episode_outcome(record([0, 0], [0, 0], truncated=[0, 1]))["incision"]
    assert never["blade_angle_deg"] is None and never["flags"] == []


def test_the_time_limit_ends_an_episode_with_neither():
    out = ppo.episode_outcome(record([0, 0, 0, 1], [0, 0, 0, 0], truncated=[0, 0, 1, 1]))
    assert (out["success"], out["fail"], out["timeout"], out["length"]) == (False, False, True, 3)


def test_summary_rates_come_from_the_first_events():
    records = [
        record([0, 0, 1], [0, 1, 0], target=0),  # failure, then a late success
        record([1, 0, 0], [0, 0, 1], target=0),  # success, then a late failure
        record([0, 0, 0], [0, 0, 0], truncated=[0, 0, 1], target=3),
        record([0, 1, 1], [0, 0, 0], target=3),
    ]
    summary = ppo.summarize([ppo.episode_outcome(r) for r in records])
    assert summary["success_rate"] == 0.5 and summary["fail_rate"] == 0.25 and summary["timeout_rate"] == 0.25
    assert summary["success_rate_by_target"]["right_1"] == 0.5 and summary["success_rate_by_target"]["left_1"] == 0.5
    assert math.isnan(summary["success_rate_by_target"]["right_2"])  # no episode aimed there
    # Wounds' sectors at the events: steps 1, 0, 2, 1 (the hand-made sector of step t is t).
    assert summary["wound_sector"]["right_2"] == 0.5 and summary["wound_sector"]["right_1"] == 0.25


def test_gae_bootstraps_a_truncation_but_not_a_termination():
    gamma, lam = 0.9, 0.5
    rewards = torch.tensor([[1.0, 1.0], [0.0, 0.0]])
    values = torch.tensor([[0.5, 0.5], [2.0, 2.0]])
    # Env 0: step 0 goes on to step 1, whose episode is truncated (its final observation's value: 4). Env 1: step 0
    # terminates (a final value of 0: no bootstrap), step 1 goes on past the rollout (the next observation's value: 3).
    dones = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    final_values = torch.tensor([[0.0, 0.0], [4.0, 0.0]])
    next_values = ppo.next_state_values(values, torch.tensor([7.0, 3.0]), dones, final_values)
    assert next_values.tolist() == [[2.0, 0.0], [4.0, 3.0]]
    adv = ppo.compute_gae(rewards, values, next_values, dones, gamma, lam)
    d1 = 0.0 + gamma * 4.0 - 2.0
    assert adv[1, 0] == pytest.approx(d1)
    assert adv[0, 0] == pytest.approx(1.0 + gamma * 2.0 - 0.5 + gamma * lam * d1)
    assert adv[0, 1] == pytest.approx(1.0 - 0.5)  # no bootstrap, and the next episode's advantage is cut off
    assert adv[1, 1] == pytest.approx(0.0 + gamma * 3.0 - 2.0)


def _trajectory(num_envs: int) -> list:
    """Env 0's observations, rewards, ends and final info over 4 steps of a 3-step time limit (an autoreset)."""
    envs = ppo.TrainEnvs(ppo.Args(num_envs=num_envs, max_episode_steps=3), HIGH, torch.device("cpu"))
    try:
        kind = type(envs.envs).__name__
        steps = [(kind, envs.reset(seed=3)["state"][0])]
        action = torch.zeros(num_envs, envs.action_dim)
        action[:, 0], action[:, 2] = 0.5, -1.0  # toward the eye, so the steps differ
        for _ in range(4):
            obs, reward, terminated, truncated, finished = envs.step(action)
            end = None
            if finished is not None:
                end = finished.obs["state"][0], {k: np.asarray(v[0], dtype=float) for k, v in finished.info.items()}
            steps.append((obs["state"][0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), end))
        return steps
    finally:
        envs.close()


def test_the_batched_env_and_the_cpu_workers_run_the_same_episodes():
    """One env runs through ManiSkillVectorEnv, the GPU's code path; two through CPU worker processes. On the same
    seed, env 0 sees the same observations and rewards, the time limit ends its episode at step 3 in both, with the
    same final observation and info, and the next episode starts the same."""
    batched, workers = _trajectory(1), _trajectory(2)
    assert (batched[0][0], workers[0][0]) == ("ManiSkillVectorEnv", "AsyncVectorEnv")
    assert torch.equal(batched[0][1], workers[0][1])
    for step, (one, two) in enumerate(zip(batched[1:], workers[1:]), start=1):
        assert torch.equal(one[0], two[0]), step
        assert one[1:4] == two[1:4] and one[2:4] == (False, step == 3), step
        assert (one[4] is None, two[4] is None) == (step != 3, step != 3), step
    (final_obs, info), (final_obs_workers, info_workers) = batched[3][4], workers[3][4]
    assert torch.equal(final_obs, final_obs_workers) and not torch.equal(final_obs, batched[3][0])  # not the reset obs
    assert info.keys() == info_workers.keys() >= {"success", "fail", "elapsed_steps", "sector", "technique_blunt_tear"}
    assert all(np.allclose(info[k], info_workers[k], rtol=1e-6, atol=0) for k in info), info
    assert info["elapsed_steps"] == 3


# ------------------------------------------------------------------------------------------------------ smoke runs
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("ppo_runs")


@pytest.fixture(scope="module")
def state_run(runs):
    """State observations on 2 CPU worker processes, 2 x 64 steps per rollout, with evaluations and checkpoints."""
    args = tiny(runs, num_envs=2, num_steps=64, eval_freq=128, total_timesteps=256)
    return args, ppo.train(args)


def test_state_run_on_two_workers(state_run):
    args, result = state_run
    assert result.global_step == 256 and result.env_id == LOW
    assert result.optimizer_steps == updates(args, 256) == adam_step(result.optimizer)
    assert_finite_losses(result)
    assert_round_trip(result)
    assert [e["step"] for e in result.evaluations] == [128, 256]
    assert_first_event_rates(result.final, 6)
    report = json.loads((result.run_dir / "final_eval.json").read_text())
    assert report["summary"] == result.final and report["global_step"] == 256 and report["sps"] > 0
    assert {p.name for p in result.run_dir.glob("ckpt_*.pt")} == {"ckpt_128.pt", "ckpt_256.pt"}
    assert list(result.run_dir.glob("events.out.tfevents.*"))


def test_the_kl_target_stops_an_epoch_after_the_minibatch_that_passes_it(tmp_path):
    # The first minibatch starts at ratio 1 (KL 0); the second, after one Adam step, is past any positive target:
    # its step is the last. Checked only after each epoch, all four minibatches of the first epoch would run.
    args = tiny(tmp_path, num_minibatches=4, target_kl=1e-12, total_timesteps=32, eval_freq=10**6, save_model=False)
    result = ppo.train(args)
    assert result.optimizer_steps == 2 == adam_step(result.optimizer)


def test_pixels_at_tiny_sensors(runs):
    argv = ["--obs-mode", "rgb", "--sensor-size", "16", "--runs-dir", str(runs / "rgb"), "--target-kl", "None"]
    argv += ["--capture-video"]
    for key, value in (TINY | dict(num_steps=16, total_timesteps=32, eval_freq=32, max_episode_steps=8)).items():
        if key not in ("target_kl",):
            argv += [f"--{key.replace('_', '-')}", str(value)]
    result = ppo.main(argv)
    assert result.agent.encoder is not None and result.agent.config["image_shape"] == (9, 16, 16)
    assert result.agent.config["state_dim"] == 17  # tcp pose (7), blade axes (9) and edge distance (1)
    assert_finite_losses(result)
    assert_round_trip(result)
    assert_first_event_rates(result.final, 6)
    videos = result.run_dir / "videos"
    assert {p.name for p in (videos / "final").glob("*.mp4")} == {f"{name}.mp4" for name in ppo.SECTOR_NAMES}
    assert (videos / "step_32" / "right_1.mp4").stat().st_size > 0


def test_fine_tuning_starts_from_the_checkpoints_policy(state_run, runs):
    _, source = state_run
    ckpt = ppo.load_checkpoint(source.run_dir / "final.pt")
    # With a zero learning rate the weights cannot move: they end where the checkpoint put them.
    args = tiny(runs / "finetune", checkpoint=str(source.run_dir / "final.pt"), learning_rate=0.0)
    result = ppo.train(args)
    assert result.start_step == 0 and result.optimizer_steps == updates(args, 64) == adam_step(result.optimizer)
    params = dict(result.agent.named_parameters())
    for key, value in ckpt["agent"].items():
        if key in params:
            assert torch.equal(params[key].detach(), value), key
    # The state statistics came along too, and stay (the policy was fitted to them) unless asked to go on.
    count = float(ckpt["agent"]["state_norm.count"])
    assert float(result.agent.state_norm.count) == pytest.approx(count)
    assert_finite_losses(result)
    on = ppo.train(dataclasses.replace(args, run_dir=str(runs / "finetune_on"), freeze_state_norm=False))
    assert float(on.agent.state_norm.count) == pytest.approx(count + 64)
    # Resumed without --checkpoint (as baselines/study.py resumes), the run keeps its frozen statistics.
    again = dataclasses.replace(args, checkpoint=None, resume=str(result.run_dir / "ckpt_32.pt"), total_timesteps=96)
    assert float(ppo.train(again).agent.state_norm.count) == pytest.approx(count)


def test_a_low_poly_checkpoint_fine_tunes_in_high_poly_with_its_rotation_released(state_run, runs):
    _, source = state_run
    ckpt = ppo.load_checkpoint(source.run_dir / "final.pt")
    args = tiny(runs / "to_high", env_id=HIGH, checkpoint=str(source.run_dir / "final.pt"), learning_rate=0.0)
    log_std = ppo.train(args).agent.actor_logstd.detach()[0]
    assert torch.equal(log_std[:3], ckpt["agent"]["actor_logstd"][0, :3])
    assert log_std[3:].tolist() == [args.released_log_std] * 3


@pytest.fixture(scope="module")
def curriculum_run(runs):
    """Threshold 0: the first evaluation (at 32 steps) moves the curriculum on; 64 more steps in high poly."""
    args = tiny(runs, curriculum=True, curriculum_threshold=0.0, total_timesteps=96)
    return args, ppo.train(args)


def test_the_curriculum_switches_after_the_first_evaluation(curriculum_run):
    args, result = curriculum_run
    assert [(e["step"], e["env_id"]) for e in result.evaluations] == [(32, LOW), (64, HIGH), (96, HIGH)]
    assert result.phase == 1 and result.env_id == HIGH
    # One optimizer throughout: its step count runs on across the switch.
    assert result.optimizer_steps == updates(args, 96) == adam_step(result.optimizer)
    assert ppo.load_checkpoint(result.run_dir / "ckpt_32.pt")["progress"]["phase"] == 1
    # Low poly held the rotation: its policy never sampled it, and enters high poly turning little.
    held = ppo.load_checkpoint(result.run_dir / "ckpt_32.pt")["agent"]["actor_logstd"][0]
    assert torch.equal(held[3:], torch.full((3,), args.init_log_std))
    log_std = result.agent.actor_logstd.detach()[0]
    assert log_std[3:].tolist() == pytest.approx([args.released_log_std] * 3, abs=0.01)
    assert log_std[:3].tolist() == pytest.approx([args.init_log_std] * 3, abs=0.01)
    assert result.agent.moved.tolist() == [[1.0] * 6]
    # A checkpoint saved as the stage moved on was trained in the stage before.
    assert ppo.trained_env_id(ppo.load_checkpoint(result.run_dir / "ckpt_32.pt")) == LOW
    assert ppo.trained_env_id(ppo.load_checkpoint(result.run_dir / "final.pt")) == HIGH
    assert json.loads((result.run_dir / "final_eval.json").read_text())["env_id"] == HIGH
    assert_finite_losses(result)
    assert_round_trip(result)
    assert_first_event_rates(result.final, 6)


def test_resume_continues_the_run(curriculum_run):
    args, first = curriculum_run
    saved = ppo.load_checkpoint(first.run_dir / "final.pt")
    resumed_args = tiny(
        Path(args.runs_dir), curriculum=True, resume=str(first.run_dir / "final.pt"), total_timesteps=128
    )
    result = ppo.train(resumed_args)
    assert result.run_dir == first.run_dir  # the same run folder
    assert result.start_step == saved["progress"]["global_step"] == 96 and result.global_step == 128
    assert result.phase == 1 and result.env_id == HIGH and [e["env_id"] for e in result.evaluations] == [HIGH]
    assert result.optimizer_steps == updates(args, 128) == adam_step(result.optimizer)
    assert_finite_losses(result)
    assert_round_trip(result)


def test_held_action_dims_are_neither_sampled_nor_in_the_log_probability():
    assert ppo.held_action_dims(LOW, 6) == (3, 4, 5) and ppo.held_action_dims(HIGH, 6) == ()
    torch.manual_seed(0)
    agent = ppo.Agent(state_dim=4, action_dim=6)
    agent.hold((3, 4, 5))
    obs = dict(state=torch.randn(8, 4))
    action, logprob, entropy, _ = agent.get_action_and_value(obs)
    assert torch.equal(action[:, 3:], torch.zeros(8, 3)) and bool((action[:, :3] != 0).all())
    assert torch.equal(agent.act(obs)[:, 3:], torch.zeros(8, 3))
    other = action.clone()
    other[:, 3:] = torch.randn(8, 3)  # what the env ignores does not change the policy's probability
    assert torch.equal(agent.get_action_and_value(obs, other)[1], logprob)
    assert entropy.tolist() == pytest.approx([3 * 0.5 * math.log(2 * math.pi * math.e)] * 8)
    agent.hold(())
    assert agent.get_action_and_value(obs, other)[1].ne(logprob).all()


# ------------------------------------------------------------------------------------------------------ warm start
def test_behaviour_cloning_fits_the_demonstrations(surgeon_set):
    args = ppo.Args(bc_demos=(str(surgeon_set),), bc_steps=600, reward_mode="normalized_technique_dense")
    data = DemoTransitions(surgeon_set, "state", "pd_ee_delta_pose")
    agent = ppo.Agent(data.obs.shape[1], data.actions.shape[1])
    target = data.actions.float().clamp(-1, 1)

    def action_mse():
        with torch.no_grad():
            return float(((agent.act(dict(state=data.obs.float()), deterministic=True) - target) ** 2).mean())

    before = action_mse()
    losses = ppo.behaviour_clone(agent, args, ppo.load_demos(args, HIGH, data.obs.shape[1], torch.device("cpu")))
    assert losses["transitions"] == len(data) and math.isfinite(losses["value_loss"])
    assert action_mse() < 0.6 * before
    assert torch.allclose(agent.actor_logstd, torch.full_like(agent.actor_logstd, args.bc_log_std))
    assert float(agent.state_norm.count) > len(data) - 1  # the statistics start from the demonstrations'


def test_a_warm_started_run_trains_on(surgeon_set, tmp_path):
    args = tiny(
        tmp_path,
        env_id=HIGH,
        bc_demos=(str(surgeon_set),),
        bc_steps=20,
        reward_mode="normalized_technique_dense",
        total_timesteps=32,
    )
    result = ppo.train(args)
    assert_finite_losses(result)
    assert_round_trip(result)
    assert [e["step"] for e in result.evaluations] == [0, 32]  # the clone alone, then after PPO
    assert result.evaluations[0]["summary"]["episodes"] == 6
    # the state statistics stay the demonstrations' (the clone was fitted to them): the rollout did not move them
    demos = DemoTransitions(surgeon_set, "state", "pd_ee_delta_pose")
    assert float(result.agent.state_norm.count) == pytest.approx(len(demos), abs=1e-3)
    unfrozen = ppo.train(dataclasses.replace(args, freeze_state_norm=False, runs_dir=str(tmp_path / "unfrozen")))
    assert float(unfrozen.agent.state_norm.count) == pytest.approx(len(demos) + 32, abs=1e-3)


def test_the_curriculum_clones_each_stages_own_demonstrations_at_its_start(surgeon_set, tmp_path):
    """A high-poly set: low poly trains from scratch (no clone, no cloning term, its state statistics learned from its
    rollouts); at the switch the policy is cloned on the set from the low-poly weights, its statistics are kept from
    then on, and the cloning term starts at its full weight. A resume after the clone does not clone again; one from
    the checkpoint saved as the stage moved on does, as the run did."""
    args = tiny(
        tmp_path,
        curriculum=True,
        curriculum_threshold=0.0,
        bc_demos=(str(surgeon_set),),
        bc_steps=20,
        bc_coef=0.5,
        bc_coef_decay=0.5,
        reward_mode="normalized_technique_dense",
        total_timesteps=96,
    )
    result = ppo.train(args)
    assert [(e["step"], e["env_id"]) for e in result.evaluations] == [(32, LOW), (32, HIGH), (64, HIGH), (96, HIGH)]
    assert [(row["step"], row["bc_coef"]) for row in result.losses] == [(32, 0.5), (64, 0.5), (96, 0.25)]
    assert result.losses[0]["bc_loss"] == 0 and all(row["bc_loss"] > 0 for row in result.losses[1:])
    switch = ppo.load_checkpoint(result.run_dir / "ckpt_32.pt")  # saved as the curriculum moved on: low poly's policy
    final = ppo.load_checkpoint(result.run_dir / "final.pt")
    assert not switch["progress"]["frozen_norm"] and final["progress"]["frozen_norm"]
    demos = DemoTransitions(surgeon_set, "state", "pd_ee_delta_pose")
    count = float(switch["agent"]["state_norm.count"])
    assert count > 1 and float(result.agent.state_norm.count) == pytest.approx(count + len(demos), abs=1e-3)
    assert switch["agent"]["actor_logstd"][0, :3].tolist() == pytest.approx([args.init_log_std] * 3, abs=0.05)
    # the clone set every dim's log-std, the rotation that low poly held too; PPO's updates since moved it little
    assert result.agent.actor_logstd[0].tolist() == pytest.approx([args.bc_log_std] * 6, abs=0.05)
    assert_finite_losses(result)

    after = ppo.train(dataclasses.replace(args, resume=str(result.run_dir / "final.pt"), total_timesteps=128))
    assert [(e["step"], e["env_id"]) for e in after.evaluations] == [(128, HIGH)]  # no second clone
    assert float(after.agent.state_norm.count) == pytest.approx(count + len(demos), abs=1e-3)
    again = ppo.train(dataclasses.replace(args, resume=str(result.run_dir / "ckpt_32.pt")))
    assert [(e["step"], e["env_id"]) for e in again.evaluations] == [(32, HIGH), (64, HIGH), (96, HIGH)]
    # a run whose budget ends at the switch clones, trains no further and saves that: its resume goes on from the clone
    edge = ppo.train(dataclasses.replace(args, total_timesteps=32, runs_dir=str(tmp_path / "edge")))
    assert [(e["step"], e["env_id"]) for e in edge.evaluations] == [(32, LOW), (32, HIGH)]
    edge_on = ppo.train(dataclasses.replace(args, resume=str(edge.run_dir / "final.pt"), total_timesteps=64))
    assert [(e["step"], e["env_id"]) for e in edge_on.evaluations] == [(64, HIGH)]


def test_the_cloning_term_keeps_ppo_near_the_demonstrations(surgeon_set, tmp_path):
    # Same seed, same warm start, same rollouts' worth of updates; with the DAPG term the mean action stays nearer
    # the surgeon's than without it, and the term's weight decays as asked.
    data = DemoTransitions(surgeon_set, "state", "pd_ee_delta_pose")
    target = data.actions.float().clamp(-1, 1)
    mse, runs = {}, {}
    for coef in (0.0, 2.0):
        args = tiny(
            tmp_path / f"coef_{coef}",
            env_id=HIGH,
            bc_demos=(str(surgeon_set),),
            bc_steps=300,
            bc_coef=coef,
            bc_coef_decay=0.5,
            learning_rate=3e-3,
            reward_mode="normalized_technique_dense",
            total_timesteps=96,
        )
        runs[coef] = result = ppo.train(args)
        with torch.no_grad():
            mse[coef] = float(
                ((result.agent.act(dict(state=data.obs.float()), deterministic=True) - target) ** 2).mean()
            )
    assert mse[2.0] < mse[0.0]
    assert [row["bc_coef"] for row in runs[2.0].losses] == [2.0, 1.0, 0.5]
    assert all(row["bc_loss"] > 0 for row in runs[2.0].losses)
    assert all(row["bc_loss"] == 0 for row in runs[0.0].losses)


def test_warm_starts_that_do_not_fit_are_refused(surgeon_set, tmp_path):
    cpu = torch.device("cpu")
    with pytest.raises(
        DemoSetError,
        match="not --reward-mode normalized_dense; convert the recorded set .* --reward-mode normalized_dense",
    ):
        ppo.load_demos(ppo.Args(bc_demos=(str(surgeon_set),), reward_mode="normalized_dense"), HIGH, 7, cpu)
    args = ppo.Args(bc_demos=(str(surgeon_set),), reward_mode="normalized_technique_dense", observe_target=True)
    with pytest.raises(
        DemoSetError, match="states have .* numbers, CataractIncisionHighPoly-v1's 7 .*--observe-target"
    ):
        ppo.load_demos(args, HIGH, 7, cpu)
    with pytest.raises(DemoSetError, match="its observations are 'none', not obs_mode='state'"):  # as recorded
        ppo.load_demos(ppo.Args(bc_demos=(str(REPO / "demos" / "right_2-high_poly.h5"),)), HIGH, 7, cpu)


def test_demonstration_starts_train_and_are_counted_apart(tmp_path):
    """Every training episode starts from a recorded state (fraction 1): the run trains on them, none counts as the
    sampled policy's own-start success, and the evaluation starts from the env's own resets (one per sector)."""
    high_set = str(REPO / "demos" / "right_2-high_poly.h5")
    result = ppo.train(tiny(tmp_path, env_id=HIGH, demo_starts=(high_set,), demo_start_fraction=1.0))
    assert_finite_losses(result)
    assert result.training == []
    assert_first_event_rates(result.final, 6)


# ------------------------------------------------------------------------------------------------------ own target
def test_a_chosen_target_is_valued_by_the_returns_of_its_episodes():
    choice = ppo.TargetChoice(num_envs=2, explore=0.0, device=torch.device("cpu"))
    told = lambda sectors: torch.nn.functional.one_hot(torch.tensor(sectors), 6).float()  # noqa: E731
    # Two rollouts of 3 steps. Env 0: an episode in sector 4 over steps 0-1 (return 1.5), then one in sector 1 that
    # ends in the second rollout (return 0.5 + 0.25 + 0.25 = 1.0, carried over). Env 1: sector 2 throughout (return
    # -2.0, ending at the second rollout's second step).
    states = torch.stack([told([4, 2]), told([4, 2]), told([1, 2])])
    rewards = torch.tensor([[1.0, -1.0], [0.5, -0.5], [0.5, 0.0]])
    dones = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    choice.record(rewards, dones, states)
    assert choice.counts.tolist() == [0, 0, 0, 0, 1, 0] and choice.values[4] == pytest.approx(1.5)
    rewards, dones = torch.tensor([[0.25, 0.0], [0.25, -0.5], [0.0, 0.0]]), torch.tensor([[0, 0], [1, 1], [0, 0.0]])
    choice.record(rewards, dones, torch.stack([told([1, 2])] * 3))
    assert choice.counts.tolist() == [0, 1, 1, 0, 1, 0]
    assert choice.values[1] == pytest.approx(1.0) and choice.values[2] == pytest.approx(-2.0)
    assert choice.best() == 4  # the highest value among the tried sectors: the greedy choice
    assert choice.evaluated() == 4  # chosen as often as sectors 1 and 2 (once each), and valued higher
    choice.returns += 3.0  # episodes under way
    choice.start()
    assert choice.current.tolist() == [0, 0]  # training: untried sectors first
    assert choice.returns.tolist() == [0.0, 0.0]  # fresh envs (a stage's, a resumed run's): no return carried
    choice.counts[[0, 3, 5]] = 1
    choice.start()
    assert choice.current.tolist() == [4, 4]  # then, without exploration, every new episode in the best
    obs = choice.write(dict(state=torch.zeros(2, 10)))
    assert obs["state"][:, -6:].argmax(1).tolist() == [4, 4] and obs["state"][:, :4].abs().sum() == 0
    # A new episode's value weighs in at least RATE: the values follow a policy that changes.
    choice.counts[4] = 100
    choice.record(torch.tensor([[0.5, 0.0]]), torch.tensor([[1.0, 0.0]]), told([4, 2])[None])
    assert choice.values[4] == pytest.approx(1.5 + ppo.TargetChoice.RATE * (0.5 - 1.5))
    # Evaluations follow the count, not a late crossing of two values.
    choice.values[1] = 5.0
    assert choice.best() == 1 and choice.evaluated() == 4
    torch.manual_seed(0)
    exploring = ppo.TargetChoice(num_envs=600, explore=1.0, device=torch.device("cpu"))
    exploring.start()
    assert np.bincount(exploring.current.numpy(), minlength=6).min() > 60  # uniform over the six


# ------------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(env_id="PickCube-v1"), "--env-id 'PickCube-v1' is not a task of this package; accepted: .*LowPoly"),
        (dict(control_mode="pd_ee_target"), "--control-mode 'pd_ee_target' is not accepted; give one of pd_ee_delta"),
        (dict(curriculum=True, control_mode="pd_joint_pos"), "not accepted with --curriculum"),
        (dict(total_timesteps=0), "--total-timesteps 0 is not accepted: give at least 1"),
        (dict(eval_freq=-5), "--eval-freq -5 is not accepted"),
        (dict(max_train_minutes=0.0), "--max-train-minutes 0.0 must be positive"),
        (dict(num_minibatches=3), "--num-minibatches 3 must divide"),
        (dict(bc_coef=0.5), "--bc-coef 0.5 needs demonstrations to clone: give --bc-demos"),
        (dict(bc_demos=("x.h5",), obs_mode="rgb"), "--bc-demos needs --obs-mode state \\(got 'rgb'\\)"),
        (dict(bc_coef=-1.0), "--bc-coef -1.0 / --bc-coef-decay 1.0: give >= 0 / in"),
        (dict(demo_start_fraction=0.0), "fraction=0.0 is not accepted; give a number in"),
        (
            dict(env_id=HIGH, demo_starts=(str(REPO / "demos" / "right_2-low_poly.h5"),)),
            "right_2-low_poly.h5: recorded in stage 'low_poly'; this run trains \\['high_poly'\\]",
        ),
        (
            dict(env_id=HIGH, bc_demos=(str(REPO / "demos" / "right_2-low_poly.h5"),)),
            "--bc-demos .*right_2-low_poly.h5: recorded in stage 'low_poly'; this run trains \\['high_poly'\\]",
        ),
        (dict(choose_target=True), "--choose-target needs --observe-target"),
        (dict(observe_target=True, target_explore=1.5), "--target-explore 1.5 is not accepted: give a share in"),
        (
            dict(observe_target=True, choose_target=True, demo_starts=(str(REPO / "demos" / "right_2-low_poly.h5"),)),
            "--choose-target with --demo-starts is not accepted",
        ),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        ppo.train(tiny(tmp_path, **overrides))
    assert not any(tmp_path.iterdir())  # no run folder was made


def test_a_checkpoint_of_other_shapes_is_refused(state_run, tmp_path):
    # The state run's policy (low poly state) into a pixel run: another observation, never a silent restart.
    args = tiny(tmp_path, checkpoint=str(state_run[1].run_dir / "final.pt"), obs_mode="rgb", sensor_size=16)
    with pytest.raises(ValueError, match="final.pt: its policy takes state .* this run's env has state"):
        ppo.train(args)


# ------------------------------------------------------------------------------------------------------ learning
def test_ppo_learns_the_low_poly_stage_well_above_random(tmp_path):
    """24k env steps (about 1.5 minutes here) on the technique reward: the sampled policy's episodes succeed far
    more often than at the start, when it acts at random. Seed 2: of the four seeds benchmarked (README), the
    sampled policy succeeds in most episodes by 24k env steps in two (seeds 2 and 4; 0.1-0.2 in seeds 1 and 3)."""
    args = ppo.Args(
        seed=2,
        runs_dir=str(tmp_path),
        total_timesteps=24_576,
        eval_freq=10**9,  # no evaluation until the final one
        final_eval_episodes=1,
        save_model=False,
    )
    result = ppo.train(args)
    assert_finite_losses(result)
    first, last = result.training[:2], result.training[-3:]

    def rate(rows):
        return sum(r["success_rate"] * r["episodes"] for r in rows) / sum(r["episodes"] for r in rows)

    assert rate(last) >= 0.4 and rate(last) >= 3 * rate(first) + 0.1, (rate(first), rate(last))
