"""PPO baseline for the incision phase of cataract surgery (``CataractIncision-v1`` and its two curriculum stages).

One file in the style of CleanRL's ``ppo_continuous_action.py`` and ManiSkill's ``examples/baselines/ppo``: state or
pixel observations, the same script on a CPU (worker processes) and on a GPU (ManiSkill's batched simulation), the
low-poly -> high-poly curriculum, a behaviour-cloning warm start, evaluation per target sector, checkpoints,
fine-tuning and resuming; ``train(args, reward_model)`` learns from a learned reward instead (``gail.py``).

    python baselines/ppo.py                                  # state, CataractIncisionLowPoly-v1, 2 CPU workers
    python baselines/ppo.py --reward-mode normalized_dense   # the reference paper's reward (default: technique)
    python baselines/ppo.py --curriculum                     # low poly until it succeeds, then high poly
    python baselines/ppo.py --env-id CataractIncisionHighPoly-v1 --bc-demos runs/bc/<set>.h5   # cloned first
    python baselines/ppo.py --obs-mode rgb --num-envs 2      # three 128x128 cameras + tcp pose + edge distance
    python baselines/ppo.py --sim-backend physx_cuda --num-envs 512 --num-steps 100 --num-minibatches 32
    python baselines/ppo.py --resume runs/<run>/ckpt_<step>.pt
    tensorboard --logdir runs

Autoreset: gymnasium 1.x vector envs default to next-step autoreset (the step after an episode's end returns the
reset observation with a zero reward and ignores the action), while ManiSkill's ``ManiSkillVectorEnv`` (a GPU's
batch, or one env on the CPU) always resets in the same step and hands over the final observation. The CPU workers'
vector env is asked for same-step autoreset too, so both give the learner one convention: every stored transition
is real, and a time-limit truncation bootstraps from the final observation's value (:func:`compute_gae`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import gymnasium as gym
import imageio
import numpy as np
import torch
import torch.nn as nn
import tyro
from gymnasium.vector import AsyncVectorEnv, AutoresetMode
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper
from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mani_skill_cataract.agents.keratome import CONTROL_MODES, POSE_ROTATION
from mani_skill_cataract.demos.dataset import DemoTransitions
from mani_skill_cataract.demos.files import DemoSetError, atomic_path, write_json
from mani_skill_cataract.demos.record import SUMMARY_KEYS
from mani_skill_cataract.demos.starts import DemoStarts, check_fraction, recorded_stage
from mani_skill_cataract.incision import SECTOR_NAMES

PLUGIN = "mani_skill_cataract"
CURRICULUM = ("CataractIncisionLowPoly-v1", "CataractIncisionHighPoly-v1")
CAMERAS = ("top", "side", "corner")
VIDEO_CAMERA = "top"
VIDEO_FPS = 20  # the task's control frequency: videos play in real time
# info read per evaluation step (with technique_*): enough for each episode's incision summary, as the demos have it
RECORDED = ("success", "fail", "in_target_sector", "incision_opened", "blade_angle_deg") + SUMMARY_KEYS


@dataclass
class Args:
    exp_name: str = "ppo"
    """name of the experiment; the run folder is runs/<env or curriculum>__<exp_name>__<seed>__<unix time>"""
    seed: int = 1
    """seed of torch and of the training and evaluation episodes"""
    cuda: bool = True
    """run the learner on CUDA when it is available"""
    runs_dir: str = "runs"
    """folder of the run folders (TensorBoard logs, checkpoints, videos, the final evaluation)"""
    run_dir: str | None = None
    """the run's own folder instead of <runs_dir>/<run name> (a study's runs live at fixed places)"""
    save_model: bool = True
    """save a checkpoint at every evaluation and at the end"""
    capture_video: bool = False
    """save a top-camera video of each target sector's first evaluation episode under the run's videos/"""

    env_id: str = "CataractIncisionLowPoly-v1"
    """task to train (ignored with --curriculum); any of CataractIncision-v1 and its stage ids"""
    curriculum: bool = False
    """train CataractIncisionLowPoly-v1, then switch the same policy and optimizer to CataractIncisionHighPoly-v1"""
    curriculum_threshold: float = 0.8
    """evaluation success rate (first terminal event) of the low-poly stage that moves the curriculum on"""
    curriculum_steps: int = 500_000
    """most env steps spent on the low-poly stage before moving on regardless"""
    released_log_std: float = -2.0
    """log-std, once high poly moves them, of the action's dims the low-poly stage held (its rotation, which the policy
    never sampled there; also for a --checkpoint trained in low poly): small, so the policy enters high poly turning
    the blade little, as it learned to cut"""
    control_mode: str | None = None
    """control mode of --env-id (None: the env's own; the curriculum's stages fix pd_ee_delta_pose)"""
    obs_mode: Literal["state", "rgb"] = "state"
    """state: ManiSkill's flat state vector; rgb: the top, side and corner cameras + tcp pose, blade axes, edge distance"""
    sensor_size: int = 128
    """width and height (pixels) of the cameras with --obs-mode rgb; smaller is faster (tests use 16)"""
    observe_target: bool = False
    """add the target sector's one-hot to the observation (the task does not need the target to succeed)"""
    choose_target: bool = False
    """the agent picks its own target sector for each episode instead of the env's draw (a policy told the target
    that adapts to a surgeon it is not told the sector of: baselines/gail.py): an epsilon-greedy bandit over the six
    sectors, each valued by the returns (on the reward learned from) of its recent episodes; evaluated in the sector
    it chose most often. Needs --observe-target"""
    target_explore: float = 0.3
    """share of a --choose-target agent's training episodes that start in a random sector instead of its best"""
    reward_mode: Literal["normalized_technique_dense", "technique_dense", "normalized_dense", "dense", "sparse"] = (
        "normalized_technique_dense"
    )
    """reward of the task: normalized_technique_dense, potential-based shaping along a textbook incision (learns
    here); normalized_dense, the reference paper's reward (the env's default); each step within [-1, 1]"""
    max_episode_steps: int | None = None
    """episode time limit in steps (None: the task's 200 steps at 20 Hz, 10 s)"""

    sim_backend: Literal["physx_cpu", "physx_cuda"] = "physx_cpu"
    """physx_cpu: one env per worker process; physx_cuda: ManiSkill's batched GPU simulation"""
    num_envs: int = 2
    """parallel training envs: CPU worker processes (1: one batched env in this process) or GPU sub-scenes"""
    num_eval_envs: int = 8
    """parallel evaluation envs on the GPU (the CPU evaluates one episode at a time)"""

    total_timesteps: int = 1_000_000
    """env steps of the whole run (all curriculum stages together)"""
    max_train_minutes: float | None = None
    """also stop training after this much wall time (evaluations included), then run the final evaluation"""
    learning_rate: float = 3e-4
    """Adam's learning rate"""
    num_steps: int = 1024
    """steps per env and rollout: with 2 envs, 2048 transitions, about ten 200-step episodes"""
    gamma: float = 0.99
    """discount: a horizon of about 100 steps (5 s) for 200-step episodes (ManiSkill's 0.8 suits 50-step tasks)"""
    gae_lambda: float = 0.95
    """lambda of generalized advantage estimation"""
    num_minibatches: int = 8
    """minibatches per epoch (2048 transitions -> 256 each by default)"""
    update_epochs: int = 10
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalize advantages per minibatch"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    clip_vloss: bool = False
    """clip the value loss as the PPO paper does"""
    ent_coef: float = 0.0
    """entropy bonus coefficient (the learned log-std keeps exploration)"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient norm clip"""
    init_log_std: float = 0.0
    """initial log standard deviation of the Gaussian policy (learned from there)"""
    target_kl: float | None = 0.1
    """stop an update's epochs once the approximate KL divergence exceeds it (None: never)"""

    eval_freq: int = 20_000
    """evaluate (and checkpoint) every this many env steps"""
    num_eval_episodes: int = 2
    """deterministic evaluation episodes per target sector (six sectors)"""
    final_eval_episodes: int = 10
    """deterministic episodes per target sector of the final evaluation"""
    bc_demos: tuple[str, ...] = ()
    """warm start: clone these demonstration sets (trajectory .h5 with state observations, pd_ee_delta_pose actions
    and rewards in --reward-mode: python -m mani_skill_cataract.demos convert demos/<set>.h5 --control-mode
    pd_ee_delta_pose --obs-mode state --reward-mode <mode>) before PPO: the policy's mean on their actions, the
    critic on their discounted returns. With --curriculum, each stage clones (at its start) the sets recorded in it,
    and its cloning term (--bc-coef) uses those"""
    bc_steps: int = 3000
    """gradient steps (minibatches of 256) of the warm start"""
    bc_learning_rate: float | None = None
    """Adam's learning rate of the warm start (default: --learning-rate)"""
    bc_log_std: float = -1.0
    """log standard deviation of the policy after the warm start: PPO explores this close to the cloned actions"""
    bc_coef: float = 0.0
    """weight of a cloning term on --bc-demos in every PPO minibatch's loss (the policy mean's squared error on
    their actions), which keeps the policy near the demonstrations while PPO improves on them, as DAPG
    (Rajeswaran et al. 2018) does; 0: the demonstrations only warm-start"""
    bc_coef_decay: float = 1.0
    """the cloning term's weight is multiplied by this after every PPO iteration of its stage (DAPG decays it)"""
    demo_starts: tuple[str, ...] = ()
    """start --demo-start-fraction of the training episodes from states drawn along these demonstration sets'
    successful episodes (recorded sets with env states, e.g. demos/right_2-high_poly.h5; reference state
    initialisation): every phase of the incision is met from the first rollout on. With --curriculum, in the stage
    the sets were recorded in. Evaluations start from the env's own resets only"""
    demo_start_fraction: float = 0.5
    """share of the training episodes that start from a demonstration state with --demo-starts"""
    freeze_state_norm: bool | None = None
    """keep the state statistics the policy starts with; default: kept from a warm start on (--bc-demos; with
    --curriculum from the first stage that clones) and from a --checkpoint, whose policy was fitted to them, updated
    from every rollout otherwise"""
    checkpoint: str | None = None
    """fine-tune from the policy of this checkpoint (weights and observation statistics; a fresh optimizer)"""
    resume: str | None = None
    """resume the run of this checkpoint: policy, optimizer, env step, curriculum stage, RNG, its run folder"""


# ------------------------------------------------------------------------------------------------------ observations
def qualified(env_id: str) -> str:
    """``package:EnvId``, so that gymnasium imports the plugin wherever the env is made (worker processes too)."""
    return env_id if ":" in env_id else f"{PLUGIN}:{env_id}"


def state_extras(args: Args) -> tuple[str, ...]:
    # An explicit order: gymnasium's Dict space sorts its keys, ManiSkill's batched obs keep insertion order.
    return ("tcp_pose", "blade_axes", "edge_to_eye_distance_m") + (("target_sector",) if args.observe_target else ())


def policy_obs(obs: Any, args: Args, device: torch.device) -> dict[str, torch.Tensor]:
    """The policy's input from a batch of ManiSkill observations (numpy from CPU workers or torch from the GPU).

    ``state``: float (B, D); with pixels also ``rgb``: uint8 (B, 3 * cameras, H, W), the cameras along channels.
    """
    if args.obs_mode == "state":
        return dict(state=torch.as_tensor(obs, device=device).float())
    extra = obs["extra"]
    state = [torch.as_tensor(extra[k], device=device).float().flatten(1) for k in state_extras(args)]
    rgb = [torch.as_tensor(obs["sensor_data"][cam]["rgb"], device=device) for cam in CAMERAS]
    return dict(state=torch.cat(state, 1), rgb=torch.cat(rgb, -1).permute(0, 3, 1, 2).contiguous())


def stack_obs(items: list) -> Any:
    """One batch from a list of single observations (nested dicts of arrays)."""
    if isinstance(items[0], dict):
        return {k: stack_obs([item[k] for item in items]) for k in items[0]}
    return np.stack(items)


def env_kwargs(args: Args, *, video: bool = False) -> dict:
    kwargs: dict[str, Any] = dict(obs_mode=args.obs_mode, reward_mode=args.reward_mode, sim_backend=args.sim_backend)
    if args.control_mode is not None:
        kwargs["control_mode"] = args.control_mode
    if args.max_episode_steps is not None:
        kwargs["max_episode_steps"] = args.max_episode_steps
    if args.observe_target:
        kwargs["observe_target"] = True
    if args.obs_mode == "rgb":
        kwargs["sensor_configs"] = dict(width=args.sensor_size, height=args.sensor_size)
    elif video:
        kwargs["render_mode"] = "rgb_array"  # a render mode makes the env draw the wound; frames come from a sensor
    else:
        kwargs["render_backend"] = "none"  # state alone: no renderer to start
    return kwargs


def _cpu_env_fn(env_id: str, kwargs: dict, demo_starts: tuple[str, ...], fraction: float):
    # A closure, pickled by value (cloudpickle) into the worker: it needs only gymnasium, ManiSkill and the plugin.
    # Only names the worker can import (DemoStarts is the plugin's): this module may not be importable there.
    def make():
        torch.set_num_threads(1)  # one core per worker; the env's tensors are tiny
        env = gym.make(env_id, **kwargs)
        return CPUGymWrapper(DemoStarts(env, demo_starts, fraction) if demo_starts else env)

    return make


def env_stage(env_id: str) -> str:
    """The stage an env id registers (CataractIncision-v1: its default, high poly)."""
    return gym.spec(env_id.split(":")[-1]).kwargs.get("stage", "high_poly")  # the plugin is imported here


def held_action_dims(env_id: str, action_dim: int) -> tuple[int, ...]:
    """The action's dims ``env_id`` ignores: with ``hold_rotation``, ``pd_ee_delta_pose``'s rotation (its last three)."""
    held = gym.spec(env_id.split(":")[-1]).kwargs.get("hold_rotation")
    return tuple(range(action_dim)[POSE_ROTATION]) if held else ()


def release(agent: Agent, held_in: str, moved_in: str, log_std: float) -> None:
    """Set to ``log_std`` the log-std of the action's dims that ``held_in`` ignored and ``moved_in`` moves."""
    dim = agent.config["action_dim"]
    dims = sorted(set(held_action_dims(held_in, dim)) - set(held_action_dims(moved_in, dim)))
    with torch.no_grad():
        agent.actor_logstd[0, dims] = log_std


def stage_sets(paths: tuple[str, ...], env_id: str) -> tuple[str, ...]:
    """The demonstration sets of ``paths`` recorded in ``env_id``'s stage (with --curriculum, each stage its own)."""
    stage = env_stage(env_id)
    return tuple(s for s in paths if recorded_stage(s) == stage)


@dataclass
class Finished:
    """Episodes that ended in a step: which envs, their final observations and infos (rows in env order)."""

    mask: torch.Tensor
    obs: dict[str, torch.Tensor]
    info: dict[str, np.ndarray]


class TrainEnvs:
    """The training envs of either backend behind one interface: torch actions in, torch observations out on the
    learner's device, same-step autoreset.

    Batched: one ManiSkill env of ``num_envs`` sub-scenes in ``ManiSkillVectorEnv`` (``physx_cuda``), or of one
    env in this process on the CPU (``num_envs=1``, as ManiSkill's own ppo.py runs there), so the GPU's code path
    also runs, and is tested, on a machine without one. CPU workers (``physx_cpu``, ``num_envs`` > 1): gymnasium's
    ``AsyncVectorEnv`` (forkserver) over ``CPUGymWrapper`` envs, one per process.
    """

    def __init__(self, args: Args, env_id: str, device: torch.device):
        self.args, self.device, self.num_envs = args, device, args.num_envs
        kwargs = env_kwargs(args)
        self.batched = args.sim_backend == "physx_cuda" or args.num_envs == 1
        starts = stage_sets(args.demo_starts, env_id)
        if self.batched:
            env = gym.make(qualified(env_id), num_envs=args.num_envs, **kwargs)
            env = DemoStarts(env, starts, args.demo_start_fraction) if starts else env
            self.envs = ManiSkillVectorEnv(env, args.num_envs, ignore_terminations=False, record_metrics=False)
        else:
            fns = [
                _cpu_env_fn(qualified(env_id), kwargs, starts, args.demo_start_fraction) for _ in range(args.num_envs)
            ]
            self.envs = AsyncVectorEnv(fns, context="forkserver", autoreset_mode=AutoresetMode.SAME_STEP)
            assert self.envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP, "compute_gae: same-step resets"
        space = self.envs.single_action_space
        self.low = torch.as_tensor(space.low, device=device)
        self.high = torch.as_tensor(space.high, device=device)
        self.action_dim = int(np.prod(space.shape))

    def reset(self, seed: int) -> dict[str, torch.Tensor]:
        obs, _ = self.envs.reset(seed=seed)
        return policy_obs(obs, self.args, self.device)

    def step(self, action: torch.Tensor):
        """(obs, reward, terminated, truncated, finished or None); obs of an env that just ended is its reset one."""
        action = torch.clamp(action, self.low, self.high)
        if self.batched:
            obs, reward, terminated, truncated, infos = self.envs.step(action.to(self.envs.device))
        else:
            obs, reward, terminated, truncated, infos = self.envs.step(action.cpu().numpy())
        reward = torch.as_tensor(reward, device=self.device).float()
        terminated = torch.as_tensor(terminated, device=self.device).bool()
        truncated = torch.as_tensor(truncated, device=self.device).bool()
        done = terminated | truncated
        finished = None
        if bool(done.any()):
            finished = self._finished(infos, done)
        return policy_obs(obs, self.args, self.device), reward, terminated, truncated, finished

    def _finished(self, infos: dict, done: torch.Tensor) -> Finished:
        if self.batched:
            mask = done.to(infos["_final_info"].device)
            final_obs = _index_tree(infos["final_observation"], mask)
            info = {
                k: v[mask].cpu().numpy()
                for k, v in infos["final_info"].items()
                if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == self.num_envs
            }
        else:
            rows = np.flatnonzero(done.cpu().numpy())
            final_obs = stack_obs([infos["final_obs"][i] for i in rows])
            info = {k: v[rows] for k, v in infos["final_info"].items() if not k.startswith("_")}
        return Finished(done, policy_obs(final_obs, self.args, self.device), info)

    def close(self):
        self.envs.close()


def _index_tree(tree: Any, mask: torch.Tensor) -> Any:
    return {k: _index_tree(v, mask) for k, v in tree.items()} if isinstance(tree, dict) else tree[mask]


# ------------------------------------------------------------------------------------------------------ the agent
def layer_init(layer: nn.Module, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Module:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(in_dim: int, out_dim: int, out_std: float, hidden: int = 256, layers: int = 3) -> nn.Sequential:
    dims = [in_dim] + [hidden] * layers
    body = [m for a, b in zip(dims, dims[1:]) for m in (layer_init(nn.Linear(a, b)), nn.Tanh())]
    return nn.Sequential(*body, layer_init(nn.Linear(hidden, out_dim), std=out_std))


class RunningNorm(nn.Module):
    """Running mean and variance of the state (buffers: saved with the policy), clipped standardisation.

    The state mixes metres (~1e-2), quaternions (~1) and voxel counts (~1e3); unscaled, the counts would swamp
    the pose."""

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(1e-4))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).double()
        n, mean, var = x.shape[0], x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean += (delta * n / total).float()
        self.var.copy_((m2 / total).float())
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-self.clip, self.clip)


class ImageEncoder(nn.Module):
    """A small CNN over the cameras stacked along channels (uint8 in, 256 features out); any size from 16 pixels."""

    out_dim = 256

    def __init__(self, image_shape: tuple[int, int, int]):
        super().__init__()
        c = image_shape[0]
        self.convs = nn.Sequential(
            layer_init(nn.Conv2d(c, 32, 8, stride=4, padding=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2, padding=1)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=2, padding=1)),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.convs(torch.zeros(1, *image_shape)).shape[1]
        self.fc = nn.Sequential(layer_init(nn.Linear(n, self.out_dim)), nn.ReLU())

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(rgb.float() / 255.0))


class Agent(nn.Module):
    """Gaussian actor and critic, 3 x 256 Tanh MLPs on the standardised state (and, with pixels, on a shared CNN's
    features), a learned state-independent log-std."""

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        image_shape: tuple[int, int, int] | None = None,
        init_log_std: float = 0.0,
    ):
        super().__init__()
        self.config = dict(state_dim=state_dim, action_dim=action_dim, image_shape=image_shape)
        self.state_norm = RunningNorm(state_dim)
        self.encoder = ImageEncoder(image_shape) if image_shape is not None else None
        features = state_dim + (ImageEncoder.out_dim if image_shape is not None else 0)
        self.critic = mlp(features, 1, out_std=1.0)
        self.actor_mean = mlp(features, action_dim, out_std=0.01 * math.sqrt(2))
        self.actor_logstd = nn.Parameter(torch.full((1, action_dim), float(init_log_std)))
        # 1 for the action's dims the env moves, 0 for those it ignores (set per stage by hold, not saved)
        self.register_buffer("moved", torch.ones(1, action_dim), persistent=False)

    def hold(self, dims: tuple[int, ...]) -> None:
        """Leave ``dims`` of the action out (the env ignores them: the low-poly stage's rotation): they are 0, not
        sampled, and not in the log-probability or the entropy, so their noise does not enter PPO's ratio."""
        self.moved.fill_(1.0)
        self.moved[0, list(dims)] = 0.0

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.state_norm(obs["state"])
        return x if self.encoder is None else torch.cat([self.encoder(obs["rgb"]), x], 1)

    def get_value(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.critic(self.features(obs)).squeeze(-1)

    def act(self, obs: dict[str, torch.Tensor], deterministic: bool = False) -> torch.Tensor:
        mean = self.actor_mean(self.features(obs)) * self.moved
        return mean if deterministic else Normal(mean, self.actor_logstd.exp().expand_as(mean)).sample() * self.moved

    def get_action_and_value(self, obs: dict[str, torch.Tensor], action: torch.Tensor | None = None):
        x = self.features(obs)
        mean = self.actor_mean(x) * self.moved
        dist = Normal(mean, self.actor_logstd.exp().expand_as(mean))
        if action is None:
            action = dist.sample() * self.moved
        logprob = (dist.log_prob(action) * self.moved).sum(1)
        return action, logprob, (dist.entropy() * self.moved).sum(1), self.critic(x).squeeze(-1)


def make_agent(obs: dict[str, torch.Tensor], action_dim: int, init_log_std: float = 0.0) -> Agent:
    image_shape = tuple(obs["rgb"].shape[1:]) if "rgb" in obs else None
    return Agent(obs["state"].shape[1], action_dim, image_shape, init_log_std)


# ------------------------------------------------------------------------------------------------------ warm start
@dataclass
class Demos:
    """The demonstration sets' transitions for cloning: states, actions (clipped to the action space), discounted
    returns in the run's reward mode."""

    obs: torch.Tensor
    actions: torch.Tensor
    returns: torch.Tensor

    def sample(self, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mb = torch.randint(len(self.obs), (size,), device=self.obs.device)
        return self.obs[mb], self.actions[mb], self.returns[mb]


def load_demos(args: Args, env_id: str, state_dim: int, device: torch.device) -> Demos | None:
    """The ``args.bc_demos`` sets recorded in ``env_id``'s stage (None if there are none), checked against the run:
    state observations of ``state_dim`` numbers, rewards in ``--reward-mode``."""
    paths = stage_sets(args.bc_demos, env_id)
    if not paths:
        return None
    sets = [DemoTransitions(path, "state", "pd_ee_delta_pose", device=device) for path in paths]
    for path, data in zip(paths, sets):
        if data.reward_mode != args.reward_mode:
            raise DemoSetError(
                f"{path}: its rewards are {data.reward_mode!r}, not --reward-mode {args.reward_mode}; convert the "
                f"recorded set with python -m mani_skill_cataract.demos convert ... --reward-mode {args.reward_mode}"
            )
        if data.obs.shape[1] != state_dim:
            target = " (--observe-target: convert it with --observe-target)" if args.observe_target else ""
            raise DemoSetError(
                f"{path}: its states have {data.obs.shape[1]} numbers, {env_id}'s {state_dim}{target}: "
                "convert the recorded set again with this env's observations"
            )
    return Demos(
        obs=torch.cat([d.obs for d in sets]).float(),
        actions=torch.cat([d.actions for d in sets]).float().clamp(-1.0, 1.0),
        returns=torch.cat([d.returns(args.gamma) for d in sets]),
    )


def bc_loss(agent: Agent, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Squared error of the policy's mean on demonstrated actions."""
    return ((agent.actor_mean(agent.features(dict(state=obs))) - actions) ** 2).mean()


def behaviour_clone(agent: Agent, args: Args, demos: Demos) -> dict[str, float]:
    """Warm-start ``agent`` on ``demos``: its state statistics from theirs, the policy's mean regressed on their
    actions, the critic on their discounted returns (so that PPO's first advantages are not the noise of an
    untrained critic), then the log-std set to ``args.bc_log_std``. Returns the last losses."""
    agent.state_norm.update(demos.obs)
    optimizer = torch.optim.Adam(
        list(agent.actor_mean.parameters()) + list(agent.critic.parameters()),
        lr=args.bc_learning_rate if args.bc_learning_rate is not None else args.learning_rate,
    )
    for _ in tqdm(range(args.bc_steps), desc="behaviour cloning", unit="step", leave=False):
        obs, actions, returns = demos.sample(256)
        action_loss = bc_loss(agent, obs, actions)
        v_loss = 0.5 * ((agent.get_value(dict(state=obs)) - returns) ** 2).mean()
        optimizer.zero_grad()
        (action_loss + v_loss).backward()
        optimizer.step()
    with torch.no_grad():
        agent.actor_logstd.fill_(args.bc_log_std)
    return dict(bc_loss=action_loss.item(), value_loss=v_loss.item(), transitions=len(demos.obs))


# ------------------------------------------------------------------------------------------------------ advantages
def next_state_values(
    values: torch.Tensor, last_value: torch.Tensor, dones: torch.Tensor, final_values: torch.Tensor
) -> torch.Tensor:
    """(T, N) values of the states a rollout's actions led to, with same-step autoreset.

    While an episode goes on, the next stored observation's value (``last_value``, (N,): of the observation after
    the rollout); where it ended, ``final_values``: of its final observation after a time-limit truncation, zero
    after a termination (success or failure), since the next stored observation already starts a new episode.
    """
    following = torch.cat([values[1:], last_value[None]], 0)
    return following * (1.0 - dones) + final_values


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> torch.Tensor:
    """Generalized advantage estimates (T, N) of a rollout with same-step autoreset.

    ``next_values[t]``: the value of the state the action at ``t`` led to (:func:`next_state_values`). ``dones[t]``
    (terminated or truncated) cuts the recursion: the next stored observation then starts a new episode.
    """
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * gae_lambda * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages


# ------------------------------------------------------------------------------------------------------ evaluation
def episode_outcome(record: dict[str, Any]) -> dict[str, Any]:
    """One evaluation episode judged at its first terminal event (success, failure or the time limit).

    ``record`` holds one env's per-step arrays: ``success``, ``fail``, ``truncated``, ``reward``, ``incision_opened``,
    ``blade_angle_deg``, ``in_target_sector``, the wound's measures (``SUMMARY_KEYS``) and each ``technique_<flag>``.
    The arrays may run on past the episode's end (a batched env without autoreset keeps stepping); what comes after
    the first event does not count, unlike ManiSkill's ``success_once``, which counts a success reached after a
    failure. ``incision`` is the episode's summary in the demonstration sets' schema
    (:func:`mani_skill_cataract.demos.record.episode_summary`), which :mod:`mani_skill_cataract.evaluate` reads.
    """
    success, fail, truncated = (np.asarray(record[k], dtype=bool) for k in ("success", "fail", "truncated"))
    events = np.flatnonzero(success | fail | truncated)
    end = int(events[0]) if len(events) else len(success) - 1
    opened = np.flatnonzero(np.asarray(record["incision_opened"][: end + 1], dtype=bool))
    flags = {k: bool(v[end]) for k, v in record.items() if k.startswith("technique_")}
    incision = {k: np.asarray(record[k][end]).item() for k in SUMMARY_KEYS}
    incision.update(
        blade_angle_deg=float(record["blade_angle_deg"][opened[0]]) if len(opened) else None,
        flags=[k[len("technique_") :] for k, raised in flags.items() if raised],
        success=bool(success[end]),
        fail=bool(fail[end]),
        steps=end + 1,
    )
    return dict(
        target_sector=int(incision["target_sector"]),
        success=bool(success[end]),
        fail=bool(fail[end]),
        timeout=not (success[end] or fail[end]),
        length=end + 1,
        ret=float(np.sum(np.asarray(record["reward"])[: end + 1])),
        sector=int(incision["sector"]),
        in_target_sector=bool(record["in_target_sector"][end]),
        incision=incision,
        **flags,
    )


def summarize(outcomes: list[dict[str, Any]]) -> dict[str, Any]:
    """Rates and means over evaluation episodes (:func:`episode_outcome`), JSON-ready."""

    def mean(key: str, items: list[dict] = outcomes) -> float:
        return float(np.mean([o[key] for o in items])) if items else float("nan")  # nan: no episode of that kind

    summary: dict[str, Any] = dict(
        episodes=len(outcomes),
        success_rate=mean("success"),
        fail_rate=mean("fail"),
        timeout_rate=mean("timeout"),
        episode_return=mean("ret"),
        episode_length=mean("length"),
        in_target_sector_rate=mean("in_target_sector"),
    )
    summary["technique_rate"] = {k[len("technique_") :]: mean(k) for k in outcomes[0] if k.startswith("technique_")}
    sectors = np.array([o["sector"] for o in outcomes])
    names = dict(enumerate(SECTOR_NAMES)) | {-1: "none"}  # -1: no wound
    summary["wound_sector"] = {name: float(np.mean(sectors == s)) for s, name in names.items()}
    summary["success_rate_by_target"] = {
        name: mean("success", [o for o in outcomes if o["target_sector"] == s]) for s, name in enumerate(SECTOR_NAMES)
    }
    return summary


class Evaluator:
    """Deterministic (mean action) episodes for each target sector, on fixed seeds so evaluations compare.

    A ManiSkill env of its own without autoreset: one env on the CPU, ``num_eval_envs`` sub-scenes on the GPU.
    """

    def __init__(self, args: Args, env_id: str, device: torch.device):
        self.args, self.device = args, device
        self.num_envs = args.num_eval_envs if args.sim_backend == "physx_cuda" else 1
        kwargs = env_kwargs(args, video=args.capture_video)
        self.env = gym.make(qualified(env_id), num_envs=self.num_envs, **kwargs)
        self.seed = args.seed + 1_000_000  # away from the training episodes' seeds

    @torch.no_grad()
    def run(
        self,
        agent: Agent,
        episodes: int,
        video_dir: Path | None = None,
        targets: list[int] | None = None,
        told: int | None = None,
    ) -> tuple[dict, list[dict]]:
        """(summary, outcomes) of ``episodes`` episodes per target sector (``targets``: these sectors' indices, by
        default all six); videos of each sector's first episode. ``told``: every episode's target is this sector
        (an agent's own choice, :class:`TargetChoice`), on the seeds of the sectors it replaces."""
        outcomes = []
        for target in range(len(SECTOR_NAMES)) if targets is None else targets:
            for start in range(0, episodes, self.num_envs):
                seeds = [self.seed + 1000 * target + start + j for j in range(self.num_envs)]
                frames = [] if video_dir is not None and start == 0 else None
                records = self._episodes(agent, target if told is None else told, seeds, frames)
                outcomes += [episode_outcome(r) for r in records[: episodes - start]]
                if frames:
                    video_dir.mkdir(parents=True, exist_ok=True)
                    imageio.mimsave(video_dir / f"{SECTOR_NAMES[target]}.mp4", frames, fps=VIDEO_FPS)
        return summarize(outcomes), outcomes

    def _episodes(self, agent: Agent, target: int, seeds: list[int], frames: list | None) -> list[dict]:
        seed = seeds if self.num_envs > 1 else seeds[0]
        obs, _ = self.env.reset(seed=seed, options=dict(target_sector=target))
        space = self.env.unwrapped.single_action_space
        low, high = torch.as_tensor(space.low, device=self.device), torch.as_tensor(space.high, device=self.device)
        if frames is not None:
            frames.append(self._frame(obs))
        steps: list[dict[str, np.ndarray]] = []
        ended = np.zeros(self.num_envs, dtype=bool)
        while not ended.all():
            action = agent.act(policy_obs(obs, self.args, self.device), deterministic=True).clamp(low, high)
            obs, reward, _, truncated, info = self.env.step(action.to(self.env.unwrapped.device))
            if frames is not None and not ended[0]:
                frames.append(self._frame(obs))
            kept = dict(reward=reward, truncated=truncated) | {k: v for k, v in info.items() if k in RECORDED}
            kept |= {k: v for k, v in info.items() if k.startswith("technique_")}
            steps.append({k: torch.as_tensor(v).cpu().numpy().reshape(self.num_envs) for k, v in kept.items()})
            ended |= steps[-1]["success"] | steps[-1]["fail"] | steps[-1]["truncated"]
        return [{k: np.array([s[k][j] for s in steps]) for k in steps[0]} for j in range(self.num_envs)]

    def _frame(self, obs: Any) -> np.ndarray:
        if self.args.obs_mode == "rgb":
            image = obs["sensor_data"][VIDEO_CAMERA]["rgb"]
        else:
            image = self.env.unwrapped.get_sensor_images()[VIDEO_CAMERA]["rgb"]
        return image[0].cpu().numpy()

    def close(self):
        self.env.close()


def log_summary(writer: SummaryWriter, prefix: str, summary: dict, step: int) -> None:
    for key, value in summary.items():
        if isinstance(value, dict):
            log_summary(writer, f"{prefix}/{key}", value, step)
        else:
            writer.add_scalar(f"{prefix}/{key}", value, step)


# ------------------------------------------------------------------------------------------------------ own target
class TargetChoice:
    """The target sector an agent picks for itself (``--choose-target``): an epsilon-greedy bandit over the sectors.

    A policy told the target (``--observe-target``) cuts where it is told; the reference paper's adapted agents are
    told nothing and cut where their reward leads them. Here the sector becomes the agent's own choice: each
    training episode starts in the sector with the best value (a share ``explore`` in a random one) and the sector's
    one-hot, the state's last six numbers, replaces the env's draw in every observation of the episode. A sector's
    value is the running mean return of its episodes on the reward the agent learns from (with GAIL, the mix), so
    a surgeon's discriminator draws the choice to the surgeon's sector while the env's reward alone leaves it where
    the policy succeeds most. Sectors not yet tried come first. The env's reward does not depend on the target.
    Evaluations tell the agent the sector it chose most often (ties: the higher value), not the one it values most
    at the end: neighbouring sectors' values can cross on one episode's return, while the count is what the
    greedy choice held for most of the run (the "robust child" of Monte Carlo tree search).
    """

    RATE = 0.1  # the running mean's least weight on a new episode: the values follow a policy that changes

    def __init__(self, num_envs: int, explore: float, device: torch.device):
        n = len(SECTOR_NAMES)
        self.explore, self.device = explore, device
        self.values = torch.zeros(n, dtype=torch.float64)
        self.counts = torch.zeros(n, dtype=torch.int64)
        self.current = torch.zeros(num_envs, dtype=torch.int64, device=device)
        self.returns = torch.zeros(num_envs, device=device)

    def best(self) -> int:
        """The tried sector with the highest value (the first sector before any episode ended)."""
        return int(torch.where(self.counts > 0, self.values, -torch.inf).argmax())

    def evaluated(self) -> int:
        """The sector an evaluation tells the agent: the one chosen most often."""
        return most_chosen(self.values, self.counts)

    def start(self, mask: torch.Tensor | None = None) -> None:
        """Pick the sector of the episodes that start in the envs of ``mask`` (all when None: fresh envs, a stage's
        or a resumed run's, whose episodes have no return yet)."""
        if mask is None:
            self.returns.zero_()
        rows = torch.arange(len(self.current), device=self.device) if mask is None else mask.nonzero()[:, 0]
        untried = (self.counts == 0).nonzero()[:, 0]
        greedy = int(untried[0]) if len(untried) else self.best()
        draws = torch.full((len(rows),), greedy, dtype=torch.int64)
        explore = torch.rand(len(rows)) < self.explore
        draws[explore] = torch.randint(len(SECTOR_NAMES), (int(explore.sum()),))
        self.current[rows] = draws.to(self.device)

    def write(self, obs: dict[str, torch.Tensor], mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``obs`` (of all envs, or of those in ``mask``) told the envs' chosen sectors, in place."""
        chosen = self.current if mask is None else self.current[mask]
        obs["state"][:, -len(SECTOR_NAMES) :] = nn.functional.one_hot(chosen, len(SECTOR_NAMES)).float()
        return obs

    def record(self, rewards: torch.Tensor, dones: torch.Tensor, states: torch.Tensor) -> None:
        """Value the sectors by the episodes that ended in a rollout: its (T, N) rewards and dones and (T, N, D)
        states (each told its episode's sector). Returns carry over from one rollout into the next."""
        sectors = states[..., -len(SECTOR_NAMES) :].argmax(-1)
        ended_sectors, ended_returns = [], []
        for t in range(len(rewards)):  # on the learner's device, read back once below
            self.returns += rewards[t]
            ended = dones[t] > 0
            ended_sectors.append(sectors[t][ended])
            ended_returns.append(self.returns[ended])
            self.returns[ended] = 0.0
        for sector, ret in zip(torch.cat(ended_sectors).tolist(), torch.cat(ended_returns).tolist()):
            self.counts[sector] += 1
            rate = max(1.0 / int(self.counts[sector]), self.RATE)
            self.values[sector] += rate * (ret - self.values[sector])

    def state_dict(self) -> dict:
        # Not the running returns: a resumed run resets its envs, so the episodes they belong to are gone.
        return dict(values=self.values.clone(), counts=self.counts.clone())

    def load_state_dict(self, state: dict) -> None:
        self.values.copy_(state["values"])
        self.counts.copy_(state["counts"])


def most_chosen(values: torch.Tensor, counts: torch.Tensor) -> int:
    """The sector with the most episodes; among equal counts, the higher value."""
    tied = counts == counts.max()
    return int(torch.where(tied, values, -torch.inf).argmax())


def chosen_target(path: str | Path) -> int | None:
    """The sector a ``--choose-target`` checkpoint's agent is evaluated in (``TargetChoice.evaluated``); None for
    others."""
    state = load_checkpoint(path).get("target_choice")
    return None if state is None else most_chosen(state["values"], state["counts"])


# ------------------------------------------------------------------------------------------------------ a learned reward
class RewardModel(Protocol):
    """A learned reward that replaces (or mixes into) the env's for learning, refitted on every rollout: GAIL's
    discriminator (``baselines/gail.py``). The env's own reward still drives the logged episode returns."""

    def rollout_rewards(
        self, agent: Agent, obs: dict[str, torch.Tensor], actions: torch.Tensor, env_rewards: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The (T, N) rewards to learn from for a rollout's observations (T, N, ...), actions (T, N, A) and env
        rewards (T, N), having trained on it; and scalars to log."""

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


# ------------------------------------------------------------------------------------------------------ checkpoints
def save_checkpoint(
    path: Path,
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    progress: dict,
    args: Args,
    reward_model: RewardModel | None = None,
    target_choice: TargetChoice | None = None,
) -> None:
    rng = dict(torch=torch.get_rng_state())
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    state = dict(
        agent=agent.state_dict(),
        agent_config=agent.config,
        optimizer=optimizer.state_dict(),
        progress=progress,
        rng=rng,
        args=asdict(args),
    )
    if reward_model is not None:
        state["reward_model"] = reward_model.state_dict()
    if target_choice is not None:
        state["target_choice"] = target_choice.state_dict()
    with atomic_path(path) as tmp:  # an interrupted save leaves the previous checkpoint whole
        torch.save(state, tmp)


def trained_env_id(ckpt: dict) -> str:
    """The env id a checkpoint's policy was last trained in: its --env-id, or its curriculum stage (a checkpoint
    saved as the curriculum moved on holds the stage before)."""
    args, progress = ckpt["args"], ckpt["progress"]
    if not args.get("curriculum"):
        return args["env_id"]
    return CURRICULUM[
        progress["phase"] - int(progress["phase"] > 0 and progress["global_step"] == progress["phase_start_step"])
    ]


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> dict:
    return torch.load(path, map_location=device, weights_only=True)


def load_agent(path: str | Path, device: torch.device | str = "cpu") -> Agent:
    """The policy of a checkpoint, ready to act (``agent.act(policy_obs(obs, args, device), deterministic=True)``)."""
    ckpt = load_checkpoint(path, device)
    config = dict(ckpt["agent_config"])
    config["image_shape"] = tuple(config["image_shape"]) if config["image_shape"] is not None else None
    agent = Agent(**config).to(device)
    agent.load_state_dict(ckpt["agent"])
    return agent


# ------------------------------------------------------------------------------------------------------ training
@dataclass
class RunResult:
    """What a run leaves behind, for scripts and tests."""

    run_dir: Path
    agent: Agent
    optimizer: torch.optim.Optimizer
    env_id: str
    phase: int
    start_step: int
    global_step: int
    optimizer_steps: int
    sps: float
    final: dict
    evaluations: list[dict] = field(default_factory=list)
    losses: list[dict] = field(default_factory=list)
    training: list[dict] = field(default_factory=list)  # per rollout: the sampled policy's finished episodes


def check_args(args: Args) -> None:
    """Refuse what cannot run, before any env or file is made, each error naming the value and what is accepted."""
    if args.resume and args.checkpoint:
        raise ValueError("give --resume (go on with a run) or --checkpoint (a new run from a policy), not both")
    for name in ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs", "eval_freq"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)} is not accepted: give at least 1")
    if args.max_train_minutes is not None and not args.max_train_minutes > 0:
        raise ValueError(f"--max-train-minutes {args.max_train_minutes} must be positive (or left out: no limit)")
    if args.num_envs * args.num_steps % args.num_minibatches:
        raise ValueError(f"--num-minibatches {args.num_minibatches} must divide num_envs * num_steps")
    known = sorted(k.split(":")[-1] for k in gym.registry if k.startswith("Cataract") and "Incision" in k)
    if not args.curriculum and args.env_id.split(":")[-1] not in known:
        raise ValueError(f"--env-id {args.env_id!r} is not a task of this package; accepted: {', '.join(known)}")
    if args.control_mode is not None and args.control_mode not in CONTROL_MODES:
        raise ValueError(
            f"--control-mode {args.control_mode!r} is not accepted; give one of {', '.join(CONTROL_MODES)}"
        )
    if args.bc_coef < 0 or not 0 < args.bc_coef_decay <= 1:
        raise ValueError(f"--bc-coef {args.bc_coef} / --bc-coef-decay {args.bc_coef_decay}: give >= 0 / in (0, 1]")
    if args.bc_demos and args.obs_mode != "state":
        raise ValueError(f"--bc-demos needs --obs-mode state (got {args.obs_mode!r}): the sets hold state observations")
    if args.bc_coef > 0 and not args.bc_demos:
        raise ValueError(f"--bc-coef {args.bc_coef} needs demonstrations to clone: give --bc-demos")
    if args.curriculum and args.control_mode is not None:
        raise ValueError("--control-mode is not accepted with --curriculum: its stages fix pd_ee_delta_pose")
    check_fraction(args.demo_start_fraction)
    if args.choose_target and not args.observe_target:
        raise ValueError("--choose-target needs --observe-target: the agent is told the sector it chooses")
    if args.choose_target and args.demo_starts:
        raise ValueError("--choose-target with --demo-starts is not accepted: a recorded state is in its own sector")
    if not 0 <= args.target_explore <= 1:
        raise ValueError(f"--target-explore {args.target_explore} is not accepted: give a share in [0, 1]")
    stages = {env_stage(e) for e in (CURRICULUM if args.curriculum else (args.env_id,))}
    for flag, paths in (("--demo-starts", args.demo_starts), ("--bc-demos", args.bc_demos)):
        for path in paths:
            recorded = recorded_stage(path)
            if recorded not in stages:
                raise ValueError(f"{flag} {path}: recorded in stage {recorded!r}; this run trains {sorted(stages)}")


def check_policy_fits(config: dict, agent: Agent, path: str) -> None:
    """A checkpoint's policy must take this run's observations and give its actions: never a silent fresh start."""
    if dict(config, image_shape=_shape(config["image_shape"])) != dict(
        agent.config, image_shape=_shape(agent.config["image_shape"])
    ):
        raise ValueError(
            f"{path}: its policy takes state {config['state_dim']} / images {config['image_shape']} and gives "
            f"{config['action_dim']} actions, this run's env has state {agent.config['state_dim']} / images "
            f"{agent.config['image_shape']} and {agent.config['action_dim']} actions (another env, obs mode, "
            "control mode or sensor size)"
        )


def _shape(shape) -> tuple | None:
    return tuple(shape) if shape is not None else None


def train(args: Args, reward_model: RewardModel | None = None) -> RunResult:
    """Train a PPO agent as ``args`` say; with ``reward_model``, on its rewards (GAIL) instead of the env's."""
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    stages = CURRICULUM if args.curriculum else (args.env_id,)
    check_args(args)
    resumed = load_checkpoint(args.resume, device) if args.resume else None
    if resumed is not None:
        progress = dict(resumed["progress"])
        progress.setdefault("cloned_phase", progress["phase"])  # saved before the key: resumes never cloned
        run_dir = Path(args.resume).parent
        if progress["phase"] >= len(stages):
            raise ValueError(f"{args.resume} is in curriculum stage {progress['phase']}: resume it with --curriculum")
    else:
        torch.manual_seed(args.seed)
        stem = "curriculum" if args.curriculum else args.env_id
        run_name = f"{stem}__{args.exp_name}__{args.seed}__{int(time.time())}"
        progress = dict(
            run_name=run_name,
            global_step=0,
            phase=0,
            phase_start_step=0,
            next_eval_step=args.eval_freq,
            optimizer_steps=0,
            # saved with the run, so that a resumed run (no --checkpoint then) keeps it; a clone sets it
            frozen_norm=args.freeze_state_norm if args.freeze_state_norm is not None else bool(args.checkpoint),
            cloned_phase=-1,  # the last stage that cloned --bc-demos: a resume never clones it again
        )
        run_dir = Path(args.run_dir) if args.run_dir is not None else Path(args.runs_dir) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(run_dir))
    writer.add_text(
        "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
    )

    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    start_step = progress["global_step"]
    agent = optimizer = None
    evaluations, losses, training = [], [], []
    train_time = 0.0
    started = time.perf_counter()
    deadline = started + 60 * args.max_train_minutes if args.max_train_minutes is not None else math.inf
    bar = tqdm(total=args.total_timesteps, initial=start_step, unit="step", dynamic_ncols=True)
    choice = TargetChoice(args.num_envs, args.target_explore, device) if args.choose_target else None
    if choice is not None and resumed is not None and "target_choice" in resumed:
        choice.load_state_dict(resumed["target_choice"])

    def told() -> int | None:  # where a --choose-target agent is evaluated
        return None if choice is None else choice.evaluated()

    def record_evaluation(step: int, env_id: str, summary: dict) -> dict:
        evaluations.append(dict(step=step, env_id=env_id, elapsed_s=time.perf_counter() - started, summary=summary))
        log_summary(writer, "eval", summary, step)
        tqdm.write(f"step {step} {env_id}: eval success {summary['success_rate']:.2f}, fail {summary['fail_rate']:.2f}")
        return summary

    while True:
        phase = progress["phase"]
        env_id = stages[phase]
        envs = TrainEnvs(args, env_id, device)
        evaluator = Evaluator(args, env_id, device)
        next_obs = envs.reset(seed=args.seed + progress["global_step"])
        if choice is not None:
            choice.start()
            choice.write(next_obs)
        if agent is None:
            agent = make_agent(next_obs, envs.action_dim, args.init_log_std).to(device)
            optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
            if resumed is not None:
                check_policy_fits(resumed["agent_config"], agent, args.resume)
                agent.load_state_dict(resumed["agent"])
                optimizer.load_state_dict(resumed["optimizer"])
                if reward_model is not None and "reward_model" in resumed:
                    reward_model.load_state_dict(resumed["reward_model"])
                torch.set_rng_state(resumed["rng"]["torch"].cpu())
                if "cuda" in resumed["rng"] and torch.cuda.is_available():
                    torch.cuda.set_rng_state_all([s.cpu() for s in resumed["rng"]["cuda"]])
            elif args.checkpoint:
                ckpt = load_checkpoint(args.checkpoint, device)
                check_policy_fits(ckpt["agent_config"], agent, args.checkpoint)
                agent.load_state_dict(ckpt["agent"])
                release(agent, trained_env_id(ckpt), env_id, args.released_log_std)
            # every stage's sets read and checked now, not first at the curriculum's switch
            stage_demos = {e: load_demos(args, e, agent.config["state_dim"], device) for e in stages[phase:]}
            buffers = {
                k: torch.zeros((args.num_steps,) + v.shape, dtype=v.dtype, device=device) for k, v in next_obs.items()
            }
            actions = torch.zeros((args.num_steps, args.num_envs, envs.action_dim), device=device)
            logprobs, rewards, dones, values = (
                torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(4)
            )
        agent.hold(held_action_dims(env_id, envs.action_dim))
        demos = stage_demos[env_id]  # this stage's, or None
        if progress["cloned_phase"] < phase:  # not cloned in this stage yet (a resume after its clone skips both)
            if demos is not None and args.bc_steps > 0:  # the clone fits every dim, those the stage before held too
                bc = behaviour_clone(agent, args, demos)
                progress["cloned_phase"] = phase
                if args.freeze_state_norm is None:
                    progress["frozen_norm"] = True  # the clone was fitted to the demonstrations' statistics
                tqdm.write(f"behaviour cloning on {bc['transitions']} transitions: action MSE {bc['bc_loss']:.4f}")
                for key, value in bc.items():
                    writer.add_scalar(f"bc/{key}", value, progress["global_step"])
                clone = evaluator.run(agent, args.num_eval_episodes, told=told())[0]
                record_evaluation(progress["global_step"], env_id, clone)  # the clone, before PPO moves it
            elif phase > 0 and progress["global_step"] == progress["phase_start_step"]:
                release(agent, stages[phase - 1], env_id, args.released_log_std)
        episode_return = torch.zeros(args.num_envs, device=device)
        episode_length = torch.zeros(args.num_envs, device=device)
        switch = False
        writer.add_scalar("curriculum/phase", phase, progress["global_step"])

        while progress["global_step"] < args.total_timesteps and not switch and time.perf_counter() < deadline:
            tick = time.perf_counter()
            finished_stats = []
            final_values = torch.zeros((args.num_steps, args.num_envs), device=device)
            # ---- rollout
            for step in range(args.num_steps):
                for k, v in next_obs.items():
                    buffers[k][step] = v
                with torch.no_grad():
                    action, logprob, _, value = agent.get_action_and_value(next_obs)
                actions[step], logprobs[step], values[step] = action, logprob, value
                next_obs, reward, terminated, truncated, finished = envs.step(action)
                if choice is not None:  # the ended episodes' last observations keep their sector, new ones pick
                    if finished is not None:
                        choice.write(finished.obs, finished.mask)
                        choice.start(finished.mask)
                    choice.write(next_obs)
                rewards[step], dones[step] = reward, (terminated | truncated).float()
                episode_return += reward
                episode_length += 1
                if finished is not None:
                    bootstrap = truncated & ~terminated  # a time limit, not an end of the task: the state has a value
                    if bool(bootstrap.any()):
                        with torch.no_grad():
                            final = agent.get_value(finished.obs)
                        final_values[step, bootstrap] = final[bootstrap[finished.mask]]
                    finished_stats.append(
                        dict(
                            ret=episode_return[finished.mask].cpu().numpy(),
                            length=episode_length[finished.mask].cpu().numpy(),
                            success=finished.info["success"],
                            fail=finished.info["fail"],
                            demo_start=finished.info.get("demo_start", np.zeros(len(finished.info["success"]), bool)),
                        )
                    )
                    episode_return[finished.mask] = 0
                    episode_length[finished.mask] = 0
            progress["global_step"] += batch_size

            # ---- advantages (on the learned reward, with one)
            learn_rewards = rewards
            if reward_model is not None:
                learn_rewards, model_logs = reward_model.rollout_rewards(agent, buffers, actions, rewards)
                for key, value in model_logs.items():
                    writer.add_scalar(f"reward_model/{key}", value, progress["global_step"])
            if choice is not None:
                choice.record(learn_rewards, dones, buffers["state"])
                for sector, value in zip(SECTOR_NAMES, choice.values.tolist()):
                    writer.add_scalar(f"target_choice/value_{sector}", value, progress["global_step"])
                writer.add_scalar("target_choice/best", choice.best(), progress["global_step"])
                writer.add_scalar("target_choice/evaluated", choice.evaluated(), progress["global_step"])
            with torch.no_grad():
                next_values = next_state_values(values, agent.get_value(next_obs), dones, final_values)
                advantages = compute_gae(learn_rewards, values, next_values, dones, args.gamma, args.gae_lambda)
                returns = advantages + values

            # ---- update
            b_obs = {k: v.reshape((batch_size,) + v.shape[2:]) for k, v in buffers.items()}
            b_actions, b_logprobs = actions.reshape(batch_size, -1), logprobs.reshape(-1)
            b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
            clipfracs = []
            iteration = (progress["global_step"] - progress["phase_start_step"]) // batch_size - 1  # of the stage
            bc_coef = args.bc_coef * args.bc_coef_decay**iteration
            demo_loss = torch.zeros(())
            for _ in range(args.update_epochs):
                order = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, minibatch_size):
                    mb = order[start : start + minibatch_size]
                    _, newlogprob, entropy, newvalue = agent.get_action_and_value(
                        {k: v[mb] for k, v in b_obs.items()}, b_actions[mb]
                    )
                    logratio = newlogprob - b_logprobs[mb]
                    ratio = logratio.exp()
                    with torch.no_grad():
                        approx_kl = ((ratio - 1) - logratio).mean()  # http://joschu.net/blog/kl-approx.html
                        clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                    mb_adv = b_advantages[mb]
                    if args.norm_adv:
                        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg_loss = torch.max(
                        -mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                    ).mean()
                    if args.clip_vloss:
                        clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -args.clip_coef, args.clip_coef)
                        v_loss = 0.5 * torch.max((newvalue - b_returns[mb]) ** 2, (clipped - b_returns[mb]) ** 2).mean()
                    else:
                        v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
                    entropy_loss = entropy.mean()
                    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
                    if bc_coef > 0 and demos is not None:
                        demo_loss = bc_loss(agent, *demos.sample(minibatch_size)[:2])
                        loss = loss + bc_coef * demo_loss
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                    progress["optimizer_steps"] += 1
                    # Checked each minibatch, as stable-baselines3 does (CleanRL and ManiSkill: each epoch): with
                    # the small std of a clone one epoch moved the policy to an approximate KL of 10.
                    if args.target_kl is not None and approx_kl > args.target_kl:
                        break
                if args.target_kl is not None and approx_kl > args.target_kl:
                    break
            # The state statistics change only between iterations: the rollout's log-probs and the update above
            # saw the same standardisation, so the first epoch's ratios start at exactly 1.
            if not progress.get("frozen_norm", False):
                agent.state_norm.update(buffers["state"])
            train_time += time.perf_counter() - tick

            # ---- logging
            step_now = progress["global_step"]
            var_y = b_returns.var()
            explained_var = float("nan") if var_y == 0 else float(1 - (b_returns - b_values).var() / var_y)
            sps = (step_now - start_step) / train_time
            iteration_losses = dict(
                step=step_now,
                policy_loss=pg_loss.item(),
                value_loss=v_loss.item(),
                entropy=entropy_loss.item(),
                approx_kl=approx_kl.item(),
                clipfrac=float(np.mean(clipfracs)),
                explained_variance=explained_var,
                bc_loss=demo_loss.item(),
                bc_coef=bc_coef,
            )
            losses.append(iteration_losses)
            for key, value in iteration_losses.items():
                if key != "step":
                    writer.add_scalar(f"losses/{key}", value, step_now)
            writer.add_scalar("charts/SPS", sps, step_now)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], step_now)
            if finished_stats:
                ended = {k: np.concatenate([s[k] for s in finished_stats]) for k in finished_stats[0]}
                # Episodes started from a demonstration state (--demo-starts) are counted apart: the env's own
                # starts are the task.
                demo = ended.pop("demo_start").astype(bool)
                if demo.any():
                    writer.add_scalar("train/demo_start_success", ended["success"][demo].mean(), step_now)
                ended = {k: v[~demo] for k, v in ended.items()}
            if finished_stats and len(ended["success"]):
                for key, value in ended.items():
                    writer.add_scalar(f"train/{'episode_return' if key == 'ret' else key}", value.mean(), step_now)
                # The sampled policy's episodes: what it does while it explores (the evaluations take its mean).
                training.append(
                    dict(
                        step=step_now,
                        env_id=env_id,
                        elapsed_s=time.perf_counter() - started,
                        episodes=len(ended["success"]),
                        success_rate=float(ended["success"].mean()),
                        fail_rate=float(ended["fail"].mean()),
                    )
                )
            bar.update(batch_size)
            sampled = f"{training[-1]['success_rate']:.2f}" if training and training[-1]["step"] == step_now else "-"
            bar.set_postfix(sps=f"{sps:.0f}", stage=env_id, train_success=sampled)

            # ---- curriculum budget, evaluation, checkpoints
            last_stage = phase == len(stages) - 1
            if not last_stage and step_now - progress["phase_start_step"] >= args.curriculum_steps:
                switch = True
            if step_now >= progress["next_eval_step"]:
                progress["next_eval_step"] = step_now + args.eval_freq
                video_dir = run_dir / "videos" / f"step_{step_now}" if args.capture_video else None
                summary = record_evaluation(
                    step_now, env_id, evaluator.run(agent, args.num_eval_episodes, video_dir, told=told())[0]
                )
                if not last_stage and summary["success_rate"] >= args.curriculum_threshold:
                    switch = True
                if switch:
                    progress["phase"], progress["phase_start_step"] = phase + 1, step_now
                if args.save_model:
                    save_checkpoint(
                        run_dir / f"ckpt_{step_now}.pt", agent, optimizer, progress, args, reward_model, choice
                    )
            elif switch:
                progress["phase"], progress["phase_start_step"] = phase + 1, step_now
        envs.close()
        if not switch:
            break
        evaluator.close()
        tqdm.write(f"step {progress['global_step']}: curriculum moves on to {stages[progress['phase']]}")

    bar.close()
    final, final_outcomes = evaluator.run(
        agent, args.final_eval_episodes, run_dir / "videos" / "final" if args.capture_video else None, told=told()
    )
    evaluator.close()
    sps = (progress["global_step"] - start_step) / train_time if train_time > 0 else float("nan")
    if args.save_model:
        save_checkpoint(run_dir / "final.pt", agent, optimizer, progress, args, reward_model, choice)
    log_summary(writer, "final", final, progress["global_step"])
    writer.close()
    report = dict(
        env_id=env_id,
        global_step=progress["global_step"],
        elapsed_s=time.perf_counter() - started,
        sps=sps,
        summary=final,
        episodes=[o["incision"] for o in final_outcomes],  # mani_skill_cataract.evaluate reads these
        evaluations=evaluations,
        training=training,
        args=asdict(args),
    )
    write_json(run_dir / "final_eval.json", report)
    if args.sim_backend == "physx_cuda":
        workers = f"{args.num_envs} GPU envs"
    else:
        workers = "1 CPU env in this process" if args.num_envs == 1 else f"{args.num_envs} CPU workers"
    print(f"final evaluation ({env_id}, {final['episodes']} episodes): {json.dumps(final, indent=2)}")
    print(f"SPS: {sps:.1f} env steps/s of training (rollouts and updates, without evaluation), {workers}")
    return RunResult(
        run_dir=run_dir,
        agent=agent,
        optimizer=optimizer,
        env_id=env_id,
        phase=progress["phase"],
        start_step=start_step,
        global_step=progress["global_step"],
        optimizer_steps=progress["optimizer_steps"],
        sps=sps,
        final=final,
        evaluations=evaluations,
        losses=losses,
        training=training,
    )


def main(argv: list[str] | None = None) -> RunResult:
    return train(tyro.cli(Args, args=argv))


if __name__ == "__main__":
    main()
