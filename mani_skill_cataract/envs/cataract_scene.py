"""CataractScene-v1: the scene of the incision task, without the tissue model: an eye, a keratome, three cameras.

:class:`CataractSceneEnv` is the base of :class:`~mani_skill_cataract.envs.cataract_incision.CataractIncisionEnv`,
which adds the tissue, the incision's bookkeeping, the reward and success. Alone it serves what needs the eye and
the tool but no cut: rendering studies, camera and controller checks, and the speed benchmarks' baselines. It has
no reward (``reward_mode="none"``) and never ends an episode itself.

Frames: the globe's centre at the world origin, the optical axis +z; in the top camera +x is to the right and +y to
the top of the image. The temporal side, where a clear corneal incision is usually made, is +x (the optic nerve
leaves nasally, toward -x).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.envs.utils.observations import parse_obs_mode_to_struct
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from mani_skill_cataract.agents.keratome import (
    CONTROL_MODES,
    POSE_ROTATION,
    Keratome,
    keratome_uid_for_width,
    keratome_width_for_uid,
)
from mani_skill_cataract.anatomy import Eye, EyeParams
from mani_skill_cataract.anatomy.geometry import sample_eye_params
from mani_skill_cataract.anatomy.meshes import STAGES
from mani_skill_cataract.envs.compat import BaseEnvFixes
from mani_skill_cataract.envs.eye_scene import EyeSceneBuilder
from mani_skill_cataract.incision import ToolReading
from mani_skill_cataract.rendering import select_render_backend

# Default control mode per stage: the low-poly stage has fewer degrees of freedom (the paper's curriculum).
STAGE_CONTROL_MODE = {"low_poly": "pd_ee_delta_pos", "high_poly": "pd_ee_delta_pose"}
SENSOR_SIZE = 128
CAMERA_DISTANCE_M = 0.07
CAMERA_FOV_RAD = math.radians(20.0)  # the eye's visible part (about 20 mm across) fills the frame at 70 mm
# Camera directions (elevation above the iris plane, azimuth from +x), distance as a multiple of CAMERA_DISTANCE_M
CAMERA_VIEWS = {
    "side": (35.0, -90.0, 1.0),  # from the patient's inferior side (-y)
    "corner": (50.0, -45.0, 1.0),  # from the inferior-temporal corner
    "human": (40.0, -60.0, 1.2),
}
START_HEIGHT_ABOVE_APEX_M = (1.0e-3, 5.0e-3)
START_RADIUS_M = 8.0e-3
START_PITCH_RAD = (math.radians(10.0), math.radians(35.0))
START_ROLL_RAD = math.radians(10.0)
# A tool that cannot turn (``hold_rotation``, ``pd_ee_delta_pos``) starts pointing at the eye's axis within this, as
# a hand brings the blade in: from any heading, a held blade must reach the one limbus point its heading enters at,
# and a policy's noise, not its mean action, learned to cut its way in from there (benchmarks/RESULTS.md).
START_HELD_HEADING_RAD = math.radians(30.0)
EDGE_SAMPLES_PER_EDGE = 9


@register_env("CataractScene-v1", max_episode_steps=200)
class CataractSceneEnv(BaseEnvFixes, BaseEnv):
    """**Scene:** a kinematic human eye (cornea, limbus, sclera with episcleral vessels, iris, lens, optic nerve) on a
    surgical drape, the keratome agent, and three 128x128 RGB sensor cameras as in the reference paper: ``top`` (the
    microscope's view down the optical axis), ``side`` (upper side view from the patient's inferior side) and
    ``corner`` (upper corner view). A 512x512 ``render_camera`` serves ``render()``.

    **Randomizations:** the tool starts at a random pose above the eye (its tip 1-5 mm above the apex's height,
    within 8 mm of the axis, any heading, pitched 10-35 degrees tip-down, rolled up to 10 degrees; a tool whose
    rotation is held heads at the eye's axis within 30 degrees); with
    ``randomize_anatomy`` every dimension of the eye within its published range.

    Keyword arguments (beyond ManiSkill's):

    - ``stage``: ``"high_poly"`` (default: smooth, textured, 6-DoF ``pd_ee_delta_pose`` control by default) or
      ``"low_poly"`` (flat shaded, no textures, translation-only ``pd_ee_delta_pos`` by default).
    - ``blade_width_mm``: 2.75 (default), 2.4 or 2.2; selects the keratome agent (or pass ``robot_uids``).
    - ``eye_params``: dict of :class:`~mani_skill_cataract.anatomy.EyeParams` fields to change from the defaults.
    - ``randomize_anatomy``: sample the eye per sub-scene at each reconfiguration (seeded by the reset seed); with
      one env ``reconfiguration_freq`` defaults to 1, a new eye every episode. Meshes of eyes other than the default
      are generated once and cached.
    - ``hold_rotation``: with ``pd_ee_delta_pose``, ignore the action's rotation (its last three numbers): the tool
      keeps its orientation, as in ``pd_ee_delta_pos``, with the 6-number action of the full mode. The curriculum's
      low-poly stage (``CataractIncisionLowPoly-v1``) holds it, so one policy, with its spaces, carries over.

    Observation extras (``obs["extra"]``): ``tcp_pose`` (7: position, wxyz quaternion of the blade tip),
    ``blade_axes`` (9: the tool's +x (where the tip points), +y (across the width) and +z (face normal) in the world,
    one after the other) and ``edge_to_eye_distance_m`` (1, metres: signed distance from the blade's sharp edge to the eye's outer surface,
    negative once the edge is in tissue).
    """

    SUPPORTED_ROBOTS = ["keratome", "keratome_2.4mm", "keratome_2.2mm"]
    SUPPORTED_REWARD_MODES = ["none"]
    agent: Keratome
    _tool: ToolReading | None = None  # the blade's reading at its current pose, while a step or reset holds it
    _holding_tool = False

    def __init__(
        self,
        num_envs: int = 1,
        obs_mode: str | None = None,
        reward_mode: str | None = None,
        control_mode: str | None = None,
        render_mode: str | None = None,
        *,
        stage: str = "high_poly",
        blade_width_mm: float | None = None,
        eye_params: dict[str, Any] | None = None,
        randomize_anatomy: bool = False,
        robot_uids: str | None = None,
        render_backend: str = "gpu",
        reconfiguration_freq: int | None = None,
        hold_rotation: bool = False,
        **kwargs,
    ):
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not accepted; use one of {list(STAGES)}")
        self.stage = stage
        control_mode = control_mode or STAGE_CONTROL_MODE[stage]
        if control_mode not in CONTROL_MODES:
            raise ValueError(f"control_mode={control_mode!r} is not accepted; use one of {list(CONTROL_MODES)}")
        if hold_rotation and control_mode != "pd_ee_delta_pose":
            raise ValueError(
                f"hold_rotation=True needs control_mode='pd_ee_delta_pose' (its rotation part is held), not "
                f"{control_mode!r}; pd_ee_delta_pos holds the rotation with a 3-number action"
            )
        self.hold_rotation = bool(hold_rotation)
        self.eye_overrides = dict(eye_params or {})
        self.default_eye_params = EyeParams.from_overrides(self.eye_overrides)
        self.randomize_anatomy = bool(randomize_anatomy)
        if reconfiguration_freq is None and self.randomize_anatomy:
            # A new eye every episode for a single env. Parallel envs auto-reset a few sub-scenes at a time, and
            # ManiSkill cannot rebuild part of a scene: there eyes change on reset(options=dict(reconfigure=True)).
            reconfiguration_freq = 1 if num_envs == 1 else 0
        self.eye: Eye | None = None
        # Cameras aim a little below the apex, at the limbus's height, so cornea and limbus sit mid-frame.
        self._view_target = np.array([0.0, 0.0, float(Eye([self.default_eye_params]).apex_m[0, 2]) - 1.5e-3])
        render_backend = select_render_backend(render_backend)
        visual = parse_obs_mode_to_struct(obs_mode or "state").visual
        self._makes_images = any(vars(visual).values()) or render_mode is not None  # where a wound is worth drawing
        if render_backend == "none" and any(vars(visual).values()):
            raise ValueError(
                f"render_backend='none' cannot serve obs_mode={obs_mode!r}; use a state obs mode ('state', "
                "'state_dict'), or a render backend ('gpu', 'cpu')"
            )
        super().__init__(
            num_envs=num_envs,
            obs_mode=obs_mode,
            reward_mode=reward_mode,
            control_mode=control_mode,
            render_mode=render_mode,
            robot_uids=self._keratome_uid(blade_width_mm, robot_uids),
            render_backend=render_backend,
            reconfiguration_freq=reconfiguration_freq,
            **kwargs,
        )

    def _keratome_uid(self, blade_width_mm: float | None, robot_uids: str | None) -> str:
        """The blade chosen by width or, as in other ManiSkill tasks, by robot uid; both must agree."""
        if robot_uids is None:
            return keratome_uid_for_width(2.75 if blade_width_mm is None else blade_width_mm)
        width = keratome_width_for_uid(robot_uids)
        if blade_width_mm is not None and keratome_uid_for_width(blade_width_mm) != robot_uids:
            raise ValueError(
                f"robot_uids={robot_uids!r} ({width} mm) does not match blade_width_mm={blade_width_mm}; "
                f"pass one of them (accepted robot_uids: {self.SUPPORTED_ROBOTS})"
            )
        return robot_uids

    @property
    def rotation_held(self) -> bool:
        """Whether actions leave the tool's orientation as it is (``hold_rotation``, or ``pd_ee_delta_pos``)."""
        return self.hold_rotation or self.agent.control_mode == "pd_ee_delta_pos"

    # ---------------------------------------------------------------------------------------------- config
    @property
    def _default_sim_config(self):
        # The tool is position driven and nothing collides: gravity only biases the drives. On the GPU the
        # sub-scenes sit side by side in one float32 world: ManiSkill's 5 m spacing would put 1024 envs up to
        # 80 m out, where float32 resolves 8 um (the voxels are 10-50 um); 0.15 m keeps the drapes apart and
        # 4096 envs within 5 m (0.5 um).
        return SimConfig(sim_freq=100, control_freq=20, spacing=0.15, scene_config=SceneConfig(gravity=np.zeros(3)))

    def _camera_pose(self, view: str) -> sapien.Pose:
        target = self._view_target
        if view == "top":
            return sapien_utils.look_at(target + [0, 0, CAMERA_DISTANCE_M], target, up=[0, 1, 0])
        elevation_deg, azimuth_deg, scale = CAMERA_VIEWS[view]
        e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
        direction = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        return sapien_utils.look_at(target + scale * CAMERA_DISTANCE_M * direction, target)

    @property
    def _default_sensor_configs(self):
        return [
            CameraConfig(uid, self._camera_pose(uid), SENSOR_SIZE, SENSOR_SIZE, CAMERA_FOV_RAD, 0.005, 0.5)
            for uid in ("top", "side", "corner")
        ]

    @property
    def _default_human_render_camera_configs(self):
        # The default shader blends alpha: with render_mode set, a glassy corneal surface shows to people.
        return CameraConfig(
            "render_camera", self._camera_pose("human"), 512, 512, CAMERA_FOV_RAD, 0.005, 0.5, shader_pack="default"
        )

    # ---------------------------------------------------------------------------------------------- scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_lighting(self, options: dict):
        # Microscope-style coaxial light from above plus a soft fill; no shadows (cost on software Vulkan).
        self.scene.set_ambient_light([0.35, 0.35, 0.35])
        self.scene.add_directional_light([0.2, 0.3, -1.0], [1.6, 1.55, 1.5])
        self.scene.add_directional_light([-0.5, -0.3, -0.4], [0.35, 0.35, 0.4])

    def _load_scene(self, options: dict):
        if self.randomize_anatomy:
            rngs = (
                np.random.default_rng(int(self._batched_episode_rng[i].randint(2**31))) for i in range(self.num_envs)
            )
            params = [sample_eye_params(rng, fixed=self.eye_overrides) for rng in rngs]
        else:
            params = [self.default_eye_params] * self.num_envs
        self.eye = Eye(params, device=self.device)
        self.eye_scene = EyeSceneBuilder(self, params, self.stage)
        self.eye_scene.build()

    @property
    def segmentation_ids(self) -> dict[str, int | torch.Tensor]:
        """Segmentation id of every eye part, the drape, each keratome link (``keratome/<link>``) and wound tile.

        An id is an int when it is the same in every sub-scene (always, unless anatomy is randomised on the
        GPU, where each sub-scene's eye is its own actor and the value is a (num_envs,) tensor).
        """

        def seg_id(obj):
            ids = obj.per_scene_id
            return int(ids[0]) if bool((ids == ids[0]).all()) else ids

        out = {name: seg_id(actor) for name, actor in self.eye_scene.scene_objects.items()}
        out.update({f"wound/{ti}_{tj}": seg_id(actor) for (ti, tj), actor in self.eye_scene.wound_tiles.items()})
        out.update({f"keratome/{link.name}": seg_id(link) for link in self.agent.robot.links})
        return out

    # ---------------------------------------------------------------------------------------------- episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self._place_tool(env_idx, self._episode_draws(env_idx))

    def _place_tool(self, env_idx: torch.Tensor, draws: torch.Tensor) -> None:
        """The tool at a random pose above the eye (``draws[:, :6]``), its tip 1-5 mm above the apex's height.

        Every point of the tool then lies outside the eye: the blade is pitched tip-down, so the rest of the
        tool is higher than the tip, and no part of the eye is higher than its apex.
        """
        u = lambda k, lo, hi: lo + (hi - lo) * draws[:, k]  # noqa: E731
        r = START_RADIUS_M * torch.sqrt(draws[:, 0])
        phi = u(1, -math.pi, math.pi)
        if self.rotation_held:  # phi + pi (back at the axis) + the spread, wrapped into [-pi, pi): yaw stops at 2 pi
            heading = (
                torch.remainder(phi + u(3, -START_HELD_HEADING_RAD, START_HELD_HEADING_RAD), 2 * math.pi) - math.pi
            )
        else:
            heading = u(3, -math.pi, math.pi)
        qpos = torch.stack(
            [
                r * torch.cos(phi),
                r * torch.sin(phi),
                self.eye.apex_m[env_idx, 2] + u(2, *START_HEIGHT_ABOVE_APEX_M),
                heading,
                u(4, *START_PITCH_RAD),
                u(5, -START_ROLL_RAD, START_ROLL_RAD),
            ],
            dim=1,
        )
        self.agent.reset(qpos)
        self._tool = None  # the tool moved

    def _episode_draws(self, env_idx: torch.Tensor) -> torch.Tensor:
        """(len(env_idx), 7) uniform draws of an episode's start: the tool's pose (0-5) and the task's target (6).

        From ManiSkill's per-sub-scene episode RNGs, not torch's global one: those are seeded by a seeded reset and
        carried on by the unseeded ones after it (auto-resets), so whole runs repeat from one seed."""
        draws = self._batched_episode_rng[env_idx.cpu().numpy()].rand(7)
        return torch.as_tensor(draws, dtype=torch.float32, device=self.device)

    def _get_obs_extra(self, info: dict):
        tool = self.tool_reading()
        # The blade's axes as well as its quaternion: cutting is moving along +x, which the axes give linearly and a
        # quaternion (sign-ambiguous, quadratic in its components) does not.
        return dict(
            tcp_pose=tool.pose,
            blade_axes=tool.rotation.transpose(1, 2).reshape(-1, 9).float(),
            edge_to_eye_distance_m=tool.edge_to_eye_m[:, None],
        )

    def edge_to_eye_distance(self) -> torch.Tensor:
        """(B,) signed distance (m) from the blade's sharp edge to the eye's outer surface."""
        return self.tool_reading().edge_to_eye_m

    def tool_reading(self) -> ToolReading:
        """The blade's pose and its sharp edge's distances to the eye, now.

        Observation, rules, reward and success all read it: within a step (after the physics) or a reset it is
        read once, since the tool cannot move until it ends; outside those (say, after moving the robot by hand)
        every call reads it afresh.
        """
        tool = self._tool
        if tool is None or not self._holding_tool:
            raw = self.agent.tcp_raw_pose
            points = self.agent.sharp_edge_points_world(EDGE_SAMPLES_PER_EDGE, raw)
            tool = ToolReading(raw, self.eye.surface_distance_m(points))
            if self._holding_tool:
                self._tool = tool
        return tool

    def _after_control_step(self):
        self._tool = None  # the physics moved the tool

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None):
        super().set_state_dict(state, env_idx)
        self._tool = None  # the tool moves

    def reset(self, seed=None, options=None):
        return self._holding_tool_reading(super().reset, seed=seed, options=options)

    def step(self, action):
        if self.hold_rotation and action is not None:
            action = torch.as_tensor(action).clone()
            action[..., POSE_ROTATION] = 0  # (the shape is checked on: a wrong one still gets its error)
        return self._holding_tool_reading(super().step, action)

    def _holding_tool_reading(self, call, *args, **kwargs):
        """``call`` with the tool read at most once per pose (see :meth:`tool_reading`)."""
        self._holding_tool, self._tool = True, None
        try:
            return call(*args, **kwargs)
        finally:
            self._holding_tool, self._tool = False, None

    # ---------------------------------------------------------------------------------------------- rendering
    # Every render path paints the wound's queued voxels first (see EyeSceneBuilder).
    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        self.eye_scene.paint_wound()
        return super()._get_obs_sensor_data(apply_texture_transforms)

    def render_human(self):
        self.eye_scene.paint_wound()
        return super().render_human()

    def render_rgb_array(self, camera_name: str | None = None):
        self.eye_scene.paint_wound()
        return super().render_rgb_array(camera_name)

    def render_all(self):
        self.eye_scene.paint_wound()
        return super().render_all()
