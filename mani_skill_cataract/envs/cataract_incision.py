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
  ``None`` switches the model off). ``tear_threshold_m3``: per-tissue overrides of the tearing thresholds.

Tissue (see :mod:`mani_skill_cataract.tissue`): each step the blade's sharp edges cut the voxels they sweep and
its blunt parts press on intact tissue, tearing it past a threshold. ``info`` holds, per tissue label (columns
indexed by :class:`~mani_skill_cataract.anatomy.Tissue`), ``tissue_cut`` and ``tissue_torn`` (voxels, cumulative),
``tissue_cut_step`` and ``tissue_torn_step`` (this step) and ``tissue_stress_m3`` (blade volume pressing on
intact tissue now). The cut state is part of the env state (``get_state_dict()["tissue"]``).

Observation extras (``obs["extra"]``): ``tcp_pose`` (7: position, wxyz quaternion of the blade tip) and
``edge_to_eye_distance_m`` (1, metres: signed distance from the blade's sharp edge to the eye's outer surface,
negative once the edge is in tissue; the paper's proximity input).

Only reward mode ``"none"`` exists until the task's semantics (reward, success, failure) are defined.
"""
from __future__ import annotations

import math
from typing import Any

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
from mani_skill_cataract.anatomy.meshes import APPEARANCE, DRAPE_HEIGHT_M, GLASS_APPEARANCE, RENDER_MESH, RENDERED_PARTS, STAGES
from mani_skill_cataract.paths import EYE_ASSET_DIR
from mani_skill_cataract.rendering import select_render_backend
from mani_skill_cataract.tissue import TissueModel, check_voxel_size
from mani_skill_cataract.tissue.store import grid_for_eye, wound_tile_dir
from mani_skill_cataract.tissue.visual import TEXELS_PER_TILE, TILES, WoundPainter
from mani_skill_cataract.tissue.wound import wound_geometry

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


def _needs_rendering(obs_mode: str | None) -> bool:
    """Whether an obs mode asks for camera data (ManiSkill's default obs mode is "state")."""
    if obs_mode is None:
        return False
    return any(k in obs_mode for k in ("rgb", "depth", "segmentation", "pointcloud", "sensor_data", "normal", "albedo", "position"))


@register_env("CataractIncision-v1", max_episode_steps=200)
class CataractIncisionEnv(BaseEnv):
    """Cataract-surgery incision with a keratome (see the module docstring for arguments and frames)."""

    SUPPORTED_ROBOTS = ["keratome", "keratome_2.4mm", "keratome_2.2mm"]
    SUPPORTED_REWARD_MODES = ["none"]
    agent: Keratome

    def __init__(
        self,
        *args,
        stage: str = "high_poly",
        blade_width_mm: float | None = None,
        eye_params: dict[str, Any] | None = None,
        randomize_anatomy: bool = False,
        voxel_size_m: float | None = DEFAULT_VOXEL_SIZE_M,
        tear_threshold_m3: dict | None = None,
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
        self.tear_threshold_m3 = {Tissue[k] if isinstance(k, str) else Tissue(k): float(v) for k, v in (tear_threshold_m3 or {}).items()}
        self.tissue: TissueModel | None = None
        # Cameras aim a little below the apex, at the limbus's height, so cornea and limbus sit mid-frame.
        self._view_target = np.array([0.0, 0.0, float(Eye([self.default_eye_params]).apex_m[0, 2]) - 1.5e-3])
        render_backend = select_render_backend(render_backend)
        obs_mode = kwargs.get("obs_mode") or (args[1] if len(args) > 1 else None)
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
        # The tool is position driven and nothing collides: gravity only biases the drives.
        return SimConfig(sim_freq=100, control_freq=20, scene_config=SceneConfig(gravity=np.zeros(3)))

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
            return sapien_utils.look_at(target + d * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), target)
        if view == "human":
            e, a = math.radians(40.0), math.radians(-60.0)
            return sapien_utils.look_at(target + 1.2 * d * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), target)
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
        return CameraConfig("render_camera", self._camera_pose("human"), 512, 512, CAMERA_FOV_RAD, 0.005, 0.5, shader_pack="default")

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
                EyeParams.sample(np.random.default_rng(int(self._batched_episode_rng[i].randint(2**31))), fixed=self.eye_overrides)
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
                actors = [self._build_part(part, mesh_dir(p, self.stage), materials[part], i) for i, p in enumerate(params)]
                self.eye_parts[part] = Actor.merge(actors, name=part)
        self.drape = self._build_drape()
        if self.voxel_size_m is not None:
            if not shared:
                raise ValueError(
                    "randomize_anatomy with num_envs > 1 needs voxel_size_m=None: parallel envs share one voxel grid"
                )
            grid = grid_for_eye(params[0], self.voxel_size_m, device=self.device, cache=not self.randomize_anatomy)
            self.tissue = TissueModel(grid, self.agent.blade, self.num_envs, self.device, self.tear_threshold_m3)
            if self._render_device is not None:
                self._build_wound_tiles(params[0], grid)
        if self.render_mode is not None and not self.gpu_sim_enabled:
            # Hidden from the sensors (their shader cannot blend); shown to people. On the GPU, ManiSkill hides
            # actors by moving them (with GPU round trips every capture), so the human view matches the sensors there.
            glass = sapien.render.RenderMaterial(
                base_color=list(GLASS_APPEARANCE["base_color"]), roughness=GLASS_APPEARANCE["roughness"], metallic=0.0
            )
            builder = self.scene.create_actor_builder()
            builder.add_visual_from_file(str(mesh_dir(params[0], self.stage) / "render" / "cornea_glass.glb"), material=glass)
            builder.initial_pose = sapien.Pose()
            glass_actor = builder.build_kinematic(name="cornea_glass")  # hide_visual needs a body
            self.scene.remove_from_state_dict_registry(glass_actor)  # a view aid, not state: same state either way
            self._hidden_objects.append(glass_actor)

    def _build_wound_tiles(self, params: EyeParams, grid) -> None:
        """Per sub-scene, the textured tiles that show the wound (see :mod:`mani_skill_cataract.tissue.visual`)."""
        folder = wound_tile_dir(params, grid)
        self._wound_painter = WoundPainter(grid, self.num_envs)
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

    def _repaint_wound(self, envs) -> None:
        """Repaint environments from their whole cut state (after a reset or a state restore)."""
        if self.tissue is None or self._render_device is None:
            return
        for env in envs:
            held = self._wound_painter.painted_tiles(env)
            self._wound_painter.clear(env)
            self._refresh_wound(env, held | self._wound_painter.paint(env, self.tissue.removed_ids(env)))

    def _materials(self) -> dict[str, sapien.render.RenderMaterial]:
        out = {}
        for part, look in APPEARANCE.items():
            mat = sapien.render.RenderMaterial(base_color=list(look["base_color"]), roughness=look["roughness"], metallic=look["metallic"])
            if self.stage == "high_poly" and look["texture"]:
                # Mipmaps: a 1024-texel texture drawn over ~100 pixels would otherwise alias and thrash caches.
                mat.base_color_texture = sapien.render.RenderTexture2D(str(EYE_ASSET_DIR / "textures" / look["texture"]), mipmap_levels=6)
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
            radius=0.06, half_length=0.0005,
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
        b = len(env_idx)
        dev = self.device
        u = lambda lo, hi: lo + (hi - lo) * torch.rand(b, device=dev)  # noqa: E731
        r = START_RADIUS_M * torch.sqrt(torch.rand(b, device=dev))
        phi = u(-math.pi, math.pi)
        apex_z = self.eye.apex_m[env_idx, 2]
        qpos = torch.stack(
            [
                r * torch.cos(phi),
                r * torch.sin(phi),
                apex_z + u(*START_HEIGHT_ABOVE_APEX_M),
                u(-math.pi, math.pi),
                u(*START_PITCH_RAD),
                u(-START_ROLL_RAD, START_ROLL_RAD),
            ],
            dim=1,
        )
        self.agent.reset(qpos)
        if self.tissue is not None:
            self.tissue.reset(env_idx)
            self._repaint_wound(env_idx.tolist())

    def _get_obs_extra(self, info: dict):
        extra = dict(tcp_pose=self.agent.tcp_pose.raw_pose, edge_to_eye_distance_m=self.edge_to_eye_distance()[:, None])
        if self.tissue is not None and self.obs_mode_struct.use_state:
            # A compact summary, never the grid: voxels removed and stress per tissue, and how deep the tip is.
            extra.update(
                tissue_removed=(self.tissue.cut_count + self.tissue.torn_count).to(torch.float32),
                tissue_stress_m3=self.tissue.stress_m3.to(torch.float32),
                tip_depth_m=-self.eye.surface_distance_m(self.agent.tcp_pose.p[:, None])[:, :1].to(torch.float32),
            )
        return extra

    def edge_to_eye_distance(self) -> torch.Tensor:
        """(B,) signed distance (m) from the blade's sharp edge to the eye's outer surface."""
        pts = self.agent.sharp_edge_points_world(EDGE_SAMPLES_PER_EDGE)
        return self.eye.surface_distance_m(pts).min(dim=1).values

    def evaluate(self) -> dict:
        if self.tissue is None:
            return dict()
        t = self.tissue
        return dict(
            tissue_cut=t.cut_count.clone(), tissue_torn=t.torn_count.clone(), tissue_cut_step=t.step_cut.clone(),
            tissue_torn_step=t.step_torn.clone(), tissue_stress_m3=t.stress_m3.to(torch.float32),
        )

    # ---------------------------------------------------------------------------------------------- tissue
    def wound_geometry(self) -> dict[str, torch.Tensor]:
        """The incision's openings and tunnel per env (see :func:`mani_skill_cataract.tissue.wound.wound_geometry`)."""
        if self.tissue is None:
            raise ValueError("wound_geometry needs the tissue model: make the env with a voxel_size_m, not None")
        return wound_geometry(self.tissue)

    def _before_control_step(self):
        if self.tissue is not None:
            self._tcp_before = self.agent.tcp_pose.raw_pose.clone()

    def _after_control_step(self):
        if self.tissue is not None:
            if self.gpu_sim_enabled:
                self.scene._gpu_fetch_all()  # ManiSkill fetches only after this hook
            self.tissue.step(self._tcp_before, self.agent.tcp_pose.raw_pose)
            if self._render_device is not None:
                env, ids = self.tissue.step_removed()
                for e in torch.unique(env).tolist():
                    self._refresh_wound(e, self._wound_painter.paint(e, ids[env == e]))

    def get_state_dict(self):
        # Without dynamic actors ManiSkill returns an empty "actors" group, which trajectory files drop (and
        # replay then misses): leave it out.
        state = {k: v for k, v in super().get_state_dict().items() if not (isinstance(v, dict) and not v)}
        if self.tissue is not None:
            t = self.tissue
            # int16 halves of the bit words: exact in the float32 of get_state()'s flat vector.
            state["tissue"] = dict(removed=t.removed.clone().view(torch.int16), cut=t.cut_count.clone(), torn=t.torn_count.clone())
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None):
        tissue = state.get("tissue")
        super().set_state_dict({k: v for k, v in state.items() if k != "tissue"}, env_idx)
        if self.tissue is None or tissue is None:
            return
        idx = slice(None) if env_idx is None else env_idx
        t = self.tissue

        def rows(x, dtype):
            x = torch.as_tensor(x, device=self.device)
            x = x[None] if x.dim() == 1 else x  # replay passes one env's state unbatched
            return torch.round(x.to(torch.float64)).to(dtype) if x.is_floating_point() else x.to(dtype)

        t.removed[idx] = rows(tissue["removed"], torch.int16).view(torch.int32)
        t.cut_count[idx] = rows(tissue["cut"], torch.int64)
        t.torn_count[idx] = rows(tissue["torn"], torch.int64)
        for x in (t.step_cut, t.step_torn, t.stress_m3):
            x[idx] = 0
        self._repaint_wound(range(self.num_envs) if env_idx is None else torch.as_tensor(env_idx).tolist())

    def set_state(self, state, env_idx: torch.Tensor | None = None):
        """Set the state from get_state()'s flat vector, tissue included.

        ManiSkill's own version only reads actors and articulations (and fails in a scene without dynamic
        actors, like this one); this one unflattens along the layout of the state dict itself.
        """
        state = torch.as_tensor(state, device=self.device)
        state = state[None] if state.dim() == 1 else state
        start = 0

        def unflatten(template: dict) -> dict:
            nonlocal start
            out = {}
            for key, value in template.items():
                if isinstance(value, dict):
                    out[key] = unflatten(value)
                else:
                    size = value.shape[-1]
                    out[key] = state[:, start : start + size]
                    start += size
            return out

        state_dict = unflatten(self._init_raw_state)
        if start != state.shape[-1]:
            raise ValueError(f"state has {state.shape[-1]} values per env; this env's state has {start}")
        self.set_state_dict(state_dict, env_idx)

    def step(self, action):
        if action is not None and not isinstance(action, dict):
            values = torch.as_tensor(action)
            if values.is_floating_point() and not torch.isfinite(values).all():
                raise ValueError(f"action contains NaN or infinite values: {action}")
        return super().step(action)
