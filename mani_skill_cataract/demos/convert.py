"""Converting a ``pd_joint_pos`` set into ``affine`` actions, the reference paper's 3x4 ``[R | t]`` (ManiSkill's
replay converts only into its ``*ee*`` and joint-delta modes).

Closed loop, as ManiSkill's own conversion: each step starts from the converted run's measured joints, and its
action is the motion from there to the recorded step's joint targets: ``R`` the rotation between the two tool
poses, ``t`` the tip's translation over the per-step limit. The affine controller's inverse kinematics then sets
the recorded targets again, so the converted run follows the recording.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

from mani_skill_cataract.agents.keratome.controllers import tool_pose_from_joints
from mani_skill_cataract.demos.files import DemoSetError, open_set, set_paths
from mani_skill_cataract.demos.record import RECORD_CONTROL_MODE, check_name, recording_env, write_set

AFFINE = "affine"


def affine_action(q_now: torch.Tensor, q_target: torch.Tensor, max_step_m: float) -> torch.Tensor:
    """(N, 12) row-major ``[R | t]`` moving the tool from joints ``q_now`` to joints ``q_target`` (N, 6)."""
    p0, r0 = tool_pose_from_joints(q_now.to(torch.float64))
    p1, r1 = tool_pose_from_joints(q_target.to(torch.float64))
    rot = r1 @ r0.transpose(1, 2)  # turns the tool about its tip, root frame
    t = (p1 - p0) / max_step_m
    return torch.cat([rot, t[:, :, None]], -1).reshape(-1, 12).float()


def to_affine(path: str | Path, out_dir: str | Path | None = None, obs_mode: str = "none") -> Path:
    """Convert the ``pd_joint_pos`` set at ``path`` into ``affine`` actions (observations in ``obs_mode``), written
    as ``NAME.<obs_mode>.affine.physx_cpu.h5`` (+ ``.json``) beside it or in ``out_dir``, ManiSkill's naming for
    converted sets. Every episode is kept; its ``success`` says whether the converted run still succeeded."""
    h5_path = set_paths(path)[0]
    name = check_name(h5_path.stem.split(".")[0])
    out_name = f"{name}.{obs_mode}.{AFFINE}.physx_cpu"
    out = Path(out_dir) if out_dir is not None else h5_path.parent
    with open_set(path) as (f, meta), tempfile.TemporaryDirectory() as tmp:
        kwargs = dict(meta["env_info"]["env_kwargs"])
        modes = {e["control_mode"] for e in meta["episodes"]}
        if modes != {RECORD_CONTROL_MODE}:
            raise DemoSetError(f"{h5_path}: control modes {sorted(modes)}; only {RECORD_CONTROL_MODE!r} converts")
        kwargs.update(obs_mode=obs_mode, control_mode=AFFINE)
        stage = kwargs.pop("stage", "high_poly")
        source = f"{meta.get('source_desc', '')} Converted to affine actions from {h5_path.name}.".strip()
        env = recording_env(stage, tmp, "converted", meta.get("source_type", "converted"), source, **kwargs)
        agent = env.unwrapped.agent
        extras = []
        try:
            for ep in meta["episodes"]:
                targets = torch.as_tensor(f[f"traj_{ep['episode_id']}/actions"][()])
                env.reset(**ep["reset_kwargs"])
                info = {}
                for q_target in targets:
                    action = affine_action(agent.robot.get_qpos(), q_target[None], agent.MAX_STEP_TRANSLATION_M)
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
