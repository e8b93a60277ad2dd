"""baselines/gail.py: the discriminator, the reward mix of the paper's four agents, a short adaptation run, bad input."""

from __future__ import annotations

import json
import math

import pytest
import torch
from helpers import assert_finite_losses, load_baseline

from mani_skill_cataract.demos.files import DemoSetError

gail = load_baseline("gail")
ppo = gail.ppo


def test_the_discriminator_tells_the_surgeon_from_random_actions(surgeon_set):
    args = gail.Args(demos=str(surgeon_set), disc_epochs=1, disc_minibatch=128, disc_learning_rate=1e-3)
    states, actions = gail.demo_pairs(args, surgeon_set, torch.device("cpu"))
    model = gail.GailReward(args, states, actions)
    agent = ppo.Agent(states.shape[1], actions.shape[1])
    agent.state_norm.update(states)
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)  # the discriminator's own minibatches
    for _ in range(150):  # rollouts of the surgeon's states with random actions
        rows = torch.randint(len(states), (512,), generator=g)
        random_actions = torch.rand(512, actions.shape[1], generator=g) * 2 - 1
        logs = model.update(agent, states[rows], random_actions)
    # The gradient penalty keeps D from saturating: a clear margin, not certainty.
    assert logs["d_expert"] > 0.65 and logs["d_policy"] < 0.35, logs
    with torch.no_grad():
        expert = model.gail_reward(model.disc(model.inputs(agent, states, actions)))
        noise = model.gail_reward(model.disc(model.inputs(agent, states, torch.rand_like(actions) * 2 - 1)))
    assert expert.mean() > 0 > noise.mean()  # the logit reward: positive like the surgeon, negative unlike


def test_the_discriminator_never_sees_the_target_sector():
    # With --observe-target the state ends in the target's one-hot: the surgeon's always names the surgeon's
    # sector, the policy's the env's draw. D must judge the rest alone.
    args = gail.Args(observe_target=True, disc_epochs=1)
    g = torch.Generator().manual_seed(0)
    states, actions = torch.randn(64, 10, generator=g), torch.rand(64, 6, generator=g) * 2 - 1
    states[:, -6:] = torch.eye(6)[1]
    model = gail.GailReward(args, states, actions)
    agent = ppo.Agent(10, 6)
    assert model.disc.net[0].in_features == 4 + 6
    told_otherwise = states.clone()
    told_otherwise[:, -6:] = torch.eye(6)[4]
    with torch.no_grad():
        torch.testing.assert_close(
            model.disc(model.inputs(agent, states, actions)), model.disc(model.inputs(agent, told_otherwise, actions))
        )
    assert gail.GailReward(gail.Args(), states, actions).disc.net[0].in_features == 10 + 6


@pytest.mark.parametrize(
    "agent, weights",
    [("NonAdapt", (0, 1)), ("BalancedAdapt", (0.5, 0.5)), ("HighAdapt", (0.7, 0.3)), ("PurelyAdapt", (1, 0))],
)
@pytest.mark.parametrize("form", ["logit", "positive"])
def test_the_reward_mix_follows_its_formula(surgeon_set, agent, weights, form):
    args = gail.Args(demos=str(surgeon_set), agent=agent, gail_reward=form, disc_epochs=1)
    assert gail.mix(args) == weights
    states, actions = gail.demo_pairs(args, surgeon_set, torch.device("cpu"))
    model = gail.GailReward(args, states, actions)
    agent_net = ppo.Agent(states.shape[1], actions.shape[1])
    T, N = 16, 2
    obs = dict(state=states[: T * N].reshape(T, N, -1))
    acts = actions[: T * N].reshape(T, N, -1)
    env_rewards = torch.linspace(-1, 1, T * N).reshape(T, N)
    mixed, logs = model.rollout_rewards(agent_net, obs, acts, env_rewards)
    with torch.no_grad():
        logits = model.disc(model.inputs(agent_net, obs["state"].reshape(T * N, -1), acts.reshape(T * N, -1)))
    r_gail = (logits if form == "logit" else -torch.log1p(-torch.sigmoid(logits))).reshape(T, N)
    expected = weights[0] * args.gail_scale * r_gail + weights[1] * env_rewards
    torch.testing.assert_close(mixed, expected, rtol=1e-4, atol=1e-5)
    if form == "positive":
        assert (r_gail > 0).all()  # -log(1 - D) pays for every step
    assert math.isfinite(logs["disc_loss"]) and 0 <= logs["d_expert"] <= 1


def test_a_short_adaptation_trains_saves_and_resumes(surgeon_set, tmp_path):
    def argv(total: int) -> list[str]:
        out = ["--demos", str(surgeon_set), "--runs-dir", str(tmp_path), "--agent", "HighAdapt", "--num-envs", "1"]
        out += ["--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "2", "--max-episode-steps", "16"]
        out += ["--eval-freq", "32", "--num-eval-episodes", "1", "--final-eval-episodes", "1"]
        return out + ["--reward-mode", "normalized_dense", "--total-timesteps", str(total)]

    result = gail.main(argv(64))
    assert result.global_step == 64 and result.env_id == "CataractIncisionHighPoly-v1"
    assert_finite_losses(result)
    saved = ppo.load_checkpoint(result.run_dir / "final.pt")
    assert set(saved["reward_model"]) == {"disc", "optimizer"}  # the discriminator is saved with the policy
    resumed = gail.main(argv(96) + ["--resume", str(result.run_dir / "ckpt_64.pt")])
    assert resumed.start_step == 64 and resumed.global_step == 96 and resumed.run_dir == result.run_dir


def test_an_agent_not_told_the_sector_picks_its_own_and_is_evaluated_there(surgeon_set, tmp_path):
    from mani_skill_cataract.demos.convert import convert_set

    told = convert_set(
        surgeon_set.parent / "right_2-high_poly.h5",
        "pd_ee_delta_pose",
        tmp_path / "demos",
        obs_mode="state",
        reward_mode="normalized_dense",
        observe_target=True,
    )
    argv = ["--demos", str(told), "--runs-dir", str(tmp_path), "--num-envs", "1", "--observe-target"]
    argv += ["--choose-target", "--target-explore", "1", "--num-steps", "32", "--num-minibatches", "2"]
    argv += ["--update-epochs", "2", "--max-episode-steps", "16", "--eval-freq", "64", "--num-eval-episodes", "1"]
    argv += ["--final-eval-episodes", "1", "--reward-mode", "normalized_dense", "--total-timesteps", "64"]
    result = gail.main(argv)
    saved = ppo.load_checkpoint(result.run_dir / "final.pt")
    assert int(saved["target_choice"]["counts"].sum()) == 64 // 16  # every ended episode valued its sector
    best = ppo.chosen_target(result.run_dir / "final.pt")
    tried = saved["target_choice"]["counts"] > 0
    counts = saved["target_choice"]["counts"]
    assert tried[best] and counts[best] == counts.max()  # evaluated in the sector it chose most often
    report = json.loads((result.run_dir / "final_eval.json").read_text())
    assert len(report["episodes"]) == 6  # one per sector's seeds, every one told the chosen sector
    assert {e["target_sector"] for e in report["episodes"]} == {best}


def test_bad_adaptations_are_refused(surgeon_set, tmp_path):
    with pytest.raises(ValueError, match="surgeon 'dr_who' is not known; use one of"):
        gail.train(gail.Args(surgeon="dr_who", runs_dir=str(tmp_path)))
    with pytest.raises(ValueError, match="--agent 'Greedy' is not accepted; give one of NonAdapt"):
        gail.mix(gail.Args(agent="Greedy"))
    with pytest.raises(ValueError, match="not both 0"):
        gail.mix(gail.Args(lambda_gail=0.0, lambda_env=0.0))
    with pytest.raises(DemoSetError, match="no such file"):
        gail.train(gail.Args(demos=str(tmp_path / "missing.h5"), runs_dir=str(tmp_path)))
    with pytest.raises(DemoSetError, match="demonstrations of stage 'high_poly', but CataractIncisionLowPoly-v1"):
        gail.train(gail.Args(demos=str(surgeon_set), env_id="CataractIncisionLowPoly-v1", runs_dir=str(tmp_path)))
    with pytest.raises(ValueError, match="--curriculum is not accepted here"):
        gail.train(gail.Args(curriculum=True))
    # A set recorded for another env is refused by the set's reader (its env id).
    other = tmp_path / "other.json"
    other.write_text('{"env_info": {"env_id": "PickCube-v1", "env_kwargs": {}}, "episodes": []}')
    (tmp_path / "other.h5").write_bytes(b"")
    with pytest.raises(DemoSetError, match="recorded for env 'PickCube-v1', not this task"):
        gail.train(gail.Args(demos=str(tmp_path / "other.h5"), runs_dir=str(tmp_path)))
