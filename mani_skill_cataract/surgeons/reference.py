"""The scripted reference surgeon: a uniplanar clear-corneal incision through the env's public action interface.

It acts only through ``env.step(action)`` in control mode ``pd_ee_delta_pose`` and reads the env's state to plan
(the tip pose, the eye's analytic geometry, the blade's dimensions, the target sector and the technique rules), as
ManiSkill's scripted motion-planning solutions do. One plan per episode, made at the first
:meth:`ReferenceSurgeon.act` after a reset:

- azimuth: the centre of the target sector (the env's drawn ``target_sector`` unless the params name one, in the
  env's own :class:`~mani_skill_cataract.incision.sectors.SectorLayout`), jittered (seeded) within the sector's middle half;
- incision frame: the tip points radially inward at that azimuth (toward the optical axis), tilted tip-UP by
  the blade angle from the iris plane, the blade's face otherwise level (no roll);
- blade angle: the one whose straight path gives the requested tunnel length, found by bisection over the path's
  crossings of the analytic anterior and posterior corneal surfaces (or given explicitly);
- depth: the tip advances until both shoulders (the full-width cross section) are a margin past the posterior
  corneal surface, so the internal opening is the blade's full width;
- check: every sample of the blade, along the whole straight path, is labelled with the repo's tissue labels;
  a path that would touch anything but cornea and aqueous, or re-enter the cornea from the chamber (a second
  perforation), is flattened a degree at a time (not below the technique rules' smallest blade angle) until it
  does not.

The analytic tunnel length is measured between the openings' predicted centres (mean crossings across the blade's
width); the env's voxel measurement comes out about 0.1 mm shorter, well inside the rules' 1.5-2.5 mm.

Phases (per env): ``approach`` (travel to a pose ``clearance`` above the pre-entry pose while turning, always
tip-down, to the incision azimuth: the tool's body stays above its tip, so nothing of it can touch the eye),
``descend`` (straight down to the pre-entry pose while pitching tip-up about the horizontal axis across the
radius: the body swings outward, over the sclera, which falls away faster than the blade), ``insert`` (touch
down, tunnel and enter the chamber: one straight advance along the blade's axis, with no turn once in tissue),
``withdraw`` (back along the same line to the pre-entry pose, outside the eye) and ``hold`` (zero action). In
the low-poly stage the env ends the episode (success) when the wound opens, during ``insert``; in the high-poly
stage when the blade is back out of the eye, during ``withdraw``.

The surgeon is closed-loop: every step it reads the tool's pose and aims at the next point of its plan, so a
disturbance (a hand's tremor, noise on its actions) is corrected on the next step rather than carried along.
A phase ends when its goal is reached within :data:`ARRIVAL_TOLERANCE_M` and :data:`ARRIVAL_TOLERANCE_RAD` (or
three standard deviations of its own tremor, if larger); the
straight-line phases correct any drift off their line on every step. ``tremor_m`` / ``tremor_rad`` give it a hand
tremor of its own: a zero-mean displacement of the tool from its plan, drawn afresh every step (seeded), while the
edge is in the eye or, with ``tremor_everywhere``, in every phase.

Defects, for tests and for demonstrations of bad technique, are parameters of the same surgeon (see
:data:`BAD_INCISIONS`).

Success rate: ``python -m mani_skill_cataract.surgeons --episodes-per-sector 20 --stages low_poly
high_poly [--randomize-anatomy] [--blade-width-mm 2.75]`` prints a sector x stage table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle, quaternion_to_matrix

from mani_skill_cataract.agents.keratome.blade import BladeGeometry
from mani_skill_cataract.anatomy.geometry import EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.labels import CORNEA_LAYERS, Tissue, tissue_at
from mani_skill_cataract.incision.sectors import SectorLayout, check_sector
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS, TechniqueRules
from mani_skill_cataract.rotations import euler_zyx_to_matrix

CONTROL_MODE = "pd_ee_delta_pose"  # the surgeon's own actions
# The modes it drives an env in: its own, or the joint targets those actions set (how demonstrations are recorded).
CONTROL_MODES = (CONTROL_MODE, "pd_joint_pos")
ENV_ID = "CataractIncision-v1"

APPROACH, DESCEND, INSERT, WITHDRAW, HOLD, PRESS, RELEASE = range(7)
PHASE_NAMES = ("approach", "descend", "insert", "withdraw", "hold", "press", "release")

# Planner resolution: path samples along the blade axis and across the blade, and the angle bracket searched.
_S_STEP_M = 0.02e-3
_LATERAL_LINES = 15
_ANGLE_BRACKET_RAD = (math.radians(5.0), math.radians(40.0))
_ANGLE_BISECTIONS = 20
_CHECK_STEP_M = 0.05e-3
_CHECK_SPACING_M = 0.1e-3
# What the blade may touch: cutting the limbus raises entry_too_posterior (high poly) or fails (low poly).
_ALLOWED = (int(Tissue.AIR), int(Tissue.AQUEOUS), *(int(t) for t in CORNEA_LAYERS))
# A phase's goal counts as reached this near (a trembling hand never lands on a point exactly; in the air and on
# the incision's line, where every step corrects again, this is precision enough).
ARRIVAL_TOLERANCE_M = 0.05e-3
ARRIVAL_TOLERANCE_RAD = math.radians(0.5)
_CORNEA = tuple(int(t) for t in CORNEA_LAYERS)


@dataclass(frozen=True)
class SurgeonParams:
    """What the reference surgeon does (SI units).

    Attributes:
        sector: the sector to cut in (index 0-5 or name, see :mod:`mani_skill_cataract.incision.sectors`); None: the env's
            drawn target sector (``info["target_sector"]``), per env.
        layout: the sector layout ``sector`` refers to; None: the env's own ``sector_layout``.
        target_phi_rad: an explicit azimuth (rad, 0 = temporal, +x) instead of a sector's centre; no jitter.
        jitter_fraction: the entry azimuth is drawn uniformly within this fraction of the sector's half-width
            about its centre (seeded), so the wound stays well inside the sector.
        seed: seed of that jitter (:meth:`ReferenceSurgeon.reset` mixes in the reset seed).
        tunnel_length_m: stromal tunnel between the openings' centres that the blade angle is chosen for.
        blade_angle_rad: tip-up angle of the blade from the iris plane; None: chosen for ``tunnel_length_m``.
            Negative values point the tip down (a defect).
        entry_offset_m: how far inside the limbus's front edge (``r_l``) the tip meets the corneal surface;
            negative enters on the limbus (a defect).
        speed: fraction of the per-step limits (0.2 mm per axis, 2 deg) used.
        tissue_speed: the fraction used while the blade advances in or withdraws from the eye (the incision's
            straight line); None: ``speed``. A careful hand slows there.
        pause_steps: steps held still at each phase change of the approach and the incision (above the entry,
            at the entry, at the deepest point): a hand that stops to look before it goes on.
        approach_side_m: the approach ends this far to the side of the entry's line (along the blade's width,
            positive to the tool's left, its +y), then descends obliquely onto it: the side the hand comes from.
        chamber_margin_m: how far (vertically) every point of the sharp edges, the shoulders last, goes below
            the posterior corneal surface before the blade is withdrawn.
        overshoot_m: extra advance along the axis past that (a defect when large: too deep).
        standoff_m: distance along the axis from the pre-entry pose to the entry point.
        clearance_m: the approach travels this far above the corneal apex (or the pre-entry pose, if higher).
        withdraw_yaw_rad: turn of the blade in its own plane spread over the withdrawal (a defect: widens the
            wound).
        tunnel_roll_rad: twist of the blade about its own axis at the deepest point, held on the way out (a defect:
            its sides press into the tunnel's roof and floor and tear them).
        tremor_m: standard deviation per axis (m) of the hand's tremor: the tool's displacement from the plan, drawn
            afresh (seeded) every step.
        tremor_rad: standard deviation per axis (rad) of the tremor's rotation about the tip.
        tremor_everywhere: tremble in every phase; otherwise only while the sharp edge is in the eye.
        blunt_push_m: if > 0, instead of incising, press the blade's flat face this far into the cornea at the
            entry point and lift it off again (a defect: tears, cuts nothing).
    """

    sector: int | str | None = None
    layout: SectorLayout | None = None
    target_phi_rad: float | None = None
    jitter_fraction: float = 0.5
    seed: int = 0
    tunnel_length_m: float = 1.85e-3
    blade_angle_rad: float | None = None
    entry_offset_m: float = 0.15e-3
    speed: float = 1.0
    tissue_speed: float | None = None
    pause_steps: int = 0
    approach_side_m: float = 0.0
    chamber_margin_m: float = 0.1e-3
    overshoot_m: float = 0.0
    standoff_m: float = 0.8e-3
    clearance_m: float = 1.0e-3
    withdraw_yaw_rad: float = 0.0
    tunnel_roll_rad: float = 0.0
    blunt_push_m: float = 0.0
    tremor_m: float = 0.0
    tremor_rad: float = 0.0
    tremor_everywhere: bool = False

    def __post_init__(self):
        if self.sector is not None:
            object.__setattr__(self, "sector", check_sector(self.sector))
        for name in ("speed", "tissue_speed"):
            v = getattr(self, name)
            if v is not None and not 0.0 < v <= 1.0:
                raise ValueError(f"{name}={v} is not accepted: a fraction of the per-step limits in (0, 1]")
        if self.pause_steps < 0:
            raise ValueError(f"pause_steps={self.pause_steps} is not accepted: a count of steps >= 0")

    @classmethod
    def for_sector(cls, sector: int | str, layout: SectorLayout | None = None, **kwargs) -> "SurgeonParams":
        """Params aiming at ``sector`` (index or name) of ``layout`` (None: the env's own layout)."""
        return cls(sector=check_sector(sector), layout=layout, **kwargs)


# Bad technique, each a change of the reference parameters, with the defect it produces (tests check each).
BAD_INCISIONS: dict[str, dict] = {
    # Entry 0.6 mm outside r_l: the edges cut limbus (and sclera/vessels): entry_too_posterior, or a failure
    # where wrong tissue is cut (the limbus itself in the low-poly stage).
    "too_posterior": dict(entry_offset_m=-0.6e-3),
    # Entry 2.2 mm inside r_l: encroaches on the optical zone (external centre more than 1.5 mm inside r_l).
    # Tip-down 15 deg: from there no tip-up path reaches the chamber (the posterior cornea is flatter than it).
    "too_central": dict(entry_offset_m=2.2e-3, blade_angle_rad=-math.radians(15.0)),
    # Blade held flat to the iris plane: a short tunnel (< 1.5 mm) and a plane angle under 10 deg.
    "too_flat": dict(blade_angle_rad=0.0),
    # Tip-down entry pushed 2.5 mm on: the tip dives more than 1.5 mm into the chamber, toward the iris.
    "too_deep": dict(blade_angle_rad=-math.radians(20.0), overshoot_m=2.5e-3),
    # A 20 deg turn in the blade's plane on the way out: the edges widen the external opening by ~0.7 mm, past
    # the rules' 0.3 mm plus the voxel allowance (12 deg widens it by ~0.4 mm: within the allowance).
    "tilted_withdrawal": dict(withdraw_yaw_rad=math.radians(20.0)),
    # The flat face, laid parallel to the cornea 2.8 mm inside r_l, pressed 0.4 mm into it along its normal (past
    # the cornea's elastic limit, 0.26 mm): tissue torn over most of the face, nothing cut.
    "blunt_push": dict(blunt_push_m=0.4e-3, entry_offset_m=2.8e-3),
    # A 15 deg twist about the blade's axis deep in the tunnel: its sides press 0.36 mm into the roof and floor.
    "twisted_in_tunnel": dict(tunnel_roll_rad=math.radians(15.0)),
}


# ----------------------------------------------------------------------------------------------------------- #
# Planning (batched torch, float64, CPU)
# ----------------------------------------------------------------------------------------------------------- #
@dataclass
class IncisionPlan:
    """Per-env plan (tensors with a leading env dimension; metres, radians, world frame)."""

    phi: torch.Tensor  # (B,) azimuth of the entry
    blade_angle: torch.Tensor  # (B,) tip-up angle from the iris plane
    entry: torch.Tensor  # (B, 3) where the tip meets the outer surface
    rot: torch.Tensor  # (B, 3, 3) tool rotation during the incision
    axis: torch.Tensor  # (B, 3) the blade's +x: the path's direction
    pre_entry: torch.Tensor  # (B, 3) tip at the start of the straight path (outside the eye)
    high: torch.Tensor  # (B, 3) tip at the end of the approach, above the pre-entry pose
    rot_high: torch.Tensor  # (B, 3, 3) tool rotation at the end of the approach (tip-down, incision azimuth)
    s_goal: torch.Tensor  # (B,) deepest tip advance along the axis, from the entry point
    predicted_tunnel: torch.Tensor  # (B,) tunnel between the predicted openings' centres
    predicted_external: torch.Tensor  # (B, 3) predicted external opening centre
    max_tip_depth: torch.Tensor  # (B,) deepest the tip goes below the posterior cornea (or the inner wall)
    path_clear: torch.Tensor  # (B,) bool: the blade touches only cornea and aqueous, and perforates once
    flattened_deg: torch.Tensor  # (B,) how far the angle was flattened to keep the path clear


def incision_frame(phi: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) tool rotation: tip toward the axis at azimuth phi, tilted tip-up by ``angle``, no roll."""
    return euler_zyx_to_matrix(phi + math.pi, -angle, torch.zeros_like(phi))


def surface_height(geo: EyeGeometry, r: torch.Tensor) -> torch.Tensor:
    """(B, N) z of the eye's outer surface at cylindrical radius r (B, N), by bisection on its signed distance."""
    lo = torch.zeros_like(r)
    hi = (geo.apex_z[:, None] + 1e-3).expand_as(r).clone()
    zero = torch.zeros_like(r)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        outside = geo.surface_distance(torch.stack([r, zero, mid], -1)) > 0
        hi = torch.where(outside, mid, hi)
        lo = torch.where(outside, lo, mid)
    return 0.5 * (lo + hi)


def _first_crossing(f: torch.Tensor, s: torch.Tensor, after: torch.Tensor | None = None) -> torch.Tensor:
    """s (B, K) where f (B, K, S) first goes from >= 0 to < 0 (after s = ``after``), linearly interpolated; NaN if never."""
    a, b = f[..., :-1], f[..., 1:]
    down = (a >= 0) & (b < 0)
    if after is not None:
        down &= s[:-1] >= after[..., None]
    idx = torch.argmax(down.to(torch.int8), dim=-1)
    found = down.gather(-1, idx[..., None])[..., 0]
    fa, fb = a.gather(-1, idx[..., None])[..., 0], b.gather(-1, idx[..., None])[..., 0]
    s0 = s[idx]
    out = s0 + (s[1] - s[0]) * fa / (fa - fb)
    return torch.where(found, out, torch.full_like(out, math.nan))


def _line_crossings(geo, entry, rot, lateral, s, margin=0.0):
    """Crossings, along lines parallel to the blade axis through ``entry + y * tool_y``, of the outer surface
    (anterior cornea) and then of the posterior corneal surface lowered by ``margin``.

    lateral (K,) offsets y (m); s (S,) advances along the axis. Returns s_anterior, s_posterior (B, K).
    """
    d, yt = rot[:, :, 0], rot[:, :, 1]
    pts = (
        entry[:, None, None]
        + lateral[None, :, None, None] * yt[:, None, None]
        + s[None, None, :, None] * d[:, None, None]
    )
    B, K, S = pts.shape[:3]
    flat = pts.reshape(B, K * S, 3)
    f_out = geo.surface_distance(flat).reshape(B, K, S)
    r = torch.linalg.norm(flat[..., :2], dim=-1)
    f_post = (flat[..., 2] - geo.inner_wall_z(r) + margin).reshape(B, K, S)
    s_a = _first_crossing(f_out, s)
    s_p = _first_crossing(f_post, s, after=torch.nan_to_num(s_a, nan=float(s[0])))
    return s_a, s_p


def _predicted_openings(geo, entry, rot, half_width):
    """Predicted centres of the external and internal openings: the mean crossing over the blade's width."""
    lateral = torch.linspace(-half_width, half_width, _LATERAL_LINES, dtype=entry.dtype)
    s = torch.arange(-1.5e-3, 5e-3, _S_STEP_M, dtype=entry.dtype)
    s_a, s_p = _line_crossings(geo, entry, rot, lateral, s)
    d, yt = rot[:, :, 0], rot[:, :, 1]
    on = lambda sk: entry[:, None] + lateral[None, :, None] * yt[:, None] + sk[..., None] * d[:, None]  # noqa: E731
    return on(s_a).mean(1), on(s_p).mean(1)


def _tunnel(geo, phi, angle, entry, half_width):
    ext, internal = _predicted_openings(geo, entry, incision_frame(phi, angle), half_width)
    return torch.linalg.norm(ext - internal, dim=-1), ext


def _chamber_depth_s(geo, entry, rot, blade: BladeGeometry, margin):
    """Tip advance at which every sharp-edge point is ``margin`` below the posterior corneal surface."""
    edge = torch.as_tensor(blade.sharp_edge_points(9), dtype=entry.dtype)  # tool frame, tip first
    s = torch.arange(-1.5e-3, 8e-3, _S_STEP_M, dtype=entry.dtype)
    _, s_p = _line_crossings(geo, entry, rot, edge[:, 1], s, margin=margin)
    # A point at tool-frame x crosses when the tip is -x further along; a NaN (never crosses) stays NaN.
    return (s_p - edge[None, :, 0]).amax(dim=1)


def _blade_samples(blade: BladeGeometry) -> torch.Tensor:
    """Tool-frame points covering the plate (edges included) for the path check."""
    h = _CHECK_SPACING_M
    xs = np.arange(blade.rear_x_m, 1e-12, h)
    ys = np.arange(-blade.half_width_m, blade.half_width_m + 1e-12, h)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    inside = -gx * math.tan(blade.tip_half_angle_rad) >= np.abs(gy) - 1e-12
    plate = np.stack([gx[inside], gy[inside], np.zeros(int(inside.sum()))], 1)
    return torch.as_tensor(np.concatenate([plate, blade.sharp_edge_points(25)]), dtype=torch.float64)


def check_path(geo, entry, rot, s_from, s_to, blade: BladeGeometry):
    """Label the blade's samples along the straight path from tip advance s_from to s_to (per env).

    Returns (clear (B,) bool, max tip depth below the inner wall (B,) m): clear means only air, cornea and aqueous
    are touched and no sample goes back into the cornea once it has reached the chamber (one perforation).
    """
    pts_local = _blade_samples(blade)
    n = int(math.ceil(float((s_to - s_from).max()) / _CHECK_STEP_M)) + 1
    t = torch.linspace(0.0, 1.0, n, dtype=entry.dtype)
    s = s_from[:, None] + t[None] * (s_to - s_from)[:, None]  # (B, S)
    d = rot[:, :, 0]
    tips = entry[:, None] + s[..., None] * d[:, None]  # (B, S, 3)
    pts = tips[:, :, None] + torch.einsum("bij,kj->bki", rot, pts_local)[:, None]  # (B, S, K, 3)
    B, S, K = pts.shape[:3]
    labels = tissue_at(geo, pts.reshape(B, S * K, 3)).reshape(B, S, K).to(torch.int64)
    allowed = torch.isin(labels, torch.tensor(_ALLOWED)).all(dim=(1, 2))
    in_cornea = torch.isin(labels, torch.tensor(_CORNEA))
    reached = torch.cummax((labels == int(Tissue.AQUEOUS)).to(torch.int8), dim=1).values.bool()
    reentry = (in_cornea & reached).any(dim=(1, 2))
    r_tip = torch.linalg.norm(tips[..., :2], dim=-1)
    depth = (geo.inner_wall_z(r_tip) - tips[..., 2]).amax(dim=1)
    return allowed & ~reentry, depth


def plan_incision(
    geo: EyeGeometry,
    blade: BladeGeometry,
    phi: torch.Tensor,
    params: SurgeonParams,
    rules: TechniqueRules | None = None,
) -> IncisionPlan:
    """The incision of every env (see the module docstring); ``geo`` float64 on the CPU, ``phi`` (B,), ``rules``
    the env's technique rules (their smallest blade angle bounds the flattening; default: the default rules)."""
    # Small tensors: torch's thread pool only adds latency here (15x on 2 cores, measured).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _plan(geo, blade, phi, params, rules or TechniqueRules())
    finally:
        torch.set_num_threads(threads)


def _plan(
    geo: EyeGeometry, blade: BladeGeometry, phi: torch.Tensor, params: SurgeonParams, rules: TechniqueRules
) -> IncisionPlan:
    B = phi.shape[0]
    min_angle = math.radians(rules.blade_angle_deg[0])  # flattening stops where the blade_angle flag would rise
    r_e = (geo.r_l - params.entry_offset_m)[:, None]
    z_e = surface_height(geo, r_e)[:, 0]
    r_e = r_e[:, 0]
    entry = torch.stack([r_e * torch.cos(phi), r_e * torch.sin(phi), z_e], -1)
    hw = blade.half_width_m
    target = params.tunnel_length_m
    if params.blade_angle_rad is None and params.blunt_push_m <= 0:
        # The tunnel grows with the tip-up angle (the blade meets the steep peripheral cornea more obliquely).
        lo = torch.full((B,), _ANGLE_BRACKET_RAD[0], dtype=torch.float64)
        hi = torch.full((B,), _ANGLE_BRACKET_RAD[1], dtype=torch.float64)
        for _ in range(_ANGLE_BISECTIONS):
            mid = 0.5 * (lo + hi)
            # NaN: the path never reaches the chamber (too steep), i.e. an endless tunnel.
            short = torch.nan_to_num(_tunnel(geo, phi, mid, entry, hw)[0], nan=math.inf) < target
            lo = torch.where(short, mid, lo)
            hi = torch.where(short, hi, mid)
        angle = 0.5 * (lo + hi)
    elif params.blade_angle_rad is None:  # blunt push: the face parallel to the corneal surface at the entry
        angle = torch.atan(r_e / torch.sqrt(geo.R_a**2 - r_e**2))
    else:
        angle = torch.full((B,), float(params.blade_angle_rad), dtype=torch.float64)
    angle0 = angle.clone()
    while True:
        rot = incision_frame(phi, angle)
        s_goal = torch.nan_to_num(_chamber_depth_s(geo, entry, rot, blade, params.chamber_margin_m), nan=0.0)
        s_goal = s_goal + params.overshoot_m
        if params.blunt_push_m > 0:
            s_goal = torch.zeros_like(s_goal)  # the tip on the surface: the face is pressed from there
        clear, depth = check_path(geo, entry, rot, torch.full_like(s_goal, -params.standoff_m), s_goal, blade)
        fix = ~clear & (angle > min_angle + 1e-9)
        if params.blade_angle_rad is not None or params.blunt_push_m > 0 or not bool(fix.any()):
            break
        # A steep blade, past the internal opening, rises toward the flattening posterior cornea: flatten it.
        angle = torch.where(fix, torch.clamp(angle - math.radians(1.0), min=min_angle), angle)
    tunnel, ext = _tunnel(geo, phi, angle, entry, hw)
    d = rot[:, :, 0]
    pre = entry - params.standoff_m * d
    if params.blunt_push_m > 0:
        pre = entry + params.standoff_m * rot[:, :, 2]  # above the surface along the face normal
    high = pre + params.approach_side_m * rot[:, :, 1]
    high[:, 2] = torch.maximum(pre[:, 2], geo.apex_z + params.clearance_m)
    # Tip-down 10 deg at the incision azimuth: the tool's body is above its tip during the whole approach.
    rot_high = euler_zyx_to_matrix(phi + math.pi, torch.full_like(phi, math.radians(10.0)), torch.zeros_like(phi))
    return IncisionPlan(
        phi=phi,
        blade_angle=angle,
        entry=entry,
        rot=rot,
        axis=d,
        pre_entry=pre,
        high=high,
        rot_high=rot_high,
        s_goal=s_goal,
        predicted_tunnel=tunnel,
        predicted_external=ext,
        max_tip_depth=depth,
        path_clear=clear,
        flattened_deg=torch.rad2deg(angle0 - angle),
    )


def _rot_x(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([o, z, z], -1), torch.stack([z, c, -s], -1), torch.stack([z, s, c], -1)], -2)


def _rot_z(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def incision_azimuth(
    params: SurgeonParams, layout: SectorLayout, target: torch.Tensor, rng: np.random.Generator
) -> torch.Tensor:
    """(B,) entry azimuth (rad): the sector's centre (params' sector, else each env's ``target``) plus jitter."""
    B = target.shape[0]
    if params.target_phi_rad is not None:
        return torch.full((B,), float(params.target_phi_rad), dtype=torch.float64)
    sectors = [params.sector] * B if params.sector is not None else [int(s) for s in target.tolist()]
    centre = torch.tensor([layout.sector_center_rad(s) for s in sectors], dtype=torch.float64)
    bounds = torch.tensor([layout.sector_bounds_rad(s) for s in sectors], dtype=torch.float64)
    half = (bounds[:, 1] - bounds[:, 0]) / 2
    jitter = torch.as_tensor(rng.uniform(-1.0, 1.0, B), dtype=torch.float64) * params.jitter_fraction * half
    return centre + jitter


# ----------------------------------------------------------------------------------------------------------- #
# The policy
# ----------------------------------------------------------------------------------------------------------- #
class ReferenceSurgeon:
    """Scripted clear-corneal incision for ``CataractIncision-v1`` (any num_envs, eye, blade, stage).

    Use: ``surgeon = ReferenceSurgeon(env, params)``; after each ``env.reset`` call :meth:`reset` (or let the first
    :meth:`act` after a reset plan), then ``env.step(surgeon.act())`` until the episode ends.
    """

    def __init__(self, env, params: SurgeonParams | None = None):
        self.env = env
        u = env.unwrapped
        mode = getattr(u, "control_mode", None)
        if mode not in CONTROL_MODES:
            raise ValueError(
                f"ReferenceSurgeon needs control_mode in {CONTROL_MODES}; this env uses control_mode={mode!r} "
                f"(low_poly defaults to 'pd_ee_delta_pos': pass control_mode={CONTROL_MODE!r} to gym.make)"
            )
        self.control_mode = mode
        self.params = params or SurgeonParams()
        self.blade: BladeGeometry = u.agent.blade
        self.max_step_m = float(u.agent.MAX_STEP_TRANSLATION_M)
        self.max_turn_rad = float(u.agent.MAX_STEP_ROTATION_RAD)
        self.plan: IncisionPlan | None = None
        self.phase: torch.Tensor | None = None
        self._fresh = False
        self._elapsed: torch.Tensor | None = None  # the envs' step counts at the last act
        self._replans = 0

    @property
    def num_envs(self) -> int:
        return self.env.unwrapped.num_envs

    def reset(self, seed: int | None = None, info: dict | None = None) -> IncisionPlan:
        """Plan this episode's incision from the env's current eye, aiming at the params' sector or else the env's
        drawn target (from the reset ``info`` if given, else the env's ``evaluate()``); ``seed`` varies the jitter.
        """
        u = self.env.unwrapped
        p = self.params
        target = (info if info is not None else u.evaluate())["target_sector"].cpu()
        layout = p.layout if p.layout is not None else u.sector_layout
        rng = np.random.default_rng([p.seed, 0 if seed is None else int(seed)])
        phi = incision_azimuth(p, layout, target, rng)
        geo = build_geometry(u.eye.params, dtype=torch.float64)  # float64 on the CPU: the planner's precision
        self.plan = plan_incision(geo, self.blade, phi, p, u.technique_rules)
        self.phase = torch.full((self.num_envs,), APPROACH, dtype=torch.int64)
        self._pause_left = torch.zeros(self.num_envs, dtype=torch.int64)
        self._fresh, self._elapsed = True, u.elapsed_steps.detach().to("cpu", copy=True)  # (ManiSkill counts in place)
        self._tremor_rng = np.random.default_rng([p.seed, 0 if seed is None else int(seed), 1])
        return self.plan

    def _restarted(self, elapsed: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the envs that began a new episode since the last act, from their step counts ``elapsed``. A
        step counts every env one further and a reset sets it to 0: so after a step (some env one further), the
        envs not one further were reset, even one whose last episode ended on its first step. (One act a step.)"""
        stepped = elapsed == self._elapsed + 1
        return ~stepped if bool(stepped.any()) else torch.zeros_like(stepped)

    def _replan(self, rows: torch.Tensor) -> None:
        """Plan again for the envs ``rows`` (B,) bool alone, which began new episodes; the others go on. Each
        replan draws new jitter (seeded by their count)."""
        plan, phase, pause = self.plan, self.phase, self._pause_left
        self._replans += 1
        new = self.reset(seed=self._replans)
        self.plan = IncisionPlan(**_select_rows(vars(new), rows, vars(plan)))
        self.phase = torch.where(rows, self.phase, phase)
        self._pause_left = torch.where(rows, 0, pause)

    @property
    def done(self) -> torch.Tensor:
        """(B,) bool: the incision is over and the blade held still outside the eye."""
        return self.phase == HOLD if self.phase is not None else torch.zeros(self.num_envs, dtype=torch.bool)

    def phase_names(self) -> list[str]:
        return [PHASE_NAMES[int(i)] for i in self.phase]

    def act(self) -> torch.Tensor:
        """(num_envs, 6) the action for the current state in the env's control mode: a normalised
        ``pd_ee_delta_pose`` action, or in ``pd_joint_pos`` the joint targets that action sets."""
        action = self.act_ee()
        if self.control_mode == CONTROL_MODE:
            return action
        return self.env.unwrapped.agent.joint_targets(action, CONTROL_MODE)

    def act_ee(self) -> torch.Tensor:
        """(num_envs, 6) normalised ``pd_ee_delta_pose`` action for the current state."""
        # A new episode (the env is at step 0 and this plan was made earlier): plan again; envs reset alone since
        # the last act (a partial reset, or parallel envs' auto-reset): plan those.
        u = self.env.unwrapped
        elapsed = u.elapsed_steps.detach().to("cpu", copy=True)
        if self.plan is None or (int(elapsed.max()) == 0 and not self._fresh):
            self.reset()
        else:
            restarted = self._restarted(elapsed)
            if bool(restarted.any()):
                self._replan(restarted)
        self._fresh, self._elapsed = False, elapsed
        pose = u.agent.tcp_pose
        p = pose.p.detach().to("cpu", torch.float64)
        rot = quaternion_to_matrix(pose.q.detach().to("cpu", torch.float64))
        plan, prm = self.plan, self.params
        s_cur = ((p - plan.entry) * plan.axis).sum(-1)

        def rot_err(target):
            return torch.linalg.norm(matrix_to_axis_angle(target @ rot.transpose(1, 2)), dim=-1)

        # Phase transitions, in order, so one call can pass several when their goals are already met.
        ph = self.phase
        # A hand of its own that trembles more than the tolerance is judged on its own scale (3 sd: ~97 % of draws).
        tol, tol_rad = max(ARRIVAL_TOLERANCE_M, 3 * prm.tremor_m), max(ARRIVAL_TOLERANCE_RAD, 3 * prm.tremor_rad)
        near = lambda goal: torch.linalg.norm(p - goal, dim=-1) < tol  # noqa: E731
        ph = torch.where((ph == APPROACH) & near(plan.high) & (rot_err(plan.rot_high) < tol_rad), DESCEND, ph)
        # Near the line and turned before touching down (the insertion corrects what is left before the edge meets
        # the eye, a standoff away).
        ph = torch.where((ph == DESCEND) & near(plan.pre_entry) & (rot_err(plan.rot) < tol_rad), INSERT, ph)
        deepest = s_cur >= plan.s_goal - 1e-6
        pressing = prm.blunt_push_m > 0
        ph = torch.where((ph == INSERT) & deepest, PRESS if pressing else WITHDRAW, ph)
        press_point = plan.entry + plan.s_goal[:, None] * plan.axis - prm.blunt_push_m * plan.rot[:, :, 2]
        ph = torch.where((ph == PRESS) & near(press_point), RELEASE, ph)
        ph = torch.where((ph == RELEASE) & near(plan.pre_entry), HOLD, ph)
        out = s_cur <= -prm.standoff_m + tol
        ph = torch.where((ph == WITHDRAW) & out, HOLD, ph)
        # A pause at each phase change before the tool goes on (the count runs while the hand is held still).
        stops = (ph != self.phase) & ((ph == DESCEND) | (ph == INSERT) | (ph == WITHDRAW))
        self._pause_left = torch.where(stops, prm.pause_steps, torch.clamp(self._pause_left - 1, min=0))
        self.phase = ph

        in_tissue = (ph == INSERT) | (ph == WITHDRAW)
        tissue_speed = prm.speed if prm.tissue_speed is None else prm.tissue_speed
        speed = torch.where(in_tissue, tissue_speed, prm.speed).to(torch.float64)  # (B,)
        step_along = self.max_step_m * speed / plan.axis.abs().amax(-1)  # per-axis limit, along the axis
        target_p = p.clone()
        target_r = rot.clone()
        sel = ph == APPROACH
        target_p[sel], target_r[sel] = plan.high[sel], plan.rot_high[sel]
        sel = ph == DESCEND
        target_p[sel], target_r[sel] = plan.pre_entry[sel], plan.rot[sel]
        # Straight-line phases: the next point on the incision line (correcting any drift off it).
        s_in = torch.minimum(s_cur + step_along, plan.s_goal)
        s_back = torch.clamp(s_cur - step_along, min=-prm.standoff_m)
        sel = ph == INSERT
        target_p[sel] = (plan.entry + s_in[:, None] * plan.axis)[sel]
        target_r[sel] = plan.rot[sel]
        sel = ph == WITHDRAW
        target_r[sel] = self._withdraw_rotation(s_cur)[sel]
        if prm.withdraw_yaw_rad != 0.0 or prm.tunnel_roll_rad != 0.0:
            # Back out slowly while turning, so the turn, not the withdrawal, leads the edge (it then cuts).
            turning = rot_err(target_r) > math.radians(0.1)
            s_back = torch.where(turning, torch.maximum(s_cur - 0.02e-3, s_back), s_back)
        target_p[sel] = (plan.entry + s_back[:, None] * plan.axis)[sel]
        sel = ph == PRESS
        target_p[sel], target_r[sel] = press_point[sel], plan.rot[sel]
        sel = ph == RELEASE  # lift the face off along its normal, back to where the press started
        target_p[sel], target_r[sel] = plan.pre_entry[sel], plan.rot[sel]

        # Translation: uniform scaling keeps the direction (per-axis clipping would bend the path).
        a_t = (target_p - p) / self.max_step_m
        peak = a_t.abs().amax(-1, keepdim=True)
        a_t = a_t * torch.clamp(speed[:, None] / torch.clamp(peak, min=1e-12), max=1.0)
        a_r = matrix_to_axis_angle(target_r @ rot.transpose(1, 2)) / self.max_turn_rad
        norm = torch.linalg.norm(a_r, dim=-1, keepdim=True)
        a_r = a_r * torch.clamp(speed[:, None] / torch.clamp(norm, min=1e-12), max=1.0)
        action = torch.cat([a_t, a_r], -1)
        action[self._pause_left > 0] = 0.0
        if prm.tremor_m > 0 or prm.tremor_rad > 0:
            action += self._tremor(u)
        action[ph == HOLD] = 0.0
        return action.to(device=u.device, dtype=torch.float32)

    def _tremor(self, u) -> torch.Tensor:
        """(B, 6) normalised action that displaces the tool from where the plan puts it by a fresh draw of the hand's
        tremor (the closed loop takes the last draw back out), zero where the surgeon does not tremble now."""
        prm, B = self.params, self.num_envs
        noise = self._tremor_rng.normal(0.0, 1.0, (B, 6)) * np.repeat(
            [prm.tremor_m / self.max_step_m, prm.tremor_rad / self.max_turn_rad], 3
        )
        noise = torch.as_tensor(noise, dtype=torch.float64)
        if not prm.tremor_everywhere:
            noise[~(u.edge_to_eye_distance().detach().reshape(B, -1).amin(1) < 0).cpu()] = 0.0
        return noise

    def _withdraw_rotation(self, s_cur: torch.Tensor) -> torch.Tensor:
        """The incision rotation; for the tilted-withdrawal defect, turned in the blade's plane (about its face
        normal, through the tip) once the sharp edges are back at the external opening: only there does the
        turn sweep an edge sideways through intact tissue (deeper, the edges are in the chamber)."""
        plan, prm = self.plan, self.params
        if prm.tunnel_roll_rad != 0.0:  # twisted deep in the tunnel, about the blade's own axis
            return plan.rot @ _rot_x(torch.full_like(s_cur, prm.tunnel_roll_rad))
        if prm.withdraw_yaw_rad == 0.0:
            return plan.rot
        turned = s_cur <= self.blade.front_length_m + 0.2e-3
        angle = torch.where(turned, torch.full_like(s_cur, prm.withdraw_yaw_rad), torch.zeros_like(s_cur))
        return plan.rot @ _rot_z(angle)


# ----------------------------------------------------------------------------------------------------------- #
# Episodes and the incision's checks
# ----------------------------------------------------------------------------------------------------------- #
DEFAULT_MAX_STEPS = 200  # CataractIncision-v1's registered max_episode_steps


def _select_rows(info: dict, rows: torch.Tensor, into: dict) -> dict:
    """``into`` with the rows ``rows`` (B,) bool of every batched tensor of ``info`` replaced by ``info``'s."""
    out = dict(into)
    for k, v in info.items():
        if torch.is_tensor(v) and v.dim() >= 1 and v.shape[0] == rows.shape[0] and torch.is_tensor(into.get(k)):
            out[k] = torch.where(rows.reshape(-1, *[1] * (v.dim() - 1)).to(v.device), v, into[k].to(v.device))
        elif k not in into:
            out[k] = v
    return out


def run_episode(
    env, seed: int | None = None, params: SurgeonParams | None = None, max_steps: int | None = None
) -> dict:
    """Reset ``env`` with ``seed`` and run the reference surgeon until every env's episode ends.

    An env's episode ends at ``terminated | truncated`` (standard RL semantics; the low-poly stage terminates when
    the wound opens, the high-poly one when the blade is back out of an opened wound, either on failure); its
    ``info`` is kept from that step and it gets zero actions while the others finish. An episode the env would
    only truncate (a defect raised a non-terminal technique flag, so success is out of reach) is cut short
    once the surgeon holds still outside the eye: nothing changes after that.

    Returns ``info`` (each env's at the end of its episode), ``terminated``, ``truncated`` and ``steps`` (per env:
    steps of its episode), ``surgeon_done`` (it reached ``hold``), ``plan``, ``surgeon`` and ``max_steps``.
    """
    _, info = env.reset(seed=seed)
    u = env.unwrapped
    surgeon = ReferenceSurgeon(env, params)
    surgeon.reset(seed, info)
    B = u.num_envs
    spec_limit = getattr(env.spec, "max_episode_steps", None) or getattr(u.spec, "max_episode_steps", None)
    limit = max_steps if max_steps is not None else (spec_limit or DEFAULT_MAX_STEPS)
    ended = torch.zeros(B, dtype=torch.bool)
    term_all = torch.zeros(B, dtype=torch.bool)
    trunc_all = torch.zeros(B, dtype=torch.bool)
    steps = torch.zeros(B, dtype=torch.int64)
    final = info
    for t in range(limit):
        action = surgeon.act()
        if bool((ended | surgeon.done).all()):
            break
        action[ended.to(action.device)] = 0.0
        _, _, terminated, truncated, info = env.step(action)
        term = torch.as_tensor(terminated).reshape(-1).expand(B).cpu()
        trunc = torch.as_tensor(truncated).reshape(-1).expand(B).cpu()
        now = (term | trunc) & ~ended
        live = ~ended
        final = _select_rows(info, live, final)  # ended envs keep the info of their last step
        term_all |= term & live
        trunc_all |= trunc & live
        steps += live.to(torch.int64)
        ended |= now
        if bool(ended.all()):
            break
    return dict(
        info=final,
        terminated=term_all,
        truncated=trunc_all,
        steps=steps,
        surgeon_done=surgeon.done.clone(),
        plan=surgeon.plan,
        surgeon=surgeon,
        max_steps=limit,
    )


def _wound_rules(env, info: dict) -> torch.Tensor:
    """(B,) bool: the wound's measures meet the env's technique rules (entry band, tunnel, widths). The high-poly
    stage flags these itself; the low-poly stage (lenient) does not, so for it they are checked here."""
    u = env.unwrapped
    m = {
        k: info[f"{k}_mm"].cpu().double() * 1e-3
        for k in ("entry_inside_limbus", "tunnel_length", "external_width", "internal_width")
    }
    return u.technique_rules.wound_within(
        m["entry_inside_limbus"],
        m["tunnel_length"],
        m["external_width"],
        m["internal_width"],
        u.agent.blade.width_m,
        u.tissue.grid.voxel_size_m,
    )


def incision_checks(env, result: dict) -> dict[str, torch.Tensor]:
    """The criteria of a good incision, per env (bool (B,)), from :func:`run_episode`'s result.

    ``success`` (the env's: opened, no wrong tissue, and in high poly withdrawn with no technique flag) and
    ``in_target_sector``; in the low-poly stage also ``wound_within_rules`` (see :func:`_wound_rules`).
    """
    info = result["info"]
    checks = dict(success=info["success"].cpu(), in_target_sector=info["in_target_sector"].cpu())
    if env.unwrapped.stage == "low_poly":
        checks["wound_within_rules"] = _wound_rules(env, info)
    return checks


def failure_reasons(env, result: dict) -> dict[str, torch.Tensor]:
    """Per env (bool (B,)): why an episode fell short: ``fail`` (wrong tissue or a terminal flag), each technique
    flag raised, ``not_opened``, ``not_in_target``, ``wound_outside_rules`` (low poly), ``not_ended``."""
    info = result["info"]
    out = dict(fail=info["fail"].cpu())
    for f in TECHNIQUE_FLAGS:
        out[f] = info[f"technique_{f}"].cpu()
    out["not_opened"] = ~info["incision_opened"].cpu()
    out["not_in_target"] = ~info["in_target_sector"].cpu()
    if env.unwrapped.stage == "low_poly":
        out["wound_outside_rules"] = ~_wound_rules(env, info)
    out["not_ended"] = ~result["terminated"]
    return out
