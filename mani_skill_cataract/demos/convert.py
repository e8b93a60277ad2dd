"""Converting a ``pd_joint_pos`` set into ``affine`` actions, the reference paper's 3x4 ``[R | t]`` (ManiSkill's
replay converts only into its ``*ee*`` and joint-delta modes), or into ``pd_ee_delta_pose``, one action per recorded
step.

Closed loop, as ManiSkill's own conversion: each step starts from the converted run's measured joints, and its
action is the motion from there to the recorded step's joint targets: the rotation between the two tool poses and
the tip's translation over the per-step limits. The controller's inverse kinematics then sets the recorded targets
again, so the converted run follows the recording step for step. ManiSkill's replay (``-c pd_ee_delta_pose``) gets
there too, but may spend up to four env steps on one recorded step, three of them zero actions: a set made so
teaches a cloned policy to stand still where the surgeon moved (the keratome reaches its targets in one step, so
one action per step suffices here).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle

from mani_skill_cataract.agents.keratome.controllers import tool_pose_from_joints
from mani_skill_cataract.demos.files import DemoSetError, open_set, set_paths
from mani_skill_cataract.demos.record import RECORD_CONTROL_MODE, check_name, recording_env, write_set


def _motion(q_now: torch.Tensor, q_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(rotation (N, 3, 3) turning the tool about its tip, tip translation (N, 3) m) from joints q_now to q_target."""
    p0, r0 = tool_pose_from_joints(q_now.to(torch.float64))
    p1, r1 = tool_pose_from_joints(q_target.to(torch.float64))
    return r1 @ r0.transpose(1, 2), p1 - p0  # root frame


def affine_action(q_now: torch.Tensor, q_target: torch.Tensor, agent) -> torch.Tensor:
    """(N, 12) row-major ``[R | t]`` moving the tool from joints ``q_now`` to joints ``q_target`` (N, 6)."""
    rot, t = _motion(q_now, q_target)
    return torch.cat([rot, t[:, :, None] / agent.MAX_STEP_TRANSLATION_M], -1).reshape(-1, 12).float()


def ee_delta_pose_action(q_now: torch.Tensor, q_target: torch.Tensor, agent) -> torch.Tensor:
    """(N, 6) ``pd_ee_delta_pose`` action: the tip's translation and the rotation vector, over the per-step limits."""
    rot, t = _motion(q_now, q_target)
    rotvec = matrix_to_axis_angle(rot)
    return torch.cat([t / agent.MAX_STEP_TRANSLATION_M, rotvec / agent.MAX_STEP_ROTATION_RAD], -1).float()


ACTIONS = {"affine": affine_action, "pd_ee_delta_pose": ee_delta_pose_action}


def convert_set(
    path: str | Path,
    control_mode: str = "affine",
    out_dir: str | Path | None = None,
    obs_mode: str = "none",
    reward_mode: str | None = None,
    observe_target: bool = False,
) -> Path:
    """Convert the ``pd_joint_pos`` set at ``path`` into ``control_mode`` actions (``affine`` or
    ``pd_ee_delta_pose``; observations in ``obs_mode``, rewards in ``reward_mode``, default the set's), written as
    ``NAME.<obs_mode>.<control_mode>.physx_cpu.h5`` (+ ``.json``) beside it or in ``out_dir``, ManiSkill's naming for
    converted sets. Every episode is kept; its ``success`` says whether the converted run still succeeded.
    ``observe_target`` records the observations of an env made with ``observe_target=True`` (the target sector's
    one-hot, which in a recording is the surgeon's sector), named ``NAME.<obs_mode>+target...``."""
    if control_mode not in ACTIONS:
        raise ValueError(f"control_mode={control_mode!r} is not accepted; give one of {', '.join(ACTIONS)}")
    h5_path = set_paths(path)[0]
    name = check_name(h5_path.stem.split(".")[0])
    out_name = f"{name}.{obs_mode}{'+target' if observe_target else ''}.{control_mode}.physx_cpu"
    out = Path(out_dir) if out_dir is not None else h5_path.parent
    with open_set(path) as (f, meta), tempfile.TemporaryDirectory() as tmp:
        kwargs = dict(meta["env_info"]["env_kwargs"])
        modes = {e["control_mode"] for e in meta["episodes"]}
        if modes != {RECORD_CONTROL_MODE}:
            raise DemoSetError(f"{h5_path}: control modes {sorted(modes)}; only {RECORD_CONTROL_MODE!r} converts")
        kwargs.update(obs_mode=obs_mode, control_mode=control_mode)
        if reward_mode is not None:
            kwargs["reward_mode"] = reward_mode
        if observe_target:
            kwargs["observe_target"] = True
        stage = kwargs.pop("stage", "high_poly")
        source = f"{meta.get('source_desc', '')} Converted to {control_mode} actions from {h5_path.name}.".strip()
        env = recording_env(stage, tmp, "converted", meta.get("source_type", "converted"), source, **kwargs)
        agent = env.unwrapped.agent
        extras = []
        try:
            for ep in meta["episodes"]:
                targets = torch.as_tensor(f[f"traj_{ep['episode_id']}/actions"][()])
                env.reset(**ep["reset_kwargs"])
                info = {}
                for q_target in targets:
                    action = ACTIONS[control_mode](agent.robot.get_qpos(), q_target[None], agent)
                    _, _, _, _, info = env.step(action)
                env.flush_trajectory(save=True)
                extras.append({k: ep[k] for k in ("surgeon", "defect", "incision") if k in ep})
                extras[-1]["converted_success"] = bool(np.asarray(info["success"]).reshape(-1)[0])
        finally:
            env.close()
        result = out / f"{out_name}.h5"
        write_set(
            Path(tmp) / "converted.h5",
            None,
            extras,
            result,
            **{k: meta[k] for k in ("surgeon", "clean") if k in meta},
        )
    return result
