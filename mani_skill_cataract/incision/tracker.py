"""What an incision has done so far, per environment: its wound, its technique flags, its target sector.

The env hands an :class:`IncisionTracker` what changed after each tissue step (the removed voxels and a
:class:`ToolReading` of the blade); the tracker never calls back into the env. It keeps the openings' voxels as steps
remove them (measuring a wound then never revisits the whole cut), latches the opening of the chamber, checks the
technique rules (high poly) and hands out the wound's entries of ``info``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from mani_skill_cataract.anatomy import Eye, Tissue
from mani_skill_cataract.anatomy.labels import CORNEA_LAYERS
from mani_skill_cataract.incision.sectors import SectorLayout, angle_about_axis, half_of_sector
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS, TechniqueRules
from mani_skill_cataract.incision.wound import (
    OPENINGS,
    measure_opening,
    measure_openings,
    surface_voxels,
    tunnel_length,
)
from mani_skill_cataract.rotations import quat_to_matrices
from mani_skill_cataract.tissue import TissueModel
from mani_skill_cataract.tissue.arrays import state_rows

OPENED_WIDTH_FRACTION = 0.8  # the internal opening's width, as a fraction of the blade's, that completes the cut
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
# The wound's entries of info: its measures (float32; mm, degrees) and its indices (int64)
WOUND_VALUE_KEYS = (
    "wound_phi_deg",
    "entry_inside_limbus_mm",
    "external_width_mm",
    "internal_width_mm",
    "tunnel_length_mm",
)
WOUND_INDEX_KEYS = ("sector", "half", "perforations")
FLAG_KEYS = tuple(f"technique_{name}" for name in TECHNIQUE_FLAGS)


@dataclass
class ToolReading:
    """The blade at one pose: what the incision's measures, rules and reward read of it.

    ``pose`` (B, 7): the tip's position and wxyz quaternion; ``edge_distance_m`` (B, K): signed distances of points
    along the sharp edge (the tip first) to the eye's outer surface, negative in tissue.
    """

    pose: torch.Tensor
    edge_distance_m: torch.Tensor

    @cached_property
    def edge_to_eye_m(self) -> torch.Tensor:
        """(B,) the sharp edge's signed distance to the eye: positive once all of it is outside."""
        return self.edge_distance_m.amin(1)

    @cached_property
    def rotation(self) -> torch.Tensor:
        """(B, 3, 3) the blade's rotation: its columns the tool's axes in the world, +x the tip's direction, +y across
        the width, +z the face normal."""
        return quat_to_matrices(self.pose[:, 3:7])[:, 0]

    @cached_property
    def blade_angle_deg(self) -> torch.Tensor:
        """(B,) angle between the blade's plane and the iris plane: that of its face normal (+z) to the axis."""
        xy = self.pose[:, 4:6]  # wxyz: x, y
        normal_z = 1 - 2 * (xy * xy).sum(1)  # z component of the tool's +z axis in the world
        return torch.rad2deg(torch.arccos(torch.clamp(normal_z.abs(), max=1.0)))


class IncisionTracker:
    """The incision state of ``tissue.num_envs`` environments of one stage (see the module docstring).

    ``target_sectors``: the sectors a reset draws each env's target from. Tensors are on the tissue's device; the
    info entries it hands out are new tensors at every call.
    """

    def __init__(
        self,
        tissue: TissueModel,
        eye: Eye,
        stage: str,
        blade_width_m: float,
        rules: TechniqueRules,
        layout: SectorLayout,
        target_sectors: tuple[int, ...],
    ):
        self.tissue, self.eye, self.stage = tissue, eye, stage
        self.blade_width_m, self.rules, self.layout = blade_width_m, rules, layout
        B, dev = tissue.num_envs, tissue.device
        self.device = dev
        index = lambda values: torch.tensor([int(x) for x in values], dtype=torch.int64, device=dev)  # noqa: E731
        self._target_choices = index(target_sectors)
        self._wrong_labels = index(WRONG_TISSUES[stage])
        self._cornea_labels = index(CORNEA_LAYERS)
        self._terminal_flags = index(TECHNIQUE_FLAGS.index(f) for f in rules.terminal_flags)
        self._stage_index = torch.full((B,), ("low_poly", "high_poly").index(stage), dtype=torch.int64, device=dev)
        self.target = torch.zeros(B, dtype=torch.int64, device=dev)
        self.flags = torch.zeros(B, len(TECHNIQUE_FLAGS), dtype=torch.bool, device=dev)  # raised so far
        self.new_flags = torch.zeros_like(self.flags)  # raised this step (the reward's penalty)
        self.opened = torch.zeros(B, dtype=torch.bool, device=dev)
        self.chamber_depth_m = torch.zeros(B, dtype=torch.float32, device=dev)  # the tip's deepest, so far
        none = torch.zeros(0, dtype=torch.int64, device=dev)
        self._surface = surface_voxels(tissue, none, none)  # the openings' voxels so far, per opening
        self._wound = measure_openings(tissue.grid, self._surface, B)
        self._centres = {name: self._wound[f"{name}_center_m"].double() for name in OPENINGS}  # the tunnel's ends
        self._refresh_wound_info()

    # ------------------------------------------------------------------------------------------ episodes
    def reset(self, env_idx: torch.Tensor, u: torch.Tensor) -> None:
        """Start ``env_idx``'s incisions afresh (after their tissue was reset); ``u`` (len(env_idx),) uniform draws
        in [0, 1) pick their targets."""
        choices = self._target_choices
        self.target[env_idx] = choices[torch.clamp((u * len(choices)).long(), max=len(choices) - 1)]
        for x in (self.flags, self.opened, self.new_flags):
            x[env_idx] = False
        self.chamber_depth_m[env_idx] = 0.0
        self._rebuild_wound(env_idx)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The per-episode state (num_envs, D): the target (drawn at reset, which replays skip) and what the
        incision has done. The wound is the tissue's: it is measured again from it on load."""
        return dict(
            target_sector=self.target[:, None].clone(),
            flags=self.flags.to(torch.int16),
            opened=self.opened[:, None].to(torch.int16),
            chamber_depth_m=self.chamber_depth_m[:, None].clone(),
        )

    def load_state_dict(self, state: dict | None, env_idx: torch.Tensor | None = None) -> None:
        """Restore ``env_idx``'s (all by default) incisions after their tissue was restored; ``state`` None (a state
        recorded without it) keeps the flags, target and depth as they are."""
        idx = slice(None) if env_idx is None else env_idx
        self.new_flags[idx] = False
        envs = torch.arange(self.tissue.num_envs, device=self.device) if env_idx is None else env_idx
        self._rebuild_wound(torch.as_tensor(envs, device=self.device))
        if state is not None:
            rows = lambda x, dtype: state_rows(x, dtype, self.device)  # noqa: E731
            self.target[idx] = rows(state["target_sector"], torch.int64)[:, 0]
            self.flags[idx] = rows(state["flags"], torch.int16).bool()
            self.opened[idx] = rows(state["opened"], torch.int16)[:, 0].bool()
            self.chamber_depth_m[idx] = (
                torch.as_tensor(state["chamber_depth_m"], device=self.device).reshape(-1).float()
            )

    # ------------------------------------------------------------------------------------------ stepping
    def update(self, env: torch.Tensor, ids: torch.Tensor, tool: ToolReading) -> None:
        """After a tissue step that removed voxels ``(env, ids)``: re-measure the wounds that changed, latch the
        opening, follow the tip's depth and check the technique rules."""
        if len(ids):
            self._measure(self._add_wound(env, ids))
        elif self.device.type == "cpu" and not self.opened.any() and bool((tool.edge_distance_m > 0).all()):
            # Nothing removed and the whole edge outside the eye before any opening: nothing can change. (A host
            # sync, so on the CPU only; a GPU batch is checked in full every step.)
            self.new_flags[...] = False
            return
        w = self._wound
        self.opened |= w["internal_width_m"] >= OPENED_WIDTH_FRACTION * self.blade_width_m
        in_cornea, depth = self._tip_in_eye(tool)
        torch.maximum(self.chamber_depth_m, depth, out=self.chamber_depth_m)
        if self.stage == "low_poly":
            return  # lenient: no technique rules
        t, limbus = self.tissue, int(Tissue.LIMBUS)
        now = self.rules.violations(
            entry_inside_limbus_m=self._entry_inside_limbus,
            limbus_cut=t.cut_count[:, limbus] + t.torn_count[:, limbus],
            opened=self.opened,
            withdrawn=self.opened & (tool.edge_to_eye_m > 0),
            tunnel_length_m=w["tunnel_length_m"],
            external_width_m=w["external_width_m"],
            internal_width_m=w["internal_width_m"],
            blade_width_m=self.blade_width_m,
            voxel_size_m=t.grid.voxel_size_m,
            blade_angle_deg=tool.blade_angle_deg,
            tip_in_cornea=in_cornea,
            perforations=w["internal_perforations"],
            chamber_depth_m=self.chamber_depth_m,
            torn_area_m2=t.torn_area_m2,
        )
        self.new_flags[...] = now & ~self.flags
        self.flags |= now

    # ------------------------------------------------------------------------------------------ predicates
    def wrong_tissue_cut(self) -> torch.Tensor:
        """(B,) bool: a tissue other than the stage's correct ones has been cut or torn."""
        t = self.tissue
        return (t.cut_count + t.torn_count)[:, self._wrong_labels].any(1)

    def cornea_cut_this_step(self) -> torch.Tensor:
        """(B,) bool: the last step's edge cut corneal tissue."""
        return self.tissue.step_cut[:, self._cornea_labels].any(1)

    def terminal_flag_raised(self) -> torch.Tensor:
        """(B,) bool: a flag that ends the episode (``rules.terminal_flags``) has been raised."""
        return self.flags[:, self._terminal_flags].any(1)

    def info(self, tool: ToolReading) -> dict[str, torch.Tensor]:
        """The incision's entries of ``info`` (module docstring of the env), new tensors."""
        t = self.tissue
        out = dict(
            stage=self._stage_index.clone(),
            target_sector=self.target.clone(),
            in_target_sector=self._wound_indices[0] == self.target,
            incision_opened=self.opened.clone(),
            chamber_depth_mm=self.chamber_depth_m * 1e3,
            blade_angle_deg=tool.blade_angle_deg.clone(),
        )
        out.update(zip(WOUND_VALUE_KEYS, self._wound_values.clone().unbind(0)))
        out.update(zip(WOUND_INDEX_KEYS, self._wound_indices.clone().unbind(0)))
        out.update(zip(FLAG_KEYS, self.flags.T.clone().unbind(0)))
        counts = dict(tissue_cut=t.cut_count, tissue_torn=t.torn_count, tissue_cut_step=t.step_cut)
        out.update({k: x.clone() for k, x in counts.items()}, tissue_torn_step=t.step_torn.clone())
        out["tissue_stress_m3"] = t.stress_m3.to(torch.float32)
        out["tissue_indentation_mm"] = (t.indentation_m * 1e3).to(torch.float32)
        out["tissue_torn_area_mm2"] = (t.torn_area_m2 * 1e6).to(torch.float32)
        return out

    # ------------------------------------------------------------------------------------------ the wound
    def _rebuild_wound(self, envs: torch.Tensor) -> None:
        """Collect ``envs``' opening voxels afresh from their tissue (a reset, a restored state) and measure them."""
        for name, (env, ijk) in self._surface.items():
            keep = ~torch.isin(env, envs)
            self._surface[name] = (env[keep], ijk[keep])
        self._add_wound(*self.tissue.removed_pairs(envs))
        self._measure(dict.fromkeys(OPENINGS, envs))

    def _add_wound(self, env: torch.Tensor, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """Collect the opening voxels among removed voxels (env, ids); returns, per opening, the envs it grew in."""
        new = surface_voxels(self.tissue, env, ids)
        for name, (e, ijk) in new.items():
            old_e, old_ijk = self._surface[name]
            self._surface[name] = (torch.cat([old_e, e]), torch.cat([old_ijk, ijk]))
        return {name: e for name, (e, _) in new.items()}

    def _measure(self, grown: dict[str, torch.Tensor]) -> None:
        """Re-measure the openings that changed (opening name -> env indices, repeats allowed) from their voxels; the
        others keep their values. Only the changed ones: the internal opening's perforation count is the dearest
        measure, and the external opening grows for many steps before the chamber is reached."""
        changed = []
        for name, envs in grown.items():
            envs = torch.unique(envs.to(torch.int64))
            if not len(envs):
                continue
            env, ijk = self._surface[name]
            sel = torch.isin(env, envs)
            rows = torch.searchsorted(envs, env[sel])
            for k, x in measure_opening(self.tissue.grid, name, rows, ijk[sel], len(envs)).items():
                if k.endswith("_center_m"):
                    self._centres[name][envs] = x
                    x = x.to(torch.float32)
                self._wound[k][envs] = x
            changed.append(envs)
        if changed:
            envs = torch.unique(torch.cat(changed))
            ends = [self._centres[name][envs] for name in OPENINGS]
            self._wound["tunnel_length_m"][envs] = tunnel_length(*ends)
            self._refresh_wound_info()

    def _refresh_wound_info(self) -> None:
        """The wound's entries of ``info`` (mm, degrees) as two stacked tensors, rebuilt only when a wound changes."""
        w = self._wound
        phi = angle_about_axis(w["external_center_m"])
        sector = self.layout.sector_of(phi)
        # m, NaN without an external opening: the rules read it every step
        radius = torch.linalg.vector_norm(w["external_center_m"][:, :2], dim=-1)
        self._entry_inside_limbus = self.eye.limbus_radius_m.to(torch.float32) - radius
        # Measures of a wound that is not there yet read 0 (sector and half read -1 then), not NaN: NaN != NaN
        # breaks every equality check on info (gymnasium's check_env, replays compared step by step).
        lengths = torch.stack(
            [self._entry_inside_limbus, w["external_width_m"], w["internal_width_m"], w["tunnel_length_m"]]
        )
        self._wound_values = torch.nan_to_num(torch.cat([torch.rad2deg(phi)[None], lengths * 1e3]).float(), nan=0.0)
        self._wound_indices = torch.stack([sector, half_of_sector(sector), w["internal_perforations"].to(torch.int64)])

    def _tip_in_eye(self, tool: ToolReading) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) bool: the tip is in the cornea; (B,) float32 m: its depth below the posterior cornea (0 unless
        inside the anterior chamber)."""
        eye, p = self.eye, tool.pose[:, :3]
        r = torch.linalg.vector_norm(p[:, :2], dim=-1)
        z = p[:, 2].double()
        under = r < eye.limbus_radius_m
        posterior = eye.cornea_posterior_z_m(r)
        in_cornea = under & (z <= eye.cornea_anterior_z_m(r)) & (z >= posterior)
        in_chamber = under & (z < posterior) & (tool.edge_distance_m[:, 0] < 0)  # the edge's first point is the tip
        return in_cornea, torch.where(in_chamber, posterior - z, 0.0).to(torch.float32)
