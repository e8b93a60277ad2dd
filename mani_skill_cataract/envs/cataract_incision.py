"""CataractIncision-v1: the incision phase of cataract surgery with a keratome on a parametric human eye.

Scene: a kinematic eye (cornea, limbus, sclera with episcleral vessels, iris, lens, optic nerve) on a surgical
drape, the keratome agent, and three 128x128 RGB sensor cameras as in the reference paper: ``top`` (the
microscope's view down the optical axis), ``side`` (upper side view from the patient's inferior side) and
``corner`` (upper corner view). A 512x512 ``render_camera`` serves ``render()``.

Frames follow the brief: the globe's centre at the world origin, the optical axis +z; in the top camera +x is
to the right and +y to the top of the image. The temporal side, where a clear corneal incision is usually
made, is +x (the optic nerve leaves nasally, toward -x).

Keyword arguments (beyond ManiSkill's):

- ``stage``: ``"high_poly"`` (default: smooth, textured, 6-DoF control by default) or ``"low_poly"`` (flat
  shaded, no textures, translation-only ``pd_ee_delta_pos`` control by default): the curriculum's two stages.
- ``blade_width_mm``: 2.75 (default), 2.4 or 2.2; selects the keratome agent.
- ``eye_params``: dict of :class:`~mani_skill_cataract.anatomy.EyeParams` fields to change from the defaults.
- ``randomize_anatomy``: sample every dimension within its published range per sub-scene at each
  reconfiguration (seeded by the reset seed); with one env ``reconfiguration_freq`` defaults to 1, i.e. a new
  eye every episode. Meshes and voxel grids of eyes other than the default are generated once and cached.
- ``voxel_size_m``: edge of the soft tissue model's voxels (default 0.05 mm; the reference paper used 0.01 mm;
  ``None`` switches the model off, and with it the task: the reward mode must then be ``"none"``, its default).
  ``elastic_limit_m``: per-tissue overrides (m) of the blunt indentation a tissue takes before it tears.

Tissue (see :mod:`mani_skill_cataract.tissue`): each step the blade's sharp edges cut the voxels they sweep and
its blunt parts press on intact tissue, which deforms elastically and tears only past its elastic limit. ``info`` holds, per tissue label (columns
indexed by :class:`~mani_skill_cataract.anatomy.Tissue`), ``tissue_cut`` and ``tissue_torn`` (voxels, cumulative),
``tissue_cut_step`` and ``tissue_torn_step`` (this step), ``tissue_stress_m3`` (tissue volume the blunt parts
displace now) and ``tissue_indentation_mm`` (their deepest indentation now), and ``tissue_torn_area_mm2`` (area of
tissue torn so far, all tissues). The cut state is part of the env state (``get_state_dict()["tissue"]``).

Observation extras (``obs["extra"]``): ``tcp_pose`` (7: position, wxyz quaternion of the blade tip) and
``edge_to_eye_distance_m`` (1, metres: signed distance from the blade's sharp edge to the eye's outer surface,
negative once the edge is in tissue; the paper's proximity input).

Task (the reference paper's, see the brief): cut a complete clear corneal incision.

- Correct tissue: the corneal layers inside the limbus. Wrong tissue (:data:`WRONG_TISSUES`): sclera, vessels,
  iris, lens capsule, lens, optic nerve, and in the low-poly stage the limbus too.
- The incision is **opened** when the internal opening (into the anterior chamber) is at least
  ``OPENED_WIDTH_FRACTION`` = 80 % of the blade's width wide. The only way to the posterior corneal surface is
  through the cornea from outside (the blade starts outside the eye; any other route cuts wrong tissue or, in the
  high-poly stage, the limbus), so an opened wound is a continuous one.
- ``success``: low poly (lenient): opened, no wrong tissue cut or torn. High poly: opened, then the blade
  withdrawn out of the eye (its edge outside the surface: the incision's last step), no wrong tissue and no
  technique flag raised (:mod:`mani_skill_cataract.technique`). ``fail``: wrong tissue cut or torn, or (high poly)
  a terminal flag (``technique_rules["terminal_flags"]``). ``terminated = success | fail``.
- Reward modes: ``dense`` (the paper's equation): ``reward_success`` while successful; ``reward_fail`` on failure;
  else ``reward_correct`` in a step whose edge cuts correct tissue before the wound is opened; otherwise
  ``-reward_time_penalty + reward_distance_per_mm * delta_d`` with ``delta_d`` (mm) the decrease of the blade tip's
  distance to the cornea's geometric centre (the centroid of its solid). High poly: minus
  ``reward_technique_penalty`` for each technique flag raised this step. ``normalized_dense``: dense divided by
  its largest possible magnitude (:attr:`CataractIncisionEnv.reward_scale`), so in [-1, 1]. ``sparse``: success
  minus fail. ``none``. The constants and why they are what they are: :class:`~mani_skill_cataract.reward.RewardParams`.
- Sectors (:mod:`mani_skill_cataract.sectors`): ``target_sector`` is one sector (index 0-5 or name), a list to
  draw from per episode (seeded, kept in the env state), or None (all six); ``sector_layout`` ``"symmetric"`` or
  ``"paper"``; ``observe_target=True`` adds its one-hot (6) to ``obs["extra"]["target_sector"]``.

``info`` keys (batched tensors): ``success``, ``fail``, ``stage`` (index into ``STAGES``), ``sector`` and
``half`` of the wound (-1 before there is one; the wound's measures read 0 then), ``target_sector``, ``in_target_sector``, ``incision_opened``,
the wound in mm and degrees (``wound_phi_deg``: clock angle of the external opening's centre;
``entry_inside_limbus_mm``: its distance inside the limbus's front edge; ``external_width_mm``,
``internal_width_mm``, ``tunnel_length_mm``, ``chamber_depth_mm``: deepest tip position below the posterior
cornea so far; ``perforations``; ``blade_angle_deg``: blade plane to iris plane now), the technique flags
``technique_<flag>`` (raised so far; all False in the low-poly stage) and the tissue counts above.
"""

from __future__ import annotations

import math
import warnings
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from mani_skill_cataract.agents.keratome import CONTROL_MODES, Keratome, keratome_uid_for_width, keratome_width_for_uid
from mani_skill_cataract.anatomy import Eye, EyeParams, Tissue
from mani_skill_cataract.anatomy.eye import mesh_dir
from mani_skill_cataract.anatomy.geometry import sample_eye_params
from mani_skill_cataract.anatomy.labels import CORNEA_LAYERS
from mani_skill_cataract.anatomy.meshes import (
    APPEARANCE,
    DRAPE_HEIGHT_M,
    GLASS_APPEARANCE,
    RENDER_MESH,
    RENDERED_PARTS,
    STAGES,
)
from mani_skill_cataract.arrays import NumpyOps, ops_for_device, state_rows
from mani_skill_cataract.envs.compat import BaseEnvFixes
from mani_skill_cataract.paths import EYE_ASSET_DIR
from mani_skill_cataract.rendering import select_render_backend
from mani_skill_cataract.reward import RewardParams
from mani_skill_cataract.sectors import SECTOR_NAMES, SectorLayout, angle_about_axis, check_sectors, half_of_sector
from mani_skill_cataract.technique import TECHNIQUE_FLAGS, TechniqueRules
from mani_skill_cataract.tissue import TissueModel, check_voxel_size
from mani_skill_cataract.tissue.model import check_elastic_limits
from mani_skill_cataract.tissue.store import grid_for_eye, wound_tile_dir
from mani_skill_cataract.tissue.visual import TEXELS_PER_TILE, TILES, WoundPainter
from mani_skill_cataract.tissue.wound import (
    OPENINGS,
    measure_opening,
    measure_openings,
    surface_voxels,
    tunnel_length,
    wound_geometry,
)

# Default control mode per stage: the low-poly stage has fewer degrees of freedom (the paper's curriculum).
STAGE_CONTROL_MODE = {"low_poly": "pd_ee_delta_pos", "high_poly": "pd_ee_delta_pose"}

SENSOR_SIZE = 128
CAMERA_DISTANCE_M = 0.07
CAMERA_FOV_RAD = math.radians(20.0)  # the eye's visible part (about 20 mm across) fills the frame at 70 mm
START_HEIGHT_ABOVE_APEX_M = (1.0e-3, 5.0e-3)
START_RADIUS_M = 8.0e-3
START_PITCH_RAD = (math.radians(10.0), math.radians(35.0))
START_ROLL_RAD = math.radians(10.0)
EDGE_SAMPLES_PER_EDGE = 9
DEFAULT_VOXEL_SIZE_M = 0.05e-3
OPENED_WIDTH_FRACTION = 0.8  # the internal opening's width, as a fraction of the blade's, that completes the cut
# The wound's entries of info: its measures (float32; mm, degrees) and its indices (int64)
WOUND_VALUE_KEYS = (
    "wound_phi_deg",
    "entry_inside_limbus_mm",
    "external_width_mm",
    "internal_width_mm",
    "tunnel_length_mm",
)
WOUND_INDEX_KEYS = ("sector", "half", "perforations")

_WRONG_HIGH = (
    Tissue.SCLERA,
    Tissue.VEIN,
    Tissue.ARTERY,
    Tissue.IRIS,
    Tissue.LENS_CAPSULE,
    Tissue.LENS,
    Tissue.OPTIC_NERVE,
)
WRONG_TISSUES = {"high_poly": _WRONG_HIGH, "low_poly": _WRONG_HIGH + (Tissue.LIMBUS,)}

# The reward's constants, registered as kwargs so that trajectory files record them.
DEFAULT_REWARD = RewardParams().kwargs()


def _needs_rendering(obs_mode: str | None) -> bool:
    """Whether an obs mode asks for camera data (ManiSkill's default obs mode is "state")."""
    if obs_mode is None:
        return False
    return any(
        k in obs_mode
        for k in ("rgb", "depth", "segmentation", "pointcloud", "sensor_data", "normal", "albedo", "position")
    )


@register_env(
    "CataractIncision-v1", max_episode_steps=200, technique_rules=TechniqueRules().to_dict(), **DEFAULT_REWARD
)
class CataractIncisionEnv(BaseEnvFixes, BaseEnv):
    """Cataract-surgery incision with a keratome (see the module docstring for arguments and frames)."""

    SUPPORTED_ROBOTS = ["keratome", "keratome_2.4mm", "keratome_2.2mm"]
    SUPPORTED_REWARD_MODES = ["dense", "normalized_dense", "sparse", "none"]
    agent: Keratome
    _pose_cache: Mapping = MappingProxyType({})  # see _per_pose; a dict of its own inside step() and reset()
    _hold_tool_state = False  # inside step() or reset(): the tool does not move after the physics

    def __init__(
        self,
        *args,
        stage: str = "high_poly",
        blade_width_mm: float | None = None,
        eye_params: dict[str, Any] | None = None,
        randomize_anatomy: bool = False,
        voxel_size_m: float | None = DEFAULT_VOXEL_SIZE_M,
        elastic_limit_m: dict | None = None,
        target_sector: int | str | list | None = None,
        sector_layout: str = "symmetric",
        observe_target: bool = False,
        technique_rules: dict | None = None,
        reward_correct: float = DEFAULT_REWARD["reward_correct"],
        reward_success: float = DEFAULT_REWARD["reward_success"],
        reward_fail: float = DEFAULT_REWARD["reward_fail"],
        reward_time_penalty: float = DEFAULT_REWARD["reward_time_penalty"],
        reward_distance_per_mm: float = DEFAULT_REWARD["reward_distance_per_mm"],
        reward_technique_penalty: float = DEFAULT_REWARD["reward_technique_penalty"],
        robot_uids: str | None = None,
        control_mode: str | None = None,
        render_backend: str = "gpu",
        reconfiguration_freq: int | None = None,
        **kwargs,
    ):
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is not accepted; use one of {list(STAGES)}")
        self.stage = stage
        # The blade is chosen by width or, as in other ManiSkill tasks, by robot uid; both must agree.
        if robot_uids is None:
            uid = keratome_uid_for_width(2.75 if blade_width_mm is None else blade_width_mm)
        else:
            uid = robot_uids
            width = keratome_width_for_uid(uid)
            if blade_width_mm is not None and keratome_uid_for_width(blade_width_mm) != uid:
                raise ValueError(
                    f"robot_uids={robot_uids!r} ({width} mm) does not match blade_width_mm={blade_width_mm}; "
                    f"pass one of them (accepted robot_uids: {self.SUPPORTED_ROBOTS})"
                )
        control_mode = control_mode or STAGE_CONTROL_MODE[stage]
        if control_mode not in CONTROL_MODES:
            raise ValueError(f"control_mode={control_mode!r} is not accepted; use one of {list(CONTROL_MODES)}")
        self.eye_overrides = dict(eye_params or {})
        self.default_eye_params = EyeParams.from_overrides(self.eye_overrides)
        self.randomize_anatomy = bool(randomize_anatomy)
        if reconfiguration_freq is None and self.randomize_anatomy:
            # A new eye every episode for a single env. Parallel envs auto-reset a few sub-scenes at a time,
            # and ManiSkill cannot rebuild part of a scene: there the eyes change on reset(options=dict(reconfigure=True)).
            reconfiguration_freq = 1 if kwargs.get("num_envs", args[0] if args else 1) == 1 else 0
        self.eye: Eye | None = None
        self.voxel_size_m = None if voxel_size_m is None else check_voxel_size(voxel_size_m)
        self.elastic_limit_m = check_elastic_limits(elastic_limit_m)
        self.tissue: TissueModel | None = None
        self.target_sectors = check_sectors(target_sector)
        self.sector_layout = SectorLayout.named(sector_layout)
        self.observe_target = bool(observe_target)
        self.technique_rules = TechniqueRules.from_kwargs(technique_rules)
        self.reward_params = RewardParams(
            correct=reward_correct,
            success=reward_success,
            fail=reward_fail,
            time_penalty=reward_time_penalty,
            distance_per_mm=reward_distance_per_mm,
            technique_penalty=reward_technique_penalty,
        )
        reward_mode = kwargs.get("reward_mode") or (args[2] if len(args) > 2 else None)
        if self.voxel_size_m is None and reward_mode is None:
            kwargs["reward_mode"] = reward_mode = "none"  # the scene alone: nothing to reward
        if self.voxel_size_m is None and reward_mode != "none":
            raise ValueError(
                f"reward_mode={reward_mode!r} needs the tissue model (success, failure and reward are measured on "
                "it): give a voxel_size_m, or use reward_mode='none' with voxel_size_m=None"
            )
        # Cameras aim a little below the apex, at the limbus's height, so cornea and limbus sit mid-frame.
        self._view_target = np.array([0.0, 0.0, float(Eye([self.default_eye_params]).apex_m[0, 2]) - 1.5e-3])
        render_backend = select_render_backend(render_backend)
        obs_mode = kwargs.get("obs_mode") or (args[1] if len(args) > 1 else None)
        # The wound's tiles (16 actors and textures per env) only where images are made: sensor obs or render().
        self._draws_wound = (
            _needs_rendering(obs_mode)
            or (kwargs.get("render_mode") or (args[4] if len(args) > 4 else None)) is not None
        )
        self._wound_painter: WoundPainter | None = None
        self._warned_undrawn = False
        if render_backend == "none" and _needs_rendering(obs_mode):
            raise ValueError(
                f"render_backend='none' cannot serve obs_mode={obs_mode!r}; use a state obs mode ('state', "
                "'state_dict'), or a render backend ('gpu', 'cpu')"
            )
        super().__init__(
            *args,
            robot_uids=uid,
            control_mode=control_mode,
            render_backend=render_backend,
            reconfiguration_freq=reconfiguration_freq,
            **kwargs,
        )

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
        d = CAMERA_DISTANCE_M
        if view == "top":
            return sapien_utils.look_at(target + [0, 0, d], target, up=[0, 1, 0])
        if view == "side":  # from the patient's inferior side (-y), 35 deg above the iris plane
            e = math.radians(35.0)
            return sapien_utils.look_at(target + d * np.array([0, -math.cos(e), math.sin(e)]), target)
        if view == "corner":  # from the inferior-temporal corner, 50 deg above the iris plane
            e, a = math.radians(50.0), math.radians(-45.0)
            return sapien_utils.look_at(
                target + d * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), target
            )
        if view == "human":
            e, a = math.radians(40.0), math.radians(-60.0)
            return sapien_utils.look_at(
                target + 1.2 * d * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), target
            )
        raise KeyError(view)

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
            params = [
                sample_eye_params(
                    np.random.default_rng(int(self._batched_episode_rng[i].randint(2**31))), fixed=self.eye_overrides
                )
                for i in range(self.num_envs)
            ]
        else:
            params = [self.default_eye_params] * self.num_envs
        self.eye = Eye(params, device=self.device)
        materials = self._materials()
        self.eye_parts: dict[str, Actor] = {}
        shared = len(set(params)) == 1
        for part in RENDERED_PARTS:
            if shared:
                self.eye_parts[part] = self._build_part(part, mesh_dir(params[0], self.stage), materials[part], None)
            else:
                actors = [
                    self._build_part(part, mesh_dir(p, self.stage), materials[part], i) for i, p in enumerate(params)
                ]
                self.eye_parts[part] = Actor.merge(actors, name=part)
        self.drape = self._build_drape()
        if self.voxel_size_m is not None:
            if not shared:
                raise ValueError(
                    "randomize_anatomy with num_envs > 1 needs voxel_size_m=None: parallel envs share one voxel grid"
                )
            grid = grid_for_eye(params[0], self.voxel_size_m, device=self.device, cache=not self.randomize_anatomy)
            self.tissue = TissueModel(grid, self.agent.blade, self.num_envs, self.device, self.elastic_limit_m)
            self._allocate_task_state()
            if self._render_device is not None and self._draws_wound:
                self._build_wound_tiles(params[0], grid)
        if self.render_mode is not None and not self.gpu_sim_enabled:
            # Hidden from the sensors (their shader cannot blend); shown to people. On the GPU, ManiSkill hides
            # actors by moving them (with GPU round trips every capture), so the human view matches the sensors there.
            glass = sapien.render.RenderMaterial(
                base_color=list(GLASS_APPEARANCE["base_color"]), roughness=GLASS_APPEARANCE["roughness"], metallic=0.0
            )
            builder = self.scene.create_actor_builder()
            builder.add_visual_from_file(
                str(mesh_dir(params[0], self.stage) / "render" / "cornea_glass.glb"), material=glass
            )
            builder.initial_pose = sapien.Pose()
            glass_actor = builder.build_kinematic(name="cornea_glass")  # hide_visual needs a body
            self.scene.remove_from_state_dict_registry(glass_actor)  # a view aid, not state: same state either way
            self._hidden_objects.append(glass_actor)

    def _build_wound_tiles(self, params: EyeParams, grid) -> None:
        """Per sub-scene, the textured tiles that show the wound (see :mod:`mani_skill_cataract.tissue.visual`)."""
        folder = wound_tile_dir(params, grid)
        self._wound_painter = WoundPainter(grid, self.num_envs)
        self._unpainted: list[tuple[torch.Tensor, torch.Tensor]] = []  # (env, ids) removed since the last paint
        self._wound_textures: dict[tuple[int, int, int], sapien.render.RenderTexture2D] = {}
        self._wound_bodies: dict[tuple[int, int, int], list] = {}
        self.wound_tiles: dict[tuple[int, int], Actor] = {}
        blank = np.zeros((TEXELS_PER_TILE, TEXELS_PER_TILE, 4), dtype=np.uint8)
        for ti in range(TILES):
            for tj in range(TILES):
                per_scene = []
                for i in range(self.num_envs):
                    texture = sapien.render.RenderTexture2D(blank, "R8G8B8A8Unorm", filter_mode="nearest")
                    material = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.6)
                    material.base_color_texture = texture
                    builder = self.scene.create_actor_builder()
                    builder.add_visual_from_file(str(folder / f"tile_{ti}_{tj}.glb"), material=material)
                    builder.set_scene_idxs([i])
                    builder.initial_pose = sapien.Pose()
                    actor = builder.build_static(name=f"wound_{ti}_{tj}-{i}")
                    self._wound_textures[(i, ti, tj)] = texture
                    self._wound_bodies[(i, ti, tj)] = [
                        o.find_component_by_type(sapien.render.RenderBodyComponent) for o in actor._objs
                    ]
                    per_scene.append(actor)
                self.wound_tiles[(ti, tj)] = Actor.merge(per_scene, name=f"wound_{ti}_{tj}")
        for key in self._wound_bodies:
            self._show_tile(key, False)

    def _show_tile(self, key: tuple[int, int, int], visible: bool) -> None:
        # On the CPU renderer an empty tile is not drawn at all; the GPU draws every tile (its alpha hides it).
        if not self.gpu_sim_enabled:
            for body in self._wound_bodies[key]:
                body.visibility = 1.0 if visible else 0.0

    def _refresh_wound(self, env: int, tiles) -> None:
        for ti, tj in tiles:
            image = self._wound_painter.images[env, ti, tj]
            self._wound_textures[(env, ti, tj)].upload(np.ascontiguousarray(image))
            self._show_tile((env, ti, tj), bool(image[..., 3].any()))

    def _paint_wound(self) -> None:
        """Paint what steps removed since the last paint. Steps only queue it and every render path paints first
        (:meth:`_get_obs_sensor_data`, :meth:`render_human`, :meth:`render_rgb_array`, :meth:`render_all`), so an
        env that steps with state obs and renders now and then does not paint and upload textures every step."""
        if self._wound_painter is None:
            if self.tissue is not None and self._render_device is not None and not self._warned_undrawn:
                warnings.warn(
                    "this env was made with a state obs mode and no render_mode, so it draws no wound: its images show "
                    "the eye uncut; give it a render_mode or a visual obs mode to see the wound",
                    stacklevel=3,
                )
                self._warned_undrawn = True
            return
        if not self._unpainted:
            return
        env, ids = (torch.cat(x) for x in zip(*self._unpainted))
        self._unpainted = []
        for e in torch.unique(env).tolist():
            self._refresh_wound(e, self._wound_painter.paint(e, ids[env == e]))

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        self._paint_wound()
        return super()._get_obs_sensor_data(apply_texture_transforms)

    def render_human(self):
        self._paint_wound()
        return super().render_human()

    def render_rgb_array(self, camera_name: str | None = None):
        self._paint_wound()
        return super().render_rgb_array(camera_name)

    def render_all(self):
        self._paint_wound()
        return super().render_all()

    def _repaint_wound(self, envs) -> None:
        """Repaint environments from their whole cut state (after a reset or a state restore)."""
        if self._wound_painter is None:
            return
        self._paint_wound()  # the queue's other envs; these are repainted whole below
        for env in envs:
            held = self._wound_painter.painted_tiles(env)
            self._wound_painter.clear(env)
            self._refresh_wound(env, held | self._wound_painter.paint(env, self.tissue.removed_ids(env)))

    def _materials(self) -> dict[str, sapien.render.RenderMaterial]:
        out = {}
        for part, look in APPEARANCE.items():
            mat = sapien.render.RenderMaterial(
                base_color=list(look["base_color"]), roughness=look["roughness"], metallic=look["metallic"]
            )
            if self.stage == "high_poly" and look["texture"]:
                # Mipmaps: a 1024-texel texture drawn over ~100 pixels would otherwise alias and thrash caches.
                mat.base_color_texture = sapien.render.RenderTexture2D(
                    str(EYE_ASSET_DIR / "textures" / look["texture"]), mipmap_levels=6
                )
                mat.base_color = [1.0, 1.0, 1.0, look["base_color"][3]]
            out[part] = mat
        return out

    def _build_part(self, part: str, folder, material, scene_idx: int | None) -> Actor:
        builder = self.scene.create_actor_builder()
        builder.add_visual_from_file(str(folder / f"{RENDER_MESH[part]}.glb"), material=material)
        name = part
        if scene_idx is not None:
            builder.set_scene_idxs([scene_idx])
            name = f"{part}-{scene_idx}"
        builder.initial_pose = sapien.Pose()
        return builder.build_static(name=name)

    def _build_drape(self) -> Actor:
        # A surgical drape around the eye: the dark field the eye is seen against.
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(
            pose=sapien.Pose([0, 0, DRAPE_HEIGHT_M], [0.7071068, 0, 0.7071068, 0]),
            radius=0.06,
            half_length=0.0005,
            material=sapien.render.RenderMaterial(base_color=[0.12, 0.3, 0.33, 1.0], roughness=0.9),
        )
        builder.initial_pose = sapien.Pose()
        return builder.build_static(name="drape")

    @property
    def segmentation_ids(self) -> dict[str, int | torch.Tensor]:
        """Segmentation id of every eye part, the drape, each keratome link (``keratome/<link>``) and wound tile.

        An id is an int when it is the same in every sub-scene (always, unless anatomy is randomised on the
        GPU, where each sub-scene's eye is its own actor and the value is a (num_envs,) tensor).
        """

        def seg_id(obj):
            ids = obj.per_scene_id
            return int(ids[0]) if bool((ids == ids[0]).all()) else ids

        out = {name: seg_id(actor) for name, actor in self.eye_parts.items()}
        out["drape"] = seg_id(self.drape)
        for (ti, tj), actor in getattr(self, "wound_tiles", {}).items():
            out[f"wound/{ti}_{tj}"] = seg_id(actor)
        for link in self.agent.robot.links:
            out[f"keratome/{link.name}"] = seg_id(link)
        return out

    # ---------------------------------------------------------------------------------------------- episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        """The tool starts at a random pose above the eye, its tip 1-5 mm above the apex's height.

        Every point of the tool then lies outside the eye: the blade is pitched tip-down, so the rest of the
        tool is higher than the tip, and no part of the eye is higher than its apex.
        """
        dev = self.device
        # Drawn from ManiSkill's per-sub-scene episode RNGs, not torch's global one: those are seeded by a seeded
        # reset and carried on by the unseeded ones after it (auto-resets), so whole runs repeat from one seed.
        draws = torch.as_tensor(
            self._batched_episode_rng[env_idx.cpu().numpy()].rand(7), dtype=torch.float32, device=dev
        )
        u = lambda k, lo, hi: lo + (hi - lo) * draws[:, k]  # noqa: E731
        r = START_RADIUS_M * torch.sqrt(draws[:, 0])
        phi = u(1, -math.pi, math.pi)
        apex_z = self.eye.apex_m[env_idx, 2]
        qpos = torch.stack(
            [
                r * torch.cos(phi),
                r * torch.sin(phi),
                apex_z + u(2, *START_HEIGHT_ABOVE_APEX_M),
                u(3, -math.pi, math.pi),
                u(4, *START_PITCH_RAD),
                u(5, -START_ROLL_RAD, START_ROLL_RAD),
            ],
            dim=1,
        )
        self.agent.reset(qpos)
        self._pose_cache = {}  # the tool moved
        if self.tissue is not None:
            self.tissue.reset(env_idx)
            self._repaint_wound(env_idx.tolist())
            choices = torch.tensor(self.target_sectors, device=dev)
            pick = torch.clamp((draws[:, 6] * len(choices)).long(), max=len(choices) - 1)
            self._target[env_idx] = choices[pick]
            for x in (self._flags, self._opened, self._new_flags):
                x[env_idx] = False
            self._chamber_depth[env_idx] = 0.0
            self._forget_wound(env_idx)
            self._measure_wound(dict.fromkeys(OPENINGS, env_idx))

    def _get_obs_extra(self, info: dict):
        extra = dict(tcp_pose=self._tool_state()[0], edge_to_eye_distance_m=self.edge_to_eye_distance()[:, None])
        if self.observe_target and self.tissue is not None:
            extra["target_sector"] = torch.nn.functional.one_hot(self._target, len(SECTOR_NAMES)).to(torch.float32)
        if self.tissue is not None and self.obs_mode_struct.use_state:
            # A compact summary, never the grid: voxels removed and stress per tissue, and how deep the tip is.
            ops, v, t = self._ops, self._ops.view, self.tissue
            summary = dict(
                tissue_removed=v(t.cut_count) + v(t.torn_count),
                tissue_stress_m3=v(t.stress_m3),
                tip_depth_m=-v(self._tool_state()[1])[:, :1],  # the edge's first point is the tip
            )
            extra.update({k: ops.tensor(ops.astype(x, ops.float32)) for k, x in summary.items()})
        return extra

    def edge_to_eye_distance(self) -> torch.Tensor:
        """(B,) signed distance (m) from the blade's sharp edge to the eye's outer surface."""
        ops = ops_for_device(self.device)  # NumPy on the CPU, as the distances are made
        return self._per_pose("edge_distance", lambda: ops.tensor(ops.amin(ops.view(self._tool_state()[1]), 1)))

    def _tool_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The tip's raw pose (B, 7) and the signed distances (B, K) of the sharp edge's points (tip first) to the
        eye's surface."""

        def read():
            raw = self.agent.tcp_raw_pose
            ops = ops_for_device(raw.device)  # on the CPU NumPy, as the bookkeeping (evaluate)
            points = self.agent.sharp_edge_points_world(EDGE_SAMPLES_PER_EDGE, ops.view(raw))
            return raw, ops.tensor(self.eye.surface_distance_m(points))

        return self._per_pose("tool", read)

    def _per_pose(self, key: str, compute):
        """A value that depends on the tool's pose alone.

        Observation, rules, reward and success all ask for these: within a step (after the physics) or a reset
        each is computed once, since the tool cannot move until it ends; outside those (say, a call after moving
        the robot by hand) every call computes it afresh.
        """
        value = self._pose_cache.get(key)
        if value is None:
            value = compute()
            if self._hold_tool_state:
                self._pose_cache[key] = value
        return value

    def evaluate(self) -> dict:
        if self.tissue is None:
            return dict()
        # Few calls: a step on one CPU env is bound by their count, so there this runs on NumPy views of the state
        # (a NumPy call costs a fifth of a torch call), on CUDA on torch (self._ops); the entries are torch. Every
        # entry is new data (gymnasium's rule; tested): values the env keeps or updates in place are copied, so that
        # an info kept (say, an episode's final one) does not change when the env steps on.
        ops, v, t = self._ops, self._ops.view, self.tissue
        counts = ops.stack([v(t.cut_count), v(t.torn_count), v(t.step_cut), v(t.step_torn)])  # a copy: rows contiguous
        wrong = (counts[0] + counts[1])[:, self._wrong_labels].any(1)
        flags = ops.copy(v(self._flags).T)  # one contiguous row per flag
        opened = ops.copy(v(self._opened))
        complete = (
            opened if self.stage == "low_poly" else opened & (v(self.edge_to_eye_distance()) > 0)
        )  # high: withdrawn too
        target = ops.copy(v(self._target))
        torn_area = t.torn_area_of(counts[1])  # m^2
        fail = wrong | flags[self._terminal_flags].any(0)
        if self.stage == "high_poly":
            fail = fail | self.technique_rules.gross_tear(torn_area)
        values = dict(
            success=complete & ~wrong & ~flags.any(0),
            fail=fail,
            target_sector=target,
            in_target_sector=self._wound_indices[0] == target,
            incision_opened=opened,
            chamber_depth_mm=v(self._chamber_depth) * 1e3,
            blade_angle_deg=self._blade_angle_deg(),
        )
        info = {k: ops.tensor(x) for k, x in values.items()}
        # The stage and the wound's entries change seldom: copies of them, never the same data twice.
        info["stage"] = ops.tensor(ops.copy(v(self._stage_index)))
        info.update(zip(WOUND_VALUE_KEYS, ops.tensor(ops.copy(self._wound_values)).unbind(0)))
        info.update(zip(WOUND_INDEX_KEYS, ops.tensor(ops.copy(self._wound_indices)).unbind(0)))
        info.update(zip(self._flag_keys, ops.tensor(flags).unbind(0)))
        info.update(
            zip(("tissue_cut", "tissue_torn", "tissue_cut_step", "tissue_torn_step"), ops.tensor(counts).unbind(0))
        )
        info["tissue_stress_m3"] = ops.tensor(ops.astype(v(t.stress_m3), ops.float32))
        info["tissue_indentation_mm"] = ops.tensor(ops.astype(v(t.indentation_m) * 1e3, ops.float32))
        info["tissue_torn_area_mm2"] = ops.tensor(ops.astype(torn_area * 1e6, ops.float32))
        return info

    # ---------------------------------------------------------------------------------------------- reward
    @property
    def reward_scale(self) -> float:
        """The largest magnitude a dense reward step can take: ``normalized_dense`` divides by it."""
        # The tip moves at most one step's translation (per axis) per step; rotations turn about the tip.
        flags = len(TECHNIQUE_FLAGS) if self.stage == "high_poly" else 0
        return self.reward_params.scale(flags, self.agent.MAX_STEP_TRANSLATION_M * 1e3)

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        p, ops, v = self.reward_params, self._ops, self._ops.view  # NumPy views on the CPU, as in evaluate()
        correct = v(self.tissue.step_cut)[:, self._cornea_labels].any(1) & ~v(self._opened)
        tip = ops.stack([v(self._tcp_before)[:, :3], v(self._tool_state()[0])[:, :3]])  # before, after
        distance = ops.norm(tip - v(self.eye.cornea_center_m))
        delta_d_mm = 1e3 * (distance[0] - distance[1])
        shaping = -p.time_penalty + p.distance_per_mm * delta_d_mm
        reward = ops.where(correct, p.correct, shaping)
        reward = ops.where(v(info["fail"]), p.fail, reward)
        reward = ops.where(v(info["success"]), p.success, reward)
        if self.stage == "high_poly":
            reward = reward - p.technique_penalty * ops.astype(v(self._new_flags).sum(1), ops.float32)
        return ops.tensor(ops.astype(reward, ops.float32))

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / self.reward_scale

    # ---------------------------------------------------------------------------------------------- incision
    def _allocate_task_state(self) -> None:
        B, dev = self.num_envs, self.device
        self._target = torch.zeros(B, dtype=torch.int64, device=dev)
        self._flags = torch.zeros(B, len(TECHNIQUE_FLAGS), dtype=torch.bool, device=dev)  # raised so far
        self._new_flags = torch.zeros_like(self._flags)  # raised this step (reward)
        self._opened = torch.zeros(B, dtype=torch.bool, device=dev)
        self._chamber_depth = torch.zeros(B, dtype=torch.float32, device=dev)  # deepest so far (m)
        self._use_task_ops(ops_for_device(dev))
        self._stage_index = torch.full((B,), STAGES.index(self.stage), dtype=torch.int64, device=dev)
        self._flag_keys = [f"technique_{name}" for name in TECHNIQUE_FLAGS]
        # The openings' voxels (removed corneal surface voxels), collected as steps remove them: measuring the
        # wound then never revisits the whole cut. Arrays of self._ops; the measures are torch (written through
        # views on the CPU).
        none = torch.zeros(0, dtype=torch.int64, device=dev)
        empty = surface_voxels(self.tissue, none, none)
        self._surface = {name: tuple(self._array(x) for x in pair) for name, pair in empty.items()}
        self._wound = measure_openings(self.tissue.grid, empty, B)
        self._centres = {name: self._wound[f"{name}_center_m"].double() for name in OPENINGS}  # the tunnel's ends
        self._refresh_wound_info()

    def _use_task_ops(self, ops) -> None:
        """The arrays of the per-step bookkeeping (info, reward, rules, the wound's measures): NumPy views of the
        state on the CPU, torch on CUDA (a test runs both on the CPU). Index arrays are made once, not every step."""
        self._ops = ops
        index = lambda values: ops.view(torch.tensor([int(x) for x in values], dtype=torch.int64, device=self.device))  # noqa: E731
        self._wrong_labels = index(WRONG_TISSUES[self.stage])
        self._cornea_labels = index(CORNEA_LAYERS)
        self._terminal_flags = index(TECHNIQUE_FLAGS.index(f) for f in self.technique_rules.terminal_flags)
        if hasattr(self, "_surface"):
            self._surface = {name: tuple(self._array(x) for x in pair) for name, pair in self._surface.items()}
            self._refresh_wound_info()  # its arrays, in the new kind

    def _array(self, x):
        """``x`` (a torch tensor, a NumPy array or a sequence of ints) as an array of ``self._ops``."""
        if isinstance(x, np.ndarray):
            return x if self._ops is NumpyOps else torch.from_numpy(x).to(self.device)
        return self._ops.view(torch.as_tensor(x, device=self.device))

    def _forget_wound(self, envs: torch.Tensor) -> None:
        """Drop the collected opening voxels of ``envs`` (reset, or about to be restored)."""
        envs = self._array(envs)
        for name, (env, ijk) in self._surface.items():
            keep = ~self._ops.isin(env, envs)
            self._surface[name] = (env[keep], ijk[keep])

    def _add_wound(self, env: torch.Tensor, ids: torch.Tensor) -> dict:
        """Collect the opening voxels among removed voxels (env, ids); returns, per opening, the envs it grew in."""
        new = surface_voxels(self.tissue, self._array(env), self._array(ids))
        for name, (e, ijk) in new.items():
            old_e, old_ijk = self._surface[name]
            self._surface[name] = (self._ops.cat([old_e, e]), self._ops.cat([old_ijk, ijk]))
        return {name: e for name, (e, _) in new.items()}

    def _measure_wound(self, grown: dict) -> None:
        """Re-measure the openings that changed (opening name -> env indices, repeats allowed) from their voxels;
        the others keep their values. Only the changed ones: the internal opening's perforation count is the
        dearest measure, and the external opening grows for many steps before the chamber is reached."""
        ops, v = self._ops, self._ops.view
        changed = []
        for name, envs in grown.items():
            envs = ops.unique(ops.astype(self._array(envs), ops.int64))
            if not len(envs):
                continue
            env, ijk = self._surface[name]
            sel = ops.isin(env, envs)
            for k, x in measure_opening(
                self.tissue.grid, name, ops.searchsorted(envs, env[sel]), ijk[sel], len(envs)
            ).items():
                if k.endswith("_center_m"):
                    v(self._centres[name])[envs] = x
                    x = ops.astype(x, ops.float32)
                v(self._wound[k])[envs] = x
            changed.append(envs)
        if changed:
            envs = ops.unique(ops.cat(changed))
            centre = {name: v(self._centres[name])[envs] for name in OPENINGS}
            v(self._wound["tunnel_length_m"])[envs] = tunnel_length(centre["external"], centre["internal"])
            self._refresh_wound_info()

    def _refresh_wound_info(self) -> None:
        """The wound's entries of ``info`` (mm, degrees) as two arrays of ``self._ops``, rebuilt only when a wound
        changes (``evaluate`` hands out copies: every call's info is new data)."""
        ops, v = self._ops, self._ops.view
        w = {k: v(x) for k, x in self._wound.items()}
        phi = angle_about_axis(w["external_center_m"])
        sector = self.sector_layout.sector_of(phi)
        # m, NaN without an external opening: the rules read it every step
        inside = ops.astype(v(self.eye.limbus_radius_m), ops.float32) - ops.norm(w["external_center_m"][:, :2])
        self._entry_inside_limbus = ops.tensor(inside)
        # Measures of a wound that is not there yet read 0 (sector and half read -1 then), not NaN: NaN != NaN
        # breaks every equality check on info (gymnasium's check_env, replays compared step by step). Converted
        # together: a wound changes on many steps of an incision.
        lengths = ops.stack([inside, w["external_width_m"], w["internal_width_m"], w["tunnel_length_m"]])
        self._wound_values = ops.nan_to_num(
            ops.astype(ops.cat([ops.rad2deg(phi)[None], lengths * 1e3]), ops.float32), nan=0.0
        )
        self._wound_indices = ops.stack(
            [sector, half_of_sector(sector), ops.astype(w["internal_perforations"], ops.int64)]
        )

    def _blade_angle_deg(self):
        """(B,) angle (degrees) between the blade's plane and the iris plane: that of its face normal to the axis
        (an array of ``self._ops``)."""

        def angle():
            ops = self._ops
            xy = ops.view(self._tool_state()[0])[:, 4:6]  # wxyz: x, y
            normal_z = 1 - 2 * (xy * xy).sum(1)  # z component of the tool's +z axis (the face normal) in the world
            return ops.rad2deg(ops.arccos(ops.clip(abs(normal_z), hi=1.0)))

        return self._per_pose("blade_angle_deg", angle)

    def _tip_in_eye(self):
        """(B,) bool: the tip is in the cornea; (B,) float32 m: its depth below the posterior cornea (0 unless
        inside it). Arrays of ``self._ops``."""
        ops, v = self._ops, self._ops.view
        raw, distance = self._tool_state()
        p = v(raw)[:, :3]
        r = ops.norm(p[:, :2])
        z = ops.astype(p[:, 2], ops.float64)
        under = r < v(self.eye.limbus_radius_m)
        posterior = self.eye.cornea_posterior_z_m(r)
        in_cornea = under & (z <= self.eye.cornea_anterior_z_m(r)) & (z >= posterior)
        in_chamber = under & (z < posterior) & (v(distance)[:, 0] < 0)  # the edge's first point is the tip
        return in_cornea, ops.astype(ops.where(in_chamber, posterior - z, 0.0), ops.float32)

    def _update_incision(self, env, ids) -> None:
        """After the tissue step, which removed voxels ``(env, ids)`` (arrays of ``self._ops``): re-measure changed
        wounds, latch the opening, check the technique rules. On NumPy views of the state on the CPU (see
        :meth:`evaluate`)."""
        t, ops, v = self.tissue, self._ops, self._ops.view
        opened, new_flags = v(self._opened), v(self._new_flags)  # updated in place, through the views
        if len(ids):
            self._measure_wound(self._add_wound(env, ids))
        elif not self.gpu_sim_enabled and not opened.any() and (v(self._tool_state()[1]) > 0).all():
            # Nothing removed and the whole edge outside the eye before any opening: no measure or rule can change.
            # (A host sync, so on the CPU only; the GPU batch is checked in full every step.)
            new_flags[...] = False
            return
        w = {k: v(x) for k, x in self._wound.items()}
        width = self.agent.blade.width_m
        opened |= w["internal_width_m"] >= OPENED_WIDTH_FRACTION * width
        in_cornea, depth = self._tip_in_eye()
        chamber_depth = v(self._chamber_depth)
        chamber_depth[...] = ops.maximum(chamber_depth, depth)
        if self.stage == "low_poly":
            return  # lenient: no technique rules
        limbus = int(Tissue.LIMBUS)
        now = self.technique_rules.violations(
            entry_inside_limbus_m=v(self._entry_inside_limbus),
            limbus_cut=v(t.cut_count)[:, limbus] + v(t.torn_count)[:, limbus],
            opened=opened,
            withdrawn=opened & (v(self.edge_to_eye_distance()) > 0),
            tunnel_length_m=w["tunnel_length_m"],
            external_width_m=w["external_width_m"],
            internal_width_m=w["internal_width_m"],
            blade_width_m=width,
            voxel_size_m=t.grid.voxel_size_m,
            blade_angle_deg=self._blade_angle_deg(),
            tip_in_cornea=in_cornea,
            perforations=w["internal_perforations"],
            chamber_depth_m=chamber_depth,
            torn_area_m2=t.torn_area_of(v(t.torn_count)),
        )
        flags = v(self._flags)
        new_flags[...] = now & ~flags
        flags |= now

    # ---------------------------------------------------------------------------------------------- tissue
    def wound_geometry(self) -> dict[str, torch.Tensor]:
        """The incision's openings and tunnel per env (see :func:`mani_skill_cataract.tissue.wound.wound_geometry`)."""
        if self.tissue is None:
            raise ValueError("wound_geometry needs the tissue model: make the env with a voxel_size_m, not None")
        return wound_geometry(self.tissue)

    def _before_control_step(self):
        if self.tissue is not None:
            self._tcp_before = self.agent.tcp_raw_pose.clone()

    def _after_control_step(self):
        self._pose_cache = {}  # the physics moved the tool
        if self.tissue is not None:
            if self.gpu_sim_enabled:
                self.scene._gpu_fetch_all()  # ManiSkill fetches only after this hook
            self.tissue.step(self._tcp_before, self._tool_state()[0])
            env, ids = (self._array(x) for x in self.tissue.step_removed_arrays())
            self._update_incision(env, ids)
            if self._wound_painter is not None and len(ids):
                self._unpainted.append((torch.as_tensor(env), torch.as_tensor(ids)))

    def get_state_dict(self):
        state = super().get_state_dict()
        if self.tissue is not None:
            state["tissue"] = self.tissue.state_dict()
            # Per-episode task state: the surgeon's target (drawn at reset, which replays skip) and what the
            # incision has done so far.
            state["task"] = dict(
                target_sector=self._target[:, None].clone(),
                flags=self._flags.to(torch.int16),
                opened=self._opened[:, None].to(torch.int16),
                chamber_depth_m=self._chamber_depth[:, None].clone(),
            )
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None):
        tissue, task = state.get("tissue"), state.get("task")
        super().set_state_dict({k: v for k, v in state.items() if k not in ("tissue", "task")}, env_idx)
        self._pose_cache = {}  # the tool moves
        if self.tissue is None or tissue is None:
            return
        idx = slice(None) if env_idx is None else env_idx
        t = self.tissue
        rows = lambda x, dtype: state_rows(x, dtype, self.device)  # noqa: E731
        t.load_state_dict(tissue, env_idx)
        self._new_flags[idx] = 0
        envs = torch.arange(self.num_envs) if env_idx is None else torch.as_tensor(env_idx)
        self._repaint_wound(envs.tolist())
        envs = envs.to(self.device)
        self._forget_wound(envs)
        self._add_wound(*t.removed_pairs(envs))
        self._measure_wound(dict.fromkeys(OPENINGS, envs))
        if task is not None:
            self._target[idx] = rows(task["target_sector"], torch.int64)[:, 0]
            self._flags[idx] = rows(task["flags"], torch.int16).bool()
            self._opened[idx] = rows(task["opened"], torch.int16)[:, 0].bool()
            self._chamber_depth[idx] = (
                torch.as_tensor(task["chamber_depth_m"], device=self.device).reshape(-1).to(torch.float32)
            )

    def reset(self, seed=None, options=None):
        return self._holding_tool_state(super().reset, seed=seed, options=options)

    def step(self, action):
        return self._holding_tool_state(super().step, action)

    def _holding_tool_state(self, call, *args, **kwargs):
        """``call`` with what depends on the tool's pose computed at most once per pose (see :meth:`_per_pose`)."""
        self._hold_tool_state, self._pose_cache = True, {}
        try:
            return call(*args, **kwargs)
        finally:
            self._hold_tool_state, self._pose_cache = False, {}
