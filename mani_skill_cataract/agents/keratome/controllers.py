"""End-effector controllers of the floating keratome, with the chain's exact analytic inverse kinematics.

The tool is a fixed-root chain of 3 prismatic joints (x, y, z: the tip's position in the root frame) and 3
revolute joints (yaw about z, pitch about y, roll about x: the tool rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``
about the tip). Its inverse kinematics is closed form, so these controllers replace ManiSkill's numerical IK
(pinocchio on CPU, pytorch_kinematics on CUDA) with it: exact, batched torch, on any device.

They subclass ManiSkill's ``PDEEPosController`` / ``PDEEPoseController`` because its replay tool's control-mode
conversion asserts ``isinstance`` on them. Differences from ManiSkill's controllers:

- Delta rotations are rotation vectors (axis * angle, rad) in the root frame, turning the tool about its tip;
  ManiSkill reads them as XYZ Euler angles. The two agree to first order, and the rotation vector is what
  ManiSkill's own conversion tool produces.
- A normalised rotation command of +1 turns the positive way. ManiSkill 3.0.1's
  ``PDEEPoseController._clip_and_scale_action`` multiplies by ``rot_lower`` (negative), turning it the other
  way; ``install_replay_conversion_fix`` keeps ``replay_trajectory``'s conversion right for these controllers.
- Joint targets are clipped to the joint limits (the workspace box and the rotation ranges).

Only delta control in the root frame is implemented (``use_delta=True``, frame ``root_translation`` or
``root_translation:root_aligned_body_rotation``), with ``use_target`` as in ManiSkill (False by default: deltas
are taken from the measured tip pose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces
from mani_skill.agents.controllers.base_controller import BaseController
from mani_skill.agents.controllers.pd_ee_pose import (
    PDEEPosController,
    PDEEPosControllerConfig,
    PDEEPoseController,
    PDEEPoseControllerConfig,
)
from mani_skill.utils import gym_utils
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle, matrix_to_quaternion
from mani_skill.utils.structs import Pose
from mani_skill.utils.structs.types import Array

from mani_skill_cataract.rotations import euler_zyx_to_matrix, quat_to_matrices, rotation_vector_to_quaternion

_TWO_PI = 2 * math.pi
# The parts of a pd_ee_delta_pose action (KeratomeEEPoseController): the tip's translation, then a rotation vector.
POSE_TRANSLATION, POSE_ROTATION = slice(0, 3), slice(3, 6)


# ----------------------------------------------------------------------------------------------------------- #
# Kinematics of the floating chain (batched torch)
# ----------------------------------------------------------------------------------------------------------- #
def tool_pose_from_joints(qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics: (N, 6) joint values -> tip position (N, 3) m and rotation (N, 3, 3), root frame."""
    return qpos[:, :3], euler_zyx_to_matrix(qpos[:, 3], qpos[:, 4], qpos[:, 5])


def _unwrap_near(angle: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """The angle congruent to ``angle`` (mod 2 pi) nearest ``reference``: keeps yaw/roll targets continuous."""
    return angle + _TWO_PI * torch.round((reference - angle) / _TWO_PI)


def joints_from_tool_pose(
    pos: torch.Tensor,
    rot: torch.Tensor,
    qpos_ref: torch.Tensor,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """Exact inverse kinematics: tip position (N, 3) and rotation (N, 3, 3) in the root frame -> (N, 6) joints.

    The Euler z-y-x decomposition takes pitch in [-pi/2, pi/2]; yaw and roll are unwrapped to the values
    nearest ``qpos_ref`` (the current joints), then everything is clipped to ``[lower, upper]`` if given.
    """
    r = rot
    pitch = torch.atan2(-r[:, 2, 0], torch.sqrt(r[:, 0, 0] ** 2 + r[:, 1, 0] ** 2))
    yaw = torch.atan2(r[:, 1, 0], r[:, 0, 0])
    roll = torch.atan2(r[:, 2, 1], r[:, 2, 2])
    yaw = _unwrap_near(yaw, qpos_ref[:, 3].to(yaw.dtype))
    roll = _unwrap_near(roll, qpos_ref[:, 5].to(roll.dtype))
    q = torch.cat([pos, torch.stack([yaw, pitch, roll], -1)], -1)
    if lower is not None:
        q = torch.maximum(q, lower.to(q))
    if upper is not None:
        q = torch.minimum(q, upper.to(q))
    return q


def project_to_rotation(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotation matrix (Frobenius norm, det +1) to each (N, 3, 3) matrix: the polar factor via SVD."""
    u, _, vh = torch.linalg.svd(m)
    d = torch.sign(torch.linalg.det(u @ vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    s = torch.ones_like(u[:, 0, :])
    s[:, 2] = d
    return u @ (s[:, :, None] * vh)


def clip_rotation_vector(rotvec: torch.Tensor, max_angle_rad: float) -> torch.Tensor:
    """Scale (N, 3) rotation vectors down so their angle is at most ``max_angle_rad``; the axis is kept."""
    angle = torch.linalg.norm(rotvec, dim=-1, keepdim=True)
    scale = torch.clamp(max_angle_rad / torch.clamp(angle, min=1e-12), max=1.0)
    return rotvec * scale


# ----------------------------------------------------------------------------------------------------------- #
# Controllers
# ----------------------------------------------------------------------------------------------------------- #
class _FloatingChainIK:
    """Shared part of the keratome's EE controllers: delta (root frame) -> target pose -> analytic IK."""

    def _initialize_joints(self):
        # Skip PDEEPosController's Kinematics (numerical IK, URDF parsing): the chain's inverse is closed form.
        BaseController._initialize_joints(self)
        cfg = self.config
        if not cfg.use_delta:
            raise NotImplementedError("keratome EE controllers implement delta control only (use_delta=True)")
        if not cfg.frame.startswith("root_translation") or "body_aligned" in cfg.frame:
            raise NotImplementedError(f"keratome EE controllers support root-frame control only, got {cfg.frame}")
        if len(self.joints) != 6:
            raise ValueError("keratome EE controllers drive the 6 chain joints x, y, z, yaw, pitch, roll in order")
        self.ee_link = self.articulation.links_map[cfg.ee_link]
        if cfg.root_link_name is not None:
            self.root_link = self.articulation.links_map[cfg.root_link_name]
        else:
            self.root_link = self.articulation.root
        limits = self.articulation.get_qlimits()[0, self.active_joint_indices].to(torch.float64)
        self._q_lower, self._q_upper = limits[:, 0], limits[:, 1]

    def _split_delta(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Processed action -> (translation (N, 3) m, rotation vector (N, 3) rad), both in the root frame."""
        raise NotImplementedError

    def set_action(self, action: Array):
        self._step = 0
        self._start_qpos = self.qpos
        self._target_qpos = self.joint_targets(action, self._start_qpos)
        if self.config.use_target:
            # Remember what the clipped joints reach, so use_target control cannot wind up outside the workspace.
            p_t, r_t = tool_pose_from_joints(self._target_qpos.to(torch.float64))
            self._target_pose = Pose.create_from_pq(p_t.float(), matrix_to_quaternion(r_t).float())
        if self.config.interpolate:
            self._step_size = (self._target_qpos - self._start_qpos) / self._sim_steps
        else:
            self.set_drive_targets(self._target_qpos)

    def joint_targets(self, action: Array, qpos: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 6) the joint targets ``action`` commands from joints ``qpos`` (default: the chain's now), without
        driving anything: what this mode would send to the drives, as a ``pd_joint_pos`` action."""
        action = self._preprocess_action(action)
        qpos = self.qpos if qpos is None else qpos
        # float64 for the geometry: an identity command gives back the joints to ~1e-12.
        q0 = qpos.to(torch.float64)
        if self.config.use_target:
            pos, rot = (
                self._target_pose.p.to(torch.float64),
                quat_to_matrices(self._target_pose.q.to(torch.float64))[:, 0],
            )
        else:
            # The measured tip pose is the chain's forward kinematics of its joints: no link pose read (the
            # ManiSkill Pose arithmetic of one costs more than all of this step).
            pos, rot = tool_pose_from_joints(q0)
        dpos, drot = (t.to(torch.float64) for t in self._split_delta(action))
        rot = quat_to_matrices(rotation_vector_to_quaternion(drot))[:, 0] @ rot
        q = joints_from_tool_pose(pos + dpos, rot, q0, self._q_lower, self._q_upper)
        return q.to(qpos.dtype)


class KeratomeEEPosController(_FloatingChainIK, PDEEPosController):
    """3 numbers: root-frame translation of the tip; the tool's orientation is held."""

    config: "KeratomeEEPosControllerConfig"

    def _split_delta(self, action):
        return action, torch.zeros_like(action)


class KeratomeEEPoseController(_FloatingChainIK, PDEEPoseController):
    """6 numbers: root-frame translation of the tip, then a root-frame rotation vector turning the tool about
    its tip. Normalised: translation clipped per axis to [-1, 1], the rotation vector to norm 1."""

    config: "KeratomeEEPoseControllerConfig"

    def _clip_and_scale_action(self, action):
        t, r = POSE_TRANSLATION, POSE_ROTATION
        pos = gym_utils.clip_and_scale_action(action[:, t], self.action_space_low[t], self.action_space_high[t])
        rot = action[:, r]
        norm = torch.linalg.norm(rot, dim=1, keepdim=True)
        rot = rot / torch.clamp(norm, min=1.0)
        # Scale by the upper bound: ManiSkill scales by rot_lower (negative), so +1 would turn the negative way.
        return torch.hstack([pos, rot * self.action_space_high[r]])

    def _split_delta(self, action):
        return action[:, POSE_TRANSLATION], action[:, POSE_ROTATION]


class KeratomeAffineController(KeratomeEEPoseController):
    """12 numbers: a 3x4 affine matrix ``[R | t]`` in row-major order, root frame, applied to the tool each step.

    ``R`` (projected onto the nearest rotation, det +1, then its angle clipped to the per-step rotation limit
    ``rot_upper``) turns the tool about its current tip; then ``t`` moves the tip: ``t`` is normalised, 1 being
    the per-step translation limit ``pos_upper``, and clipped per axis to [-1, 1]. The identity ``[I | 0]``
    holds the tool still.
    """

    config: "KeratomeAffineControllerConfig"

    def _pos_limit(self, device) -> torch.Tensor:
        if getattr(self, "_pos_limit_t", None) is None or self._pos_limit_t.device != device:
            self._pos_limit_t = torch.tensor(
                np.broadcast_to(self.config.pos_upper, 3).copy(), dtype=torch.float64, device=device
            )
        return self._pos_limit_t

    def _initialize_action_space(self):
        # Entries of a rotation matrix and of the normalised translation both lie in [-1, 1].
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(12,), dtype=np.float32)

    def _clip_and_scale_action(self, action):
        m = action.reshape(-1, 3, 4).to(torch.float64)
        rot = project_to_rotation(m[:, :, :3])
        rotvec = clip_rotation_vector(matrix_to_axis_angle(rot), float(np.max(self.config.rot_upper)))
        pos = torch.clip(m[:, :, 3], -1.0, 1.0) * self._pos_limit(m.device)
        return torch.hstack([pos, rotvec]).to(action.dtype)


@dataclass
class KeratomeEEPosControllerConfig(PDEEPosControllerConfig):
    drive_mode: str = "acceleration"
    controller_cls = KeratomeEEPosController


@dataclass
class KeratomeEEPoseControllerConfig(PDEEPoseControllerConfig):
    drive_mode: str = "acceleration"
    controller_cls = KeratomeEEPoseController


@dataclass
class KeratomeAffineControllerConfig(PDEEPoseControllerConfig):
    drive_mode: str = "acceleration"
    controller_cls = KeratomeAffineController


# ----------------------------------------------------------------------------------------------------------- #
# ManiSkill replay conversion
# ----------------------------------------------------------------------------------------------------------- #
def install_replay_conversion_fix() -> None:
    """Make ``replay_trajectory``'s pd_joint_pos -> pd_ee_delta_pose conversion right for these controllers.

    ManiSkill 3.0.1's converter computes the rotation delta inverted (``current * target^-1``) and relies on its
    controller's sign flip (``rot_lower``) to cancel it. Our controller turns +1 the positive way, so the
    converted rotation must be negated, for keratome controllers only; other robots are unaffected. Idempotent.
    """
    from mani_skill.trajectory.utils.actions import conversion

    original = conversion.delta_pose_to_pd_ee_delta
    if getattr(original, "_keratome_fix", False):
        return

    def delta_pose_to_pd_ee_delta(controller, delta_pose, pos_only=False):
        action = original(controller, delta_pose, pos_only=pos_only)
        if isinstance(controller, KeratomeEEPoseController) and not pos_only:
            action = np.array(action, copy=True)
            action[POSE_ROTATION] = -action[POSE_ROTATION]
        return action

    delta_pose_to_pd_ee_delta._keratome_fix = True
    conversion.delta_pose_to_pd_ee_delta = delta_pose_to_pd_ee_delta
