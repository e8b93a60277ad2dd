"""The keratome as a ManiSkill agent: a hand-held blade floating on a 6-joint chain, its TCP at the blade tip.

Registered uids: ``keratome`` (2.75 mm blade), ``keratome_2.4mm``, ``keratome_2.2mm``; see
``keratome_uid_for_width``. Control modes (controller key ``arm``, which ManiSkill's replay conversion expects):

- ``pd_ee_delta_pose`` (default), 6 numbers in [-1, 1]: root(world)-frame translation of the tip, then a
  rotation vector turning the tool about its tip in world axes; 1 = ``MAX_STEP_TRANSLATION_M`` per axis and
  ``MAX_STEP_ROTATION_RAD`` of rotation (the rotation vector is clipped to norm 1).
- ``pd_ee_delta_pos``, 3 numbers: world-frame tip translation, orientation held (the reduced freedom of the
  low-poly stage).
- ``affine``, 12 numbers: a 3x4 world-frame affine matrix ``[R | t]`` row-major; ``R`` (projected onto a
  rotation, its angle clipped to ``MAX_STEP_ROTATION_RAD``) turns the tool about its tip, then the normalised
  ``t`` (1 = ``MAX_STEP_TRANSLATION_M``, clipped to [-1, 1]) moves the tip.
- ``pd_joint_delta_pos``, 6 numbers in [-1, 1]: per-joint deltas (x, y, z, yaw, pitch, roll), 1 = the same
  per-step limits.
- ``pd_joint_pos``, 6 numbers unnormalised: absolute joint targets (m, m, m, rad, rad, rad); for recording and
  conversion to the other modes.

A normalised +1 moves or turns the positive way in every mode. Joint targets are clipped to the workspace box
``WORKSPACE_LOW_M``/``WORKSPACE_HIGH_M`` and the rotation ranges.
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import PDJointPosControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.utils.structs import Pose

from mani_skill_cataract.agents.keratome.assets import (
    BLADE_LINK_NAME,
    HANDLE_LINK_NAME,
    JOINT_LOWER,
    JOINT_NAMES,
    JOINT_UPPER,
    SHAFT_LINK_NAME,
    TCP_LINK_NAME,
    urdf_filename,
)
from mani_skill_cataract.agents.keratome.blade import BLADE_WIDTHS_MM, BladeGeometry, check_blade_width_mm
from mani_skill_cataract.agents.keratome.controllers import (
    KeratomeAffineControllerConfig,
    KeratomeEEPosControllerConfig,
    KeratomeEEPoseControllerConfig,
)
from mani_skill_cataract.paths import KERATOME_ASSET_DIR
from mani_skill_cataract.rotations import quat_matrix_constants, quat_to_matrices

CONTROL_MODES: tuple[str, ...] = ("pd_ee_delta_pose", "pd_ee_delta_pos", "affine", "pd_joint_delta_pos", "pd_joint_pos")
"""The keratome's control modes; the first is ManiSkill's default."""
# The tool's own rest pose, in the task's frame (the globe's centre at the origin): 20.5 mm up, 8 mm above an adult
# corneal apex (about 12.5 mm). The env places the tool for each episode; the agent needs no eye.
REST_TIP_HEIGHT_M = 0.0205


@register_agent()
class Keratome(BaseAgent):
    """The default 2.75 mm keratome (uid ``keratome``). Subclasses differ only in ``blade`` and ``urdf_path``."""

    uid = "keratome"
    blade: BladeGeometry = BladeGeometry.from_width_mm(2.75)
    # Absolute: ManiSkill's EE controllers and loader open it directly.
    urdf_path = str((KERATOME_ASSET_DIR / urdf_filename(2.75)).resolve())
    fix_root_link = True
    disable_self_collisions = True  # there are no collision shapes anyway

    joint_names: tuple[str, ...] = JOINT_NAMES
    ee_link_name = TCP_LINK_NAME

    MAX_STEP_TRANSLATION_M = 0.2e-3
    """Per control step (20 Hz: 4 mm/s) tip translation limit, per axis: the speed of a careful incision."""
    MAX_STEP_ROTATION_RAD = math.radians(2.0)
    """Per control step (20 Hz: 40 deg/s) rotation limit."""

    # Acceleration drives are mass independent (the links' masses are nominal). Near-critical damping:
    # stiffness 1e5 s^-2 -> natural frequency 316 rad/s, damping 2 * sqrt(1e5) = 632 s^-1; the tool settles
    # within a 50 ms control step: measured residual < 0.02 % of a full or a 0.1 step, in every mode
    # (tests/test_keratome.py asserts < 10 %).
    DRIVE_STIFFNESS = 1e5
    DRIVE_DAMPING = 2 * math.sqrt(1e5)
    DRIVE_FORCE_LIMIT = 1e10

    keyframes = dict(
        # Tip 8 mm above the corneal apex, blade horizontal, pointing along +x.
        rest=Keyframe(
            qpos=np.array([0.0, 0.0, REST_TIP_HEIGHT_M, 0.0, 0.0, 0.0]),
            pose=sapien.Pose(),
        )
    )

    @property
    def _controller_configs(self):
        dt_lim = self.MAX_STEP_TRANSLATION_M
        dr_lim = self.MAX_STEP_ROTATION_RAD
        names = list(self.joint_names)
        gains = dict(
            stiffness=self.DRIVE_STIFFNESS,
            damping=self.DRIVE_DAMPING,
            force_limit=self.DRIVE_FORCE_LIMIT,
            drive_mode="acceleration",
        )
        ee = dict(joint_names=names, ee_link=self.ee_link_name, urdf_path=self.urdf_path, **gains)
        pd_ee_delta_pose = KeratomeEEPoseControllerConfig(
            pos_lower=-dt_lim, pos_upper=dt_lim, rot_lower=-dr_lim, rot_upper=dr_lim, **ee
        )
        pd_ee_delta_pos = KeratomeEEPosControllerConfig(pos_lower=-dt_lim, pos_upper=dt_lim, **ee)
        affine = KeratomeAffineControllerConfig(
            pos_lower=-dt_lim, pos_upper=dt_lim, rot_lower=-dr_lim, rot_upper=dr_lim, **ee
        )
        step = np.array([dt_lim] * 3 + [dr_lim] * 3)
        pd_joint_delta_pos = PDJointPosControllerConfig(
            names, lower=-step, upper=step, use_delta=True, normalize_action=True, **gains
        )
        pd_joint_pos = PDJointPosControllerConfig(
            names, lower=list(JOINT_LOWER), upper=list(JOINT_UPPER), normalize_action=False, **gains
        )
        configs = dict(
            pd_ee_delta_pose=dict(arm=pd_ee_delta_pose),
            pd_ee_delta_pos=dict(arm=pd_ee_delta_pos),
            affine=dict(arm=affine),
            pd_joint_delta_pos=dict(arm=pd_joint_delta_pos),
            pd_joint_pos=dict(arm=pd_joint_pos),
        )
        assert tuple(configs) == CONTROL_MODES
        return configs

    def _after_loading_articulation(self):
        # The hand holds the tool: gravity on its (nominal) masses would bias the drives. ManiSkill also does
        # this when it builds a controller, but only before the GPU sim is initialised; do it unconditionally.
        for link in self.robot.links:
            link.disable_gravity = True

    def _after_init(self):
        links = self.robot.links_map
        self.tcp = links[self.ee_link_name]
        """The blade-tip link; its frame is the tool frame of ``BladeGeometry``."""
        self.blade_link = links[BLADE_LINK_NAME]
        self.shaft_link = links[SHAFT_LINK_NAME]
        self.handle_link = links[HANDLE_LINK_NAME]
        self._sharp_points_local: dict[int, torch.Tensor] = {}
        self._target_controllers: dict = {}  # control mode -> a controller that only computes joint targets

    @property
    def tcp_pose(self) -> Pose:
        """World pose of the blade tip (batched)."""
        return Pose.create(self.tcp_raw_pose)

    @property
    def tcp_raw_pose(self) -> torch.Tensor:
        """(num_envs, 7) float32 world p + wxyz q of the blade tip, equal to ``tcp.pose.raw_pose``.

        On the CPU sim it is read straight from the link's entities: ManiSkill's ``Link.pose`` builds it through
        Python lists there at about 5x the cost, and the task reads the tip twice per step."""
        if self.scene.gpu_sim_enabled:
            return self.tcp.pose.raw_pose
        poses = [obj.entity_pose for obj in self.tcp._objs]
        return torch.from_numpy(
            np.stack([np.concatenate([pose.p, pose.q]) for pose in poses]).astype(np.float32, copy=False)
        )

    @property
    def tcp_pos(self) -> torch.Tensor:
        return self.tcp_raw_pose[:, :3]

    def joint_targets(self, action: torch.Tensor, control_mode: str = "pd_ee_delta_pose") -> torch.Tensor:
        """(num_envs, 6) the ``pd_joint_pos`` action that does what ``action`` in ``control_mode`` (an end-effector
        mode) does from the tool's current joints: the same drive targets, so the same motion. Demonstrations made
        in any mode are recorded in ``pd_joint_pos``, the mode ManiSkill's replay converts from."""
        controller = self._target_controllers.get(control_mode)
        if controller is None:
            config = self._controller_configs.get(control_mode, {}).get("arm")
            if not hasattr(config, "controller_cls") or not hasattr(config.controller_cls, "joint_targets"):
                modes = [
                    m for m, c in self._controller_configs.items() if hasattr(c["arm"].controller_cls, "joint_targets")
                ]
                raise ValueError(f"control_mode={control_mode!r} has no joint targets to convert; use one of {modes}")
            # Built apart from the agent's own controllers, so it never sets the drives' properties or targets.
            controller = config.controller_cls(config, self.robot, self._control_freq, scene=self.scene)
            self._target_controllers[control_mode] = controller
        return controller.joint_targets(torch.as_tensor(action, device=self.device))

    def sharp_edge_points_world(self, n_per_edge: int, tcp_raw_pose: torch.Tensor | None = None) -> torch.Tensor:
        """(num_envs, 2 * n_per_edge - 1, 3) world positions of points along the sharp edges (tip first).

        ``tcp_raw_pose`` (num_envs, 7): the tip's pose if already read (a read costs more than this whole method).
        """
        pts = self._sharp_points_local.get(n_per_edge)
        if pts is None:  # once per sampling: no host-to-device copy every step
            pts = torch.as_tensor(self.blade.sharp_edge_points(n_per_edge), dtype=torch.float64, device=self.device)
            self._sharp_points_local[n_per_edge] = pts
        raw = self.tcp_raw_pose if tcp_raw_pose is None else tcp_raw_pose
        # In float64: a float32 matmul would lose micrometres to TF32 on CUDA, where enabled.
        rot_t = quat_to_matrices(raw[:, 3:].to(torch.float64), *quat_matrix_constants(self.device))[:, 1]
        return raw[:, None, :3] + (pts[None] @ rot_t).to(raw.dtype)  # p + R x, row-wise


@register_agent()
class Keratome24(Keratome):
    uid = "keratome_2.4mm"
    blade = BladeGeometry.from_width_mm(2.4)
    urdf_path = str((KERATOME_ASSET_DIR / urdf_filename(2.4)).resolve())


@register_agent()
class Keratome22(Keratome):
    uid = "keratome_2.2mm"
    blade = BladeGeometry.from_width_mm(2.2)
    urdf_path = str((KERATOME_ASSET_DIR / urdf_filename(2.2)).resolve())


KERATOME_UIDS: dict[float, str] = {2.75: "keratome", 2.4: "keratome_2.4mm", 2.2: "keratome_2.2mm"}
assert set(KERATOME_UIDS) == set(BLADE_WIDTHS_MM)


def keratome_width_for_uid(uid: str) -> float:
    """The blade width (mm) of a registered keratome uid; ValueError listing the accepted uids otherwise."""
    for width, known in KERATOME_UIDS.items():
        if known == uid:
            return width
    raise ValueError(f"robot_uids={uid!r} is not a keratome; accepted: {sorted(KERATOME_UIDS.values())}")


def keratome_uid_for_width(width_mm: float) -> str:
    """The registered agent uid of the keratome of ``width_mm``; ValueError (listing the accepted) otherwise."""
    return KERATOME_UIDS[check_blade_width_mm(width_mm)]
