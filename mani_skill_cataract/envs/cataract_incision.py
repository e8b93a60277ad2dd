"""CataractIncision-v1: the incision phase of cataract surgery with a keratome on a parametric human eye."""

from __future__ import annotations

from typing import Any

import torch
from mani_skill.utils.registration import register_env

from mani_skill_cataract.envs.cataract_scene import CataractSceneEnv
from mani_skill_cataract.incision import SECTOR_NAMES, TECHNIQUE_FLAGS, IncisionTracker, SectorLayout, TechniqueRules
from mani_skill_cataract.incision.guide import IncisionGuide
from mani_skill_cataract.incision.sectors import check_sector, check_sectors
from mani_skill_cataract.incision.tracker import OPENED_WIDTH_FRACTION
from mani_skill_cataract.incision.wound import wound_geometry
from mani_skill_cataract.reward import RewardParams
from mani_skill_cataract.tissue import TissueModel, check_voxel_size
from mani_skill_cataract.tissue.model import check_elastic_limits
from mani_skill_cataract.tissue.store import grid_for_eye

DEFAULT_VOXEL_SIZE_M = 0.05e-3
# The reward's constants, registered as kwargs so that trajectory files record them.
DEFAULT_REWARD = RewardParams().kwargs()


@register_env(
    "CataractIncision-v1", max_episode_steps=200, technique_rules=TechniqueRules().to_dict(), **DEFAULT_REWARD
)
class CataractIncisionEnv(CataractSceneEnv):
    """**Task Description:** cut a complete clear corneal incision (the reference paper's task): enter the cornea
    inside the limbus with the keratome's sharp edge, tunnel through the stroma into the anterior chamber until the
    internal opening is as wide as the blade, and (high poly) withdraw. The scene, cameras, stages, agent and their
    kwargs are :class:`~mani_skill_cataract.envs.cataract_scene.CataractSceneEnv`'s; here a soft voxel tissue model
    (:mod:`mani_skill_cataract.tissue`) is cut each step by the blade's sharp edges, and pressed by its blunt parts,
    which deform it elastically and tear it only past its elastic limit.

    **Randomizations:** the scene's (the tool's start pose; the anatomy with ``randomize_anatomy``), and the target
    sector, drawn per episode from ``target_sector`` (or given: ``reset(options=dict(target_sector=...))``).

    **Success Conditions:** the incision is *opened* (its internal opening at least
    :data:`~mani_skill_cataract.incision.tracker.OPENED_WIDTH_FRACTION` = 80 % of the blade's width: only a path
    through the cornea from outside gets there, so an opened wound is a continuous one) and no wrong tissue is cut or
    torn. High poly also: the blade withdrawn (its edge outside the eye) and no technique flag raised
    (:mod:`mani_skill_cataract.incision.technique`).

    **Failure Conditions:** wrong tissue cut or torn (:data:`~mani_skill_cataract.incision.tracker.WRONG_TISSUES`:
    sclera, vessels, iris, lens capsule, lens, optic nerve; in low poly the limbus too); a terminal flag
    (``technique_rules["terminal_flags"]``); in high poly a gross tear (torn area above
    ``gross_tear_area_mm2``). ``terminated = success | fail``.

    **Reward** (``dense``, the paper's equation; constants :class:`~mani_skill_cataract.reward.RewardParams`):
    ``reward_success`` while successful; ``reward_fail`` on failure; else ``reward_correct`` on a step whose edge
    cuts cornea before the wound is opened; otherwise ``-reward_time_penalty + reward_distance_per_mm * delta_d``,
    ``delta_d`` (mm) the decrease of the tip's distance to the cornea's centroid. High poly: minus
    ``reward_technique_penalty`` per technique flag raised this step. ``normalized_dense`` divides by the largest
    magnitude (:attr:`reward_scale`); ``sparse`` is success minus fail.

    **Reward** (``technique_dense``, not the paper's; ``normalized_technique_dense`` divides it by
    :attr:`reward_scale`): potential-based shaping toward proper technique. The same success, failure, time and
    technique terms, with the paper's two shaping terms (the approach to the cornea's centroid, which leads the tip
    to the central cornea above the lens, and the per-step bonus for cutting cornea anywhere) replaced by
    ``reward_guide_per_mm * (phi_before - phi_now)``, phi the distance (mm) still to go along a textbook incision at
    the blade's heading (:mod:`mani_skill_cataract.incision.guide`). A difference of potentials leaves the optimal
    policies of the task's success and failure terms as they were (Ng et al. 1999).

    Keyword arguments (beyond the scene's):

    - ``voxel_size_m``: edge of the tissue's voxels (default 0.05 mm; the paper used 0.01 mm); the scene without
      tissue is ``CataractScene-v1``. ``elastic_limit_m``: per-tissue overrides (m) of the blunt indentation a
      tissue takes before it tears.
    - ``target_sector``: one sector (index 0-5 or name), a list to draw from per episode, or None (all six);
      ``sector_layout``: ``"symmetric"`` or ``"paper"``; ``observe_target=True`` adds its one-hot (6) to
      ``obs["extra"]["target_sector"]``, the last six numbers of a flat state (:mod:`mani_skill_cataract.incision.sectors`).
    - ``technique_rules``: dict of :class:`~mani_skill_cataract.incision.technique.TechniqueRules` fields;
      ``reward_<term>``: the reward's constants.

    Observations: the scene's extras; with a state obs mode also ``tissue_removed`` (voxels per tissue),
    ``tissue_stress_m3`` (volume the blunt parts displace, per tissue), ``tip_depth_m`` and ``incision_opened``
    (1 once the wound is open: the incision is then withdrawn rather than advanced).

    ``info`` (batched tensors): ``success``, ``fail``, ``stage`` (index into ``STAGES``); ``sector`` and ``half`` of
    the wound (-1 before there is one; its measures read 0 then), ``target_sector``, ``in_target_sector``,
    ``incision_opened``; the wound in mm and degrees (``wound_phi_deg``: clock angle of the external opening's
    centre; ``entry_inside_limbus_mm``; ``external_width_mm``, ``internal_width_mm``, ``tunnel_length_mm``;
    ``chamber_depth_mm``: the tip's deepest below the posterior cornea so far; ``perforations``;
    ``blade_angle_deg``: blade plane to iris plane now); ``technique_<flag>`` (raised so far; all False in low
    poly); per tissue label (columns indexed by :class:`~mani_skill_cataract.anatomy.Tissue`) ``tissue_cut``,
    ``tissue_torn`` (voxels, cumulative), ``tissue_cut_step``, ``tissue_torn_step`` (this step),
    ``tissue_stress_m3`` and ``tissue_indentation_mm`` (now); ``tissue_torn_area_mm2`` (so far). The cut and the
    incision's state are part of the env state (``get_state_dict()["tissue"]``, ``["task"]``).
    """

    SUPPORTED_REWARD_MODES = [
        "dense",
        "normalized_dense",
        "sparse",
        "none",
        "technique_dense",
        "normalized_technique_dense",
    ]
    tissue: TissueModel
    incision: IncisionTracker

    def __init__(
        self,
        *,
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
        reward_guide_per_mm: float = DEFAULT_REWARD["reward_guide_per_mm"],
        **kwargs: Any,
    ):
        if voxel_size_m is None:
            raise ValueError(
                "voxel_size_m=None is not accepted: CataractIncision-v1 measures success and reward on its tissue; "
                "give a voxel size in metres (default 0.05e-3), or make 'CataractScene-v1' for the scene alone"
            )
        self.voxel_size_m = check_voxel_size(voxel_size_m)
        self.elastic_limit_m = check_elastic_limits(elastic_limit_m)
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
            guide_per_mm=reward_guide_per_mm,
        )
        super().__init__(**kwargs)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        params = self.eye.params
        if len(set(params)) > 1:
            raise ValueError(
                "randomize_anatomy with num_envs > 1 is not accepted here: parallel envs share one voxel grid; "
                "use one env per process, or 'CataractScene-v1' (no tissue) for parallel random eyes"
            )
        grid = grid_for_eye(params[0], self.voxel_size_m, device=self.device, cache=not self.randomize_anatomy)
        self.tissue = TissueModel(grid, self.agent.blade, self.num_envs, self.device, self.elastic_limit_m)
        self.incision = IncisionTracker(
            self.tissue,
            self.eye,
            self.stage,
            self.agent.blade.width_m,
            self.technique_rules,
            self.sector_layout,
            self.target_sectors,
        )
        self.eye_scene.build_wound(self.tissue, drawn=self._makes_images and self._render_device is not None)
        reach_m = -self.agent.blade.shoulder_x_m * OPENED_WIDTH_FRACTION
        self.guide = IncisionGuide(self.eye, self.technique_rules, reach_m, angle_term=self.stage == "high_poly")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        target = options.get("target_sector")  # reset(options=dict(target_sector=...)): this episode's
        target = None if target is None else check_sector(target)  # checked before anything is reset
        draws = self._episode_draws(env_idx)
        self._place_tool(env_idx, draws)
        self.tissue.reset(env_idx)
        self.incision.reset(env_idx, draws[:, 6])
        if target is not None:
            self.incision.target[env_idx] = target
        self.eye_scene.initialize(env_idx)

    def _get_obs_extra(self, info: dict):
        extra = super()._get_obs_extra(info)
        if self.obs_mode_struct.use_state:
            # A compact summary, never the grid: voxels removed and stress per tissue, and how deep the tip is.
            t = self.tissue
            extra["tissue_removed"] = (t.cut_count + t.torn_count).float()
            extra["tissue_stress_m3"] = t.stress_m3.float()
            extra["tip_depth_m"] = (
                -self.tool_reading().edge_distance_m[:, :1].float()
            )  # the edge's first point: the tip
            # Latched when the internal opening reaches full width: before it the incision goes on, after it the
            # blade comes out. The same blade pose at the deepest point means either, so a policy needs this bit.
            extra["incision_opened"] = self.incision.opened[:, None].float()
        if self.observe_target:  # last: a flat state ends in these six numbers, which a discriminator may leave out
            extra["target_sector"] = torch.nn.functional.one_hot(self.incision.target, len(SECTOR_NAMES)).float()
        return extra

    # ---------------------------------------------------------------------------------------------- task
    def evaluate(self) -> dict:
        incision, tool = self.incision, self.tool_reading()
        wrong = incision.wrong_tissue_cut()
        fail = wrong | incision.terminal_flag_raised()
        if self.stage == "low_poly":  # lenient: the chamber opened through the cornea alone
            success = incision.opened & ~wrong
        else:  # the incision's last step too (the blade withdrawn), by the book, and no gross tear
            withdrawn = tool.edge_to_eye_m > 0
            success = incision.opened & withdrawn & ~wrong & ~incision.flags.any(1)
            fail = fail | self.technique_rules.gross_tear(self.tissue.torn_area_m2)
        return dict(success=success, fail=fail, **incision.info(tool))

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        p, incision = self.reward_params, self.incision
        # Shaping: a time penalty, and progress of the tip toward the cornea's centroid (mm this step).
        centre = self.eye.cornea_center_m
        before, now = self._tcp_before[:, :3], self.tool_reading().pose[:, :3]
        delta_d_mm = 1e3 * (
            torch.linalg.vector_norm(before - centre, dim=-1) - torch.linalg.vector_norm(now - centre, dim=-1)
        )
        reward = -p.time_penalty + p.distance_per_mm * delta_d_mm
        # Cutting: the edge in the cornea, before the wound is opened.
        reward = torch.where(incision.cornea_cut_this_step() & ~incision.opened, p.correct, reward)
        # The end: failure, success.
        reward = torch.where(info["fail"], p.fail, reward)
        reward = torch.where(info["success"], p.success, reward)
        if self.stage == "high_poly":  # technique: a penalty per flag raised this step
            reward = reward - p.technique_penalty * incision.new_flags.sum(1)
        return reward.float()

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / self.reward_scale

    def _distance_to_go_m(self) -> torch.Tensor:
        return self.guide.distance_to_go_m(self.tool_reading(), self.incision.opened, self.tissue.torn_area_m2)

    def compute_technique_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        p = self.reward_params
        # Shaping: a time penalty, and the potential's decrease (mm along the guide this step).
        progress_mm = 1e3 * (self._guide_before - self._distance_to_go_m())
        reward = -p.time_penalty + p.guide_per_mm * progress_mm
        # The end and technique, as in the paper's reward.
        reward = torch.where(info["fail"], p.fail, reward)
        reward = torch.where(info["success"], p.success, reward)
        if self.stage == "high_poly":
            reward = reward - p.technique_penalty * self.incision.new_flags.sum(1)
        return reward.float()

    def get_reward(self, obs: Any, action: torch.Tensor, info: dict):
        if self.reward_mode == "technique_dense":
            return self.compute_technique_dense_reward(obs, action, info)
        if self.reward_mode == "normalized_technique_dense":
            return self.compute_technique_dense_reward(obs, action, info) / self.reward_scale
        return super().get_reward(obs, action, info)

    @property
    def reward_scale(self) -> float:
        """The largest magnitude a dense reward step can take: ``normalized_dense`` divides by it."""
        # The tip moves at most one step's translation (per axis) per step; rotations turn about the tip.
        flags = len(TECHNIQUE_FLAGS) if self.stage == "high_poly" else 0
        return self.reward_params.scale(flags, self.agent.MAX_STEP_TRANSLATION_M * 1e3)

    def wound_geometry(self) -> dict[str, torch.Tensor]:
        """The incision's openings and tunnel per env (see :func:`mani_skill_cataract.incision.wound.wound_geometry`)."""
        return wound_geometry(self.tissue)

    # ---------------------------------------------------------------------------------------------- stepping
    def _before_control_step(self):
        self._tcp_before = self.agent.tcp_raw_pose.clone()
        if self.reward_mode.endswith("technique_dense"):  # the potential only where the reward reads it
            self._guide_before = self._distance_to_go_m()

    def _after_control_step(self):
        super()._after_control_step()
        if self.gpu_sim_enabled:
            self.scene._gpu_fetch_all()  # ManiSkill fetches only after this hook
        tool = self.tool_reading()
        self.tissue.step(self._tcp_before, tool.pose)
        env, ids = self.tissue.step_removed()
        self.incision.update(env, ids, tool)
        self.eye_scene.queue_wound(env, ids)

    def get_state_dict(self):
        return dict(super().get_state_dict(), tissue=self.tissue.state_dict(), task=self.incision.state_dict())

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None):
        state = dict(state)
        tissue, task = state.pop("tissue", None), state.pop("task", None)
        super().set_state_dict(state, env_idx)
        if tissue is None:  # a state of the scene alone: the cut stays as it is
            return
        self.tissue.load_state_dict(tissue, env_idx)
        self.incision.load_state_dict(task, env_idx)
        envs = torch.arange(self.num_envs) if env_idx is None else torch.as_tensor(env_idx).cpu()
        self.eye_scene.initialize(envs)


# One id per stage of the curriculum, with the same observation and action spaces (6-number pd_ee_delta_pose; the
# low-poly stage holds the rotation part): ManiSkill's own baselines, which take only an env id, train each stage.
register_env(
    "CataractIncisionLowPoly-v1",
    max_episode_steps=200,
    stage="low_poly",
    control_mode="pd_ee_delta_pose",
    hold_rotation=True,
    technique_rules=TechniqueRules().to_dict(),
    **DEFAULT_REWARD,
)(CataractIncisionEnv)
register_env(
    "CataractIncisionHighPoly-v1",
    max_episode_steps=200,
    stage="high_poly",
    control_mode="pd_ee_delta_pose",
    technique_rules=TechniqueRules().to_dict(),
    **DEFAULT_REWARD,
)(CataractIncisionEnv)
