"""GAIL: adapting a PPO agent to one surgeon's demonstrations, the reference paper's second phase.

The policy, the critic, the envs, the evaluation and the checkpoints are ``baselines/ppo.py``'s; this file adds the
discriminator and the reward it gives. Each rollout the discriminator D(s, a) (the probability that a state-action
pair is the surgeon's) is trained to tell the surgeon's pairs from the policy's, with a gradient penalty as Unity
ML-Agents' GAIL has; PPO then learns from ``r = lambda_gail * gail_scale * r_gail + lambda_env * r_env``. The paper's
four agents are presets of the two weights:

    python baselines/gail.py --surgeon right_2 --agent HighAdapt --checkpoint runs/<ppo run>/final.pt
    python baselines/gail.py --surgeon left_2 --agent PurelyAdapt --lambda-gail 1 --lambda-env 0.1   # own mix
    python baselines/gail.py --help

The GAIL reward's form (``--gail-reward``): ``logit``, log D - log(1 - D), the default, is positive where the pair
looks like the surgeon's and negative where it does not; ``positive``, -log(1 - D) (GAIL's original), is positive on
every step, so it pays an agent for making episodes long, and this task ends an episode on success.

An agent told the target sector (``--observe-target``, as the study's pre-trained one is) adapts with
``--choose-target``: it picks the sector of each episode itself (ppo.py's ``TargetChoice``, valued by the mixed
returns), since the surgeon's sector is what it is to find out; the discriminator never sees the sector's one-hot.

The demonstrations: ``demos/<surgeon>-<stage>.h5`` (the stage of ``--env-id``), converted once into
``<runs dir>/demos/`` with the run's observations, ``pd_ee_delta_pose`` actions and rewards
(``python -m mani_skill_cataract.demos convert``), or a converted set given with ``--demos``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ppo  # noqa: E402

from mani_skill_cataract.demos.convert import convert_set  # noqa: E402
from mani_skill_cataract.demos.dataset import DemoTransitions  # noqa: E402
from mani_skill_cataract.demos.files import REPO_DEMOS, DemoSetError  # noqa: E402
from mani_skill_cataract.demos.starts import recorded_stage  # noqa: E402
from mani_skill_cataract.evaluate.tables import AGENT_MIXES  # noqa: E402
from mani_skill_cataract.incision import SECTOR_NAMES  # noqa: E402
from mani_skill_cataract.surgeons.profiles import surgeon as check_surgeon  # noqa: E402


@dataclass
class Args(ppo.Args):
    exp_name: str = "gail"
    """name of the experiment; the run folder is runs/<env>__<exp_name>__<seed>__<unix time>"""
    env_id: str = "CataractIncisionHighPoly-v1"
    """task to adapt in; its stage picks the surgeon's demonstration set"""
    surgeon: str = "right_2"
    """the surgeon to adapt to (mani_skill_cataract.surgeons.SURGEONS)"""
    demos: str | None = None
    """a converted demonstration set (run's obs mode, pd_ee_delta_pose, rewards); default: the bundled set of
    --surgeon and the env's stage, converted into <runs dir>/demos"""
    agent: Literal["NonAdapt", "BalancedAdapt", "HighAdapt", "PurelyAdapt"] = "BalancedAdapt"
    """the reference paper's reward mix (lambda_gail, lambda_env): (0, 1), (0.5, 0.5), (0.7, 0.3), (1, 0)"""
    lambda_gail: float | None = None
    """weight of the GAIL reward (default: the --agent preset's)"""
    lambda_env: float | None = None
    """weight of the env's reward (default: the --agent preset's)"""
    gail_reward: Literal["logit", "positive"] = "logit"
    """logit: log D - log(1 - D), signed; positive: -log(1 - D), pays for every step (GAIL's original)"""
    gail_scale: float = 0.02
    """the GAIL reward's scale against the env's normalized one: 0.02 x a logit of 2-3 per step is about 1 over a
    20-step stretch, as much as the env pays for success"""
    disc_learning_rate: float = 3e-4
    """Adam's learning rate of the discriminator"""
    disc_epochs: int = 2
    """passes of the discriminator over each rollout"""
    disc_minibatch: int = 256
    """policy (and as many demonstration) pairs per discriminator step"""
    gradient_penalty: float = 10.0
    """weight of the penalty (|grad D| - 1)^2 (D the probability) at points between the surgeon's pairs and the
    policy's"""


def mix(args: Args) -> tuple[float, float]:
    """(lambda_gail, lambda_env): the --agent preset's, each overridden where given."""
    if args.agent not in AGENT_MIXES:
        raise ValueError(f"--agent {args.agent!r} is not accepted; give one of {', '.join(AGENT_MIXES)}")
    preset = AGENT_MIXES[args.agent]
    weights = (
        preset[0] if args.lambda_gail is None else args.lambda_gail,
        preset[1] if args.lambda_env is None else args.lambda_env,
    )
    if not all(math.isfinite(w) and w >= 0 for w in weights) or sum(weights) == 0:
        raise ValueError(f"--lambda-gail/--lambda-env {weights} are not accepted: finite, >= 0, not both 0")
    return weights


def demo_set(args: Args) -> Path:
    """The demonstration set to adapt to: --demos, or the bundled set of --surgeon at the env's stage, converted
    into the run's observations (state: flat; rgb: state_dict, whose extras the discriminator reads) once."""
    stage = ppo.env_stage(args.env_id)
    if args.demos is not None:
        path = Path(args.demos)
    else:
        check_surgeon(args.surgeon)
        source = REPO_DEMOS / f"{args.surgeon}-{stage}.h5"
        obs_mode = "state" if args.obs_mode == "state" else "state_dict"
        told = "+target" if args.observe_target else ""
        path = Path(args.runs_dir) / "demos" / f"{source.stem}.{obs_mode}{told}.pd_ee_delta_pose.physx_cpu.h5"
        if not path.exists():
            convert_set(
                source,
                "pd_ee_delta_pose",
                path.parent,
                obs_mode=obs_mode,
                reward_mode=args.reward_mode,
                observe_target=args.observe_target,
            )
    have = recorded_stage(path)
    if have != stage:
        raise DemoSetError(f"{path}: demonstrations of stage {have!r}, but {args.env_id} is {stage!r}")
    return path


def demo_pairs(args: Args, path: Path, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(states, actions) of the set's successful episodes' steps, states as the policy's ``state`` input (flat
    state, or the state extras of a pixel run)."""
    obs_mode = "state" if args.obs_mode == "state" else "state_dict"
    data = DemoTransitions(path, obs_mode, "pd_ee_delta_pose", device=device)
    if obs_mode == "state":
        states = data.obs
    else:
        states = torch.cat([data.obs["extra"][k].flatten(1) for k in ppo.state_extras(args)], 1)
    return states.float(), data.actions.float().clamp(-1.0, 1.0)


class Discriminator(nn.Module):
    """D(s, a) as a logit: two 256-unit Tanh layers on the standardised state and the action."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            ppo.layer_init(nn.Linear(state_dim + action_dim, hidden)),
            nn.Tanh(),
            ppo.layer_init(nn.Linear(hidden, hidden)),
            nn.Tanh(),
            ppo.layer_init(nn.Linear(hidden, 1), std=1.0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class GailReward:
    """The discriminator and the reward mix (a :class:`ppo.RewardModel`). States are standardised with the agent's
    own running statistics, so that D and the policy see the same numbers."""

    def __init__(self, args: Args, expert_states: torch.Tensor, expert_actions: torch.Tensor):
        self.args = args
        self.lambda_gail, self.lambda_env = mix(args)
        self.expert_states, self.expert_actions = expert_states, expert_actions
        # D never sees the target's one-hot (the state's last six numbers): the surgeon's states all name the
        # surgeon's sector, the policy's the env's drawn one, which would tell them apart by the input alone.
        self.seen = len(SECTOR_NAMES) if args.observe_target else 0
        state_dim = expert_states.shape[1] - self.seen
        self.disc = Discriminator(state_dim, expert_actions.shape[1]).to(expert_states.device)
        self.optimizer = torch.optim.Adam(self.disc.parameters(), lr=args.disc_learning_rate)

    def inputs(self, agent: ppo.Agent, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        seen = agent.state_norm(states)[:, : states.shape[1] - self.seen]
        return torch.cat([seen, actions.clamp(-1.0, 1.0)], 1)

    def gail_reward(self, logits: torch.Tensor) -> torch.Tensor:
        # log D - log(1 - D) is the logit itself; -log(1 - D) = softplus(logit)
        return logits if self.args.gail_reward == "logit" else F.softplus(logits)

    def update(self, agent: ppo.Agent, states: torch.Tensor, actions: torch.Tensor) -> dict[str, float]:
        """Train D on the policy's pairs (label 0) against as many random demonstration pairs (label 1)."""
        n, size = len(states), min(self.args.disc_minibatch, len(states))
        for _ in range(self.args.disc_epochs):
            order = torch.randperm(n, device=states.device)
            for start in range(0, n - size + 1, size):
                mb = order[start : start + size]
                ex = torch.randint(len(self.expert_states), (size,), device=states.device)
                policy = self.inputs(agent, states[mb], actions[mb])
                expert = self.inputs(agent, self.expert_states[ex], self.expert_actions[ex])
                loss_policy = F.binary_cross_entropy_with_logits(
                    self.disc(policy), torch.zeros(size, device=policy.device)
                )
                loss_expert = F.binary_cross_entropy_with_logits(
                    self.disc(expert), torch.ones(size, device=policy.device)
                )
                # The gradient penalty (ML-Agents): the probability D's gradient near norm 1 between the two, so D
                # stays smooth where the policy is to climb it.
                u = torch.rand(size, 1, device=policy.device)
                between = (u * expert + (1 - u) * policy).requires_grad_(True)
                d_between = torch.sigmoid(self.disc(between)).sum()
                (grad,) = torch.autograd.grad(d_between, between, create_graph=True)
                penalty = ((grad.norm(dim=1) - 1.0) ** 2).mean()
                loss = loss_policy + loss_expert + self.args.gradient_penalty * penalty
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
        with torch.no_grad():
            ex = torch.randint(len(self.expert_states), (min(n, 4096),), device=states.device)
            d_expert = torch.sigmoid(self.disc(self.inputs(agent, self.expert_states[ex], self.expert_actions[ex])))
            d_policy = torch.sigmoid(self.disc(self.inputs(agent, states, actions)))
        return dict(
            disc_loss=loss.item(),
            gradient_penalty=penalty.item(),
            d_expert=d_expert.mean().item(),
            d_policy=d_policy.mean().item(),
        )

    def rollout_rewards(self, agent, obs, actions, env_rewards):
        T, N = env_rewards.shape
        states, flat_actions = obs["state"].reshape(T * N, -1).float(), actions.reshape(T * N, -1)
        logs = self.update(agent, states, flat_actions)
        with torch.no_grad():
            r_gail = self.gail_reward(self.disc(self.inputs(agent, states, flat_actions))).reshape(T, N)
        mixed = self.lambda_gail * self.args.gail_scale * r_gail + self.lambda_env * env_rewards
        logs.update(r_gail=r_gail.mean().item(), r_env=env_rewards.mean().item(), reward=mixed.mean().item())
        return mixed, logs

    def state_dict(self) -> dict:
        return dict(disc=self.disc.state_dict(), optimizer=self.optimizer.state_dict())

    def load_state_dict(self, state: dict) -> None:
        self.disc.load_state_dict(state["disc"])
        self.optimizer.load_state_dict(state["optimizer"])


def train(args: Args) -> ppo.RunResult:
    """Adapt: ppo.train on the GAIL reward mix. Everything is checked before an env is made."""
    mix(args)
    if args.curriculum:
        raise ValueError("--curriculum is not accepted here: adapt in one stage (--env-id); pre-train with ppo.py")
    ppo.check_args(args)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    states, actions = demo_pairs(args, demo_set(args), device)
    return ppo.train(args, reward_model=GailReward(args, states, actions))


def main(argv: list[str] | None = None) -> ppo.RunResult:
    return train(tyro.cli(Args, args=argv))


if __name__ == "__main__":
    main()
