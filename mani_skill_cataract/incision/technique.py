"""Clinical technique rules of a clear corneal incision: named flags, their thresholds and clinical reasons.

The high-poly stage of ``CataractIncision-v1`` checks these rules every step; each raised flag is punished in the
dense reward once, on the step it is first raised, stays raised for the rest of the episode, and denies success.
Flags listed in ``terminal_flags`` also end the episode as a failure (a terminal complication), and so does a
gross tear (:meth:`TechniqueRules.gross_tear`). The thresholds are
env kwargs (``gym.make(..., technique_rules=dict(tunnel_length_mm=(1.75, 2.5)))``).

=========================  ==========================================================================================
flag                       raised when (default threshold) - clinical reason
=========================  ==========================================================================================
``entry_too_posterior``    the external opening's centre lies outside the limbus's front edge (``entry_band_mm[0]`` =
                           0 mm inside it), or any limbal tissue is cut - entries behind the front of the limbus cut
                           limbal, scleral or vascular tissue (bleeding, conjunctival ballooning)
``entry_too_central``      the centre lies more than ``entry_band_mm[1]`` = 1.5 mm inside the limbus - the wound
                           encroaches on the optical zone (astigmatism, glare)
``tunnel_too_short``       tunnel (external to internal opening) under ``tunnel_length_mm[0]`` = 1.5 mm once the
                           chamber is entered - the wound leaks and lets the iris prolapse
``tunnel_too_long``        tunnel over ``tunnel_length_mm[1]`` = 2.5 mm - hampers the instruments, striae
``wound_too_wide``         external or internal opening wider than the blade by more than ``max_wound_excess_mm`` =
                           0.3 mm (plus the voxel measurement allowance) - tilting or sawing; leaks, astigmatism
``blade_angle``            blade plane angle to the iris plane outside ``blade_angle_deg`` = [10, 40] deg while the tip
                           is in the cornea before the chamber is entered - a ~2 mm tunnel needs ~20-30 deg; flat or
                           steep blades make short or stepped tunnels
``chamber_too_deep``       the tip more than ``max_chamber_depth_mm`` = 1.5 mm below the posterior corneal surface -
                           risks the iris, the lens capsule and the endothelium (terminal by default)
``multiple_perforations``  more than ``max_perforations`` = 1 separate opening of the posterior cornea, judged once the
                           blade has left the opened wound (while it crosses Descemet's membrane the opening is still
                           forming) - a ragged internal wound, Descemet detachment
``blunt_tear``             tissue torn by the blade's blunt parts instead of cut by its edge over more than
                           ``blunt_tear_area_mm2`` = 0.25 mm^2 of the blade (a 0.5 mm notch; a hand's 40 um tremor
                           tears scattered voxels over up to ~0.15 mm^2) - a ragged wound that leaks; past
                           ``gross_tear_area_mm2`` = 0.5 mm^2 (pushed face first, twisted in the tunnel) the
                           episode fails
=========================  ==========================================================================================

Measurements are exact to the voxel model's resolution: widths carry an allowance of ``WIDTH_ALLOWANCE_VOXELS``
voxel sizes, the discretisation error of :func:`~mani_skill_cataract.incision.wound.wound_geometry`'s widths.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch

TECHNIQUE_FLAGS: tuple[str, ...] = (
    "entry_too_posterior",
    "entry_too_central",
    "tunnel_too_short",
    "tunnel_too_long",
    "wound_too_wide",
    "blade_angle",
    "chamber_too_deep",
    "multiple_perforations",
    "blunt_tear",
)
WIDTH_ALLOWANCE_VOXELS = 2.5  # a cut exactly as wide as the blade measures up to ~2.1 voxels wider (wound.py)


def _pair(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(
            f"technique rule {name}={value!r} is not accepted; give a (low, high) pair of numbers"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"technique rule {name}={value!r} is not accepted; need finite low < high")
    return lo, hi


@dataclass(frozen=True)
class TechniqueRules:
    """Thresholds of the technique flags (see the module docstring for each one's clinical reason)."""

    entry_band_mm: tuple[float, float] = (0.0, 1.5)
    tunnel_length_mm: tuple[float, float] = (1.5, 2.5)
    max_wound_excess_mm: float = 0.3
    blade_angle_deg: tuple[float, float] = (10.0, 40.0)
    max_chamber_depth_mm: float = 1.5
    max_perforations: int = 1
    blunt_tear_area_mm2: float = 0.25
    gross_tear_area_mm2: float = 0.5
    terminal_flags: tuple[str, ...] = ("chamber_too_deep",)

    def __post_init__(self):
        for name in ("entry_band_mm", "tunnel_length_mm", "blade_angle_deg"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        for name in ("max_wound_excess_mm", "max_chamber_depth_mm", "blunt_tear_area_mm2", "gross_tear_area_mm2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"technique rule {name}={v!r} is not accepted; give a finite number >= 0")
        if self.gross_tear_area_mm2 < self.blunt_tear_area_mm2:
            raise ValueError(
                f"technique rule gross_tear_area_mm2={self.gross_tear_area_mm2!r} is not accepted; give at least "
                f"blunt_tear_area_mm2={self.blunt_tear_area_mm2!r} (a gross tear is also a flagged one)"
            )
        if not (isinstance(self.max_perforations, int) and self.max_perforations >= 1):
            raise ValueError(
                f"technique rule max_perforations={self.max_perforations!r} is not accepted; give an int >= 1"
            )
        terminal = (self.terminal_flags,) if isinstance(self.terminal_flags, str) else tuple(self.terminal_flags)
        unknown = [f for f in terminal if f not in TECHNIQUE_FLAGS]
        if unknown:
            raise ValueError(f"terminal_flags {unknown} are not technique flags; accepted: {list(TECHNIQUE_FLAGS)}")
        object.__setattr__(self, "terminal_flags", terminal)

    @classmethod
    def from_kwargs(cls, overrides: dict | None) -> "TechniqueRules":
        overrides = dict(overrides or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"technique_rules keys {unknown} are not accepted; accepted keys: {sorted(names)}")
        return cls(**overrides)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def violations(
        self,
        *,
        entry_inside_limbus_m: torch.Tensor,
        limbus_cut: torch.Tensor,
        opened: torch.Tensor,
        withdrawn: torch.Tensor,
        tunnel_length_m: torch.Tensor,
        external_width_m: torch.Tensor,
        internal_width_m: torch.Tensor,
        blade_width_m: float,
        voxel_size_m: float,
        blade_angle_deg: torch.Tensor,
        tip_in_cornea: torch.Tensor,
        perforations: torch.Tensor,
        chamber_depth_m: torch.Tensor,
        torn_area_m2: torch.Tensor,
    ) -> torch.Tensor:
        """(B, len(TECHNIQUE_FLAGS)) bool: the rules broken by the current state (NaN measurements break none).

        ``opened``: the internal opening has reached its full size (the chamber is entered); the tunnel is only
        judged from then on, as it is still growing before; ``withdrawn``: the blade has left the opened wound.
        ``entry_inside_limbus_m``: the limbus radius minus the
        external opening centre's radius (NaN without one); ``torn_area_m2``: the blade area that has torn tissue
        (:attr:`~mani_skill_cataract.tissue.TissueModel.torn_area_m2`).
        """
        mm = 1e-3
        inside = entry_inside_limbus_m
        max_width = self.max_wound_width_m(blade_width_m, voxel_size_m)
        lo_deg, hi_deg = self.blade_angle_deg
        flags = {
            "entry_too_posterior": (inside < self.entry_band_mm[0] * mm) | (limbus_cut > 0),
            "entry_too_central": inside > self.entry_band_mm[1] * mm,
            "tunnel_too_short": opened & (tunnel_length_m < self.tunnel_length_mm[0] * mm),
            "tunnel_too_long": opened & (tunnel_length_m > self.tunnel_length_mm[1] * mm),
            "wound_too_wide": (external_width_m > max_width) | (internal_width_m > max_width),
            "blade_angle": tip_in_cornea
            & (perforations == 0)
            & ((blade_angle_deg < lo_deg) | (blade_angle_deg > hi_deg)),
            "chamber_too_deep": chamber_depth_m > self.max_chamber_depth_mm * mm,
            "multiple_perforations": withdrawn & (perforations > self.max_perforations),
            "blunt_tear": torn_area_m2 > self.blunt_tear_area_mm2 * mm**2,
        }
        return torch.stack([flags[f] for f in TECHNIQUE_FLAGS], -1)

    def max_wound_width_m(self, blade_width_m: float, voxel_size_m: float) -> float:
        """The widest an opening may measure (m): the blade, the rules' excess and the voxel measure's allowance."""
        return blade_width_m + self.max_wound_excess_mm * 1e-3 + WIDTH_ALLOWANCE_VOXELS * voxel_size_m

    def wound_within(
        self,
        entry_inside_limbus_m: torch.Tensor,
        tunnel_length_m: torch.Tensor,
        external_width_m: torch.Tensor,
        internal_width_m: torch.Tensor,
        blade_width_m: float,
        voxel_size_m: float,
    ) -> torch.Tensor:
        """(B,) bool: a finished wound's measures (m) meet the entry band, tunnel and width rules (NaN: not)."""
        mm, band, tunnel = 1e-3, self.entry_band_mm, self.tunnel_length_mm
        max_width = self.max_wound_width_m(blade_width_m, voxel_size_m)
        return (
            (entry_inside_limbus_m >= band[0] * mm)
            & (entry_inside_limbus_m <= band[1] * mm)
            & (tunnel_length_m >= tunnel[0] * mm)
            & (tunnel_length_m <= tunnel[1] * mm)
            & (external_width_m <= max_width)
            & (internal_width_m <= max_width)
        )

    def gross_tear(self, torn_area_m2: torch.Tensor) -> torch.Tensor:
        """(B,) bool: a tear so large that it ends the episode as a failure."""
        return torn_area_m2 > self.gross_tear_area_mm2 * 1e-6
