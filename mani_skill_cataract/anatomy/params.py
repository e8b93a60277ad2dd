"""Dimensions of the parametric adult human eye, in millimetres.

Every default lies inside its published adult range; each field's ``range`` metadata is that range and is what
:meth:`EyeParams.draw` draws from for domain randomisation
(:func:`~mani_skill_cataract.anatomy.geometry.sample_eye_params`). Values outside their range are rejected: the geometry is only validated there.
Geometry derived from these numbers (globe radius, posterior corneal radius, ...) is computed in
:mod:`mani_skill_cataract.anatomy.geometry`, in metres.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np


def _dim(default: float, lo: float, hi: float, doc: str):
    return field(default=default, metadata={"range": (lo, hi), "doc": doc})


# Radius of the ring on which "peripheral" corneal thickness is quoted (pachymetry at the 8 mm zone).
PERIPHERAL_PACHYMETRY_RADIUS_MM = 4.0


@dataclass(frozen=True)
class EyeParams:
    """One adult eye. All lengths in millimetres, angles in degrees (user-facing units)."""

    axial_length_mm: float = _dim(
        24.0, 23.8, 24.4, "corneal apex to the back of the globe along the optical axis; sets the globe radius"
    )
    cornea_diameter_mm: float = _dim(
        11.7,
        10.7,
        12.6,
        "horizontal visible iris diameter (HVID): the clear cornea's diameter, where the limbus begins",
    )
    cornea_anterior_radius_mm: float = _dim(7.8, 7.4, 8.2, "radius of curvature of the anterior corneal surface")
    cornea_central_thickness_mm: float = _dim(0.54, 0.52, 0.55, "thickness at the apex")
    cornea_peripheral_thickness_mm: float = _dim(
        0.65,
        0.63,
        0.68,
        f"thickness along the surface normal at {PERIPHERAL_PACHYMETRY_RADIUS_MM} mm from the axis; it keeps rising smoothly to the limbus",
    )
    epithelium_thickness_mm: float = _dim(0.05, 0.045, 0.055, "corneal epithelium")
    bowman_thickness_mm: float = _dim(0.012, 0.008, 0.015, "Bowman's layer, under the epithelium")
    descemet_endothelium_thickness_mm: float = _dim(
        0.015, 0.012, 0.02, "Descemet's membrane (~0.01) plus endothelium (~0.005)"
    )
    limbus_width_mm: float = _dim(1.5, 1.0, 2.0, "width of the limbal ring outside the clear cornea")
    sclera_thickness_limbus_mm: float = _dim(0.53, 0.5, 0.56, "sclera at the posterior edge of the limbus")
    sclera_thickness_equator_mm: float = _dim(0.39, 0.37, 0.42, "sclera at the equator")
    sclera_thickness_posterior_mm: float = _dim(0.95, 0.9, 1.0, "sclera at the posterior pole, near the optic nerve")
    anterior_chamber_depth_mm: float = _dim(3.06, 2.7, 3.5, "apex of the posterior cornea to the front of the lens")
    iris_diameter_mm: float = _dim(12.0, 11.6, 12.2, "outer diameter of the iris; its root lies under the limbus")
    iris_thickness_mm: float = _dim(0.4, 0.35, 0.45, "iris stroma thickness")
    pupil_diameter_mm: float = _dim(7.0, 6.0, 8.0, "pupil dilated for surgery")
    lens_thickness_mm: float = _dim(4.1, 4.0, 4.2, "lens thickness on the axis")
    lens_diameter_mm: float = _dim(9.8, 9.0, 10.0, "lens equator diameter")
    lens_anterior_radius_mm: float = _dim(
        10.0, 9.5, 10.5, "anterior lens radius; the posterior radius (~5.7 mm) follows from thickness and diameter"
    )
    lens_capsule_thickness_mm: float = _dim(0.015, 0.01, 0.02, "lens capsule")
    optic_nerve_diameter_mm: float = _dim(3.5, 3.0, 4.0, "optic nerve where it leaves the globe")
    optic_nerve_offset_deg: float = _dim(
        15.0, 10.0, 20.0, "angle between the optical axis and the nerve, toward the nasal side"
    )
    vessel_seed: int = field(
        default=7,
        metadata={
            "range": (0, 2**31 - 1),
            "doc": "seed of the procedural vessel layout (episcleral veins and arteries, limbal arcade)",
        },
    )

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata["range"]
            if f.type in ("int", int):
                ok = isinstance(value, (int, np.integer)) and lo <= value <= hi
            else:
                ok = (
                    isinstance(value, (int, float, np.floating, np.integer))
                    and math.isfinite(value)
                    and lo <= value <= hi
                )
            if not ok:
                raise ValueError(
                    f"EyeParams.{f.name}={value!r} is outside its published range [{lo}, {hi}] ({f.metadata['doc']})"
                )

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any] | None) -> "EyeParams":
        """Defaults with some fields replaced; unknown names fail with the list of accepted ones."""
        overrides = dict(overrides or {})
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise ValueError(f"unknown eye parameter(s) {unknown}; accepted: {names}")
        return cls(**overrides)

    @classmethod
    def draw(cls, rng: np.random.Generator, fixed: Mapping[str, Any] | None = None) -> "EyeParams":
        """Every dimension drawn uniformly inside its published range, but those in ``fixed``; not checked for
        consistency (:func:`~mani_skill_cataract.anatomy.geometry.sample_eye_params` redraws until it is)."""
        fixed = dict(fixed or {})
        values = {}
        for f in fields(cls):
            lo, hi = f.metadata["range"]
            if f.name in fixed:
                values[f.name] = fixed[f.name]
            elif f.name == "vessel_seed":
                values[f.name] = int(rng.integers(lo, hi))
            else:
                values[f.name] = float(rng.uniform(lo, hi))
        unknown = sorted(set(fixed) - set(values))
        if unknown:
            raise ValueError(f"unknown eye parameter(s) {unknown}; accepted: {sorted(values)}")
        return cls(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def describe(cls) -> str:
        """A table of every field with its default and range, for docs and ``--help``."""
        rows = [
            f"{f.name:36s} {f.default!s:>7}  [{f.metadata['range'][0]}, {f.metadata['range'][1]}]  {f.metadata['doc']}"
            for f in fields(cls)
        ]
        return "\n".join(rows)
