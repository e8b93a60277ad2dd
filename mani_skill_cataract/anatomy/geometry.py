"""Analytic geometry of the eye, in metres, batched over environments.

The eye frame is the world frame: the globe's centre at the origin, the optical axis +z, the corneal apex
the highest point (the README's "Frames"). Everything is rotationally symmetric about the
axis except the optic nerve and the vessels. The same functions feed the tissue labels (torch, CPU or CUDA)
and the mesh generator (float64), so meshes and labels agree by construction.

Construction, in the (r, z) half plane (r = distance from the optical axis):

- globe: outer sphere of radius ``R_g`` about the origin, chosen so that the axial length comes out as
  given with the cornea meeting the globe exactly at the limbus radius ``r_l`` (HVID / 2);
- cornea: a cap of the anterior sphere (radius ``R_a``, centre on the axis) for ``r <= r_l``; its
  thickness along the anterior normal is ``t(rho) = t_c + (t_p - t_c) (rho / 4 mm)^2`` with ``rho`` the
  cylindrical radius of the anterior point, so the central and peripheral thicknesses are exact and the
  thickness keeps rising toward the limbus; layers are depths below the anterior surface (epithelium,
  Bowman) and heights above the posterior one (Descemet + endothelium);
- limbus: the ring ``r_l < r <= r_l + w`` under the globe's surface, its thickness blending smoothly from
  the cornea's edge to the sclera's;
- sclera: the rest of the globe's shell, thickness ``t_s(alpha)`` in the polar angle, from the limbal value
  through the equatorial one to the posterior one;
- iris: a shallow cone (just steep enough for its root to clear the angle under the limbus) whose back
  rests on the lens at the pupil margin; lens: two spherical caps
  (the posterior radius follows from thickness and diameter) with a capsule shell; aqueous above the
  lens equator plane, vitreous below; the optic nerve a cylinder leaving the back of the globe, tilted
  nasally (toward -x);
- vessels: tubes on the scleral surface (limbal arcade, episcleral arteries and veins) from a seeded layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from mani_skill_cataract.anatomy.params import PERIPHERAL_PACHYMETRY_RADIUS_MM, EyeParams

MM = 1e-3

# Vessel layout (counts are fixed so that batched environments share tensor shapes).
ARCADE_SEGMENTS = 72
ARCADE_OFFSET_MM = 0.3  # the limbal arcade lies just outside the clear cornea, in the limbus's front edge
ARCADE_RADIUS_MM = 0.025
N_ARTERIES = 12
N_VEINS = 12
SEGMENTS_PER_VESSEL = 8
ARTERY_RADIUS_MM = 0.04
VEIN_RADIUS_MM = 0.06
VESSEL_RISE = 0.3  # vessel centre lies this fraction of its radius above the scleral surface (conjunctival)
OPTIC_NERVE_LENGTH_MM = 3.0
IRIS_ROOT_CLEARANCE_MM = 0.15
OPTIC_NERVE_AZIMUTH = math.pi  # nasal side is -x in the top camera for this (right) eye


def vessel_layout(seed: int) -> dict[str, np.ndarray]:
    """Seeded vessel paths in normalised coordinates, independent of the eye's size.

    Returns azimuths (rad) and fractions of the path from the arcade toward the equator, for each vessel.
    """
    rng = np.random.default_rng(seed)
    arcade_phi = np.linspace(0.0, 2 * np.pi, ARCADE_SEGMENTS + 1)
    arcade_wiggle = 0.08 * np.sin(arcade_phi * 9 + rng.uniform(0, 2 * np.pi)) + 0.04 * np.sin(
        arcade_phi * 23 + rng.uniform(0, 2 * np.pi)
    )
    n = N_ARTERIES + N_VEINS
    phi0 = (np.arange(n) + rng.uniform(-0.35, 0.35, n)) * (2 * np.pi / n)
    walk = np.cumsum(rng.normal(0.0, math.radians(2.5), (n, SEGMENTS_PER_VESSEL)), axis=1)
    phi = phi0[:, None] + np.concatenate([np.zeros((n, 1)), walk], axis=1)
    reach = rng.uniform(0.55, 1.0, n)  # how far toward the equator each vessel runs
    is_vein = np.zeros(n, dtype=bool)
    is_vein[rng.permutation(n)[:N_VEINS]] = True
    return dict(arcade_phi=arcade_phi, arcade_wiggle_mm=arcade_wiggle, phi=phi, reach=reach, is_vein=is_vein)


@dataclass
class EyeGeometry:
    """Per-environment derived geometry, each scalar a tensor of shape (B,) in metres or radians."""

    R_g: torch.Tensor  # globe outer radius
    r_l: torch.Tensor  # limbus (clear cornea) radius
    w_l: torch.Tensor  # limbus width
    R_a: torch.Tensor  # anterior corneal radius
    z_ca: torch.Tensor  # centre of the anterior corneal sphere
    t_c: torch.Tensor
    t_p: torch.Tensor
    t_epi: torch.Tensor
    t_bow: torch.Tensor
    t_des: torch.Tensor
    ts_lim: torch.Tensor
    ts_eq: torch.Tensor
    ts_post: torch.Tensor
    alpha_lw: torch.Tensor  # polar angle of the limbus's posterior edge on the globe surface
    z_lim0: torch.Tensor  # limbus floor at r_l (the cornea's posterior edge)
    z_lim1: torch.Tensor  # limbus floor at r_l + w (the sclera's inner surface)
    z_ib: torch.Tensor  # back of the iris at the pupil margin (it rests on the lens there)
    iris_slope: torch.Tensor  # the iris is a shallow cone: its back drops by this much per metre of radius
    t_iris: torch.Tensor
    r_pupil: torch.Tensor
    r_iris: torch.Tensor
    z_la: torch.Tensor  # lens anterior apex
    R_la: torch.Tensor
    z_lp: torch.Tensor  # lens posterior apex
    R_lp: torch.Tensor
    r_le: torch.Tensor  # lens equator radius
    z_le: torch.Tensor  # lens equator plane (aqueous above, vitreous below)
    t_cap: torch.Tensor
    nerve_dir: torch.Tensor  # (B, 3) unit vector from the globe centre along the nerve
    nerve_r: torch.Tensor
    nerve_s0: torch.Tensor  # nerve starts at the inner scleral surface (optic disc)
    nerve_s1: torch.Tensor
    seg_a: torch.Tensor  # (B, M, 3) vessel segment starts
    seg_b: torch.Tensor  # (B, M, 3) vessel segment ends
    seg_radius: torch.Tensor  # (B, M)
    seg_is_vein: torch.Tensor  # (B, M) bool
    vessel_paths: list  # per env: list of (points (K,3) float64 numpy, radius, is_vein, closed) for meshing

    @property
    def batch_size(self) -> int:
        return self.R_g.shape[0]

    @property
    def apex_z(self) -> torch.Tensor:
        return self.z_ca + self.R_a

    @property
    def device(self) -> torch.device:
        return self.R_g.device

    # ---- profile functions; every scalar argument broadcasts as (B, 1) against (B, N) -------------------
    def _b(self, x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1, *([1] * (like.ndim - 1)))

    def cornea_thickness(self, rho: torch.Tensor) -> torch.Tensor:
        """Thickness along the anterior normal at the anterior point of cylindrical radius ``rho``."""
        b = lambda x: self._b(x, rho)  # noqa: E731
        k = (b(self.t_p) - b(self.t_c)) / (PERIPHERAL_PACHYMETRY_RADIUS_MM * MM) ** 2
        return b(self.t_c) + k * rho**2

    def sclera_thickness(self, alpha: torch.Tensor) -> torch.Tensor:
        """Scleral thickness at polar angle ``alpha`` (0 = front pole, pi = back pole)."""
        b = lambda x: self._b(x, alpha)  # noqa: E731
        a0 = b(self.alpha_lw)
        s_front = _smoothstep((alpha - a0) / (math.pi / 2 - a0))
        s_back = _smoothstep((alpha - math.pi / 2) / (math.pi / 2))
        front = b(self.ts_lim) + (b(self.ts_eq) - b(self.ts_lim)) * s_front
        back = b(self.ts_eq) + (b(self.ts_post) - b(self.ts_eq)) * s_back
        return torch.where(alpha < math.pi / 2, front, back)

    def limbus_floor_z(self, r: torch.Tensor) -> torch.Tensor:
        """z of the limbus's inner surface at cylindrical radius r in [r_l, r_l + w]."""
        b = lambda x: self._b(x, r)  # noqa: E731
        r_l, w, R_g = b(self.r_l), b(self.w_l), b(self.R_g)
        top0 = torch.sqrt(R_g**2 - r_l**2)
        top1 = torch.sqrt(R_g**2 - (r_l + w) ** 2)
        s = _smoothstep((r - r_l) / w)
        depth = (top0 - b(self.z_lim0)) * (1 - s) + (top1 - b(self.z_lim1)) * s
        return torch.sqrt(torch.clamp(R_g**2 - r**2, min=0.0)) - depth

    def cornea_posterior_z(self, r: torch.Tensor) -> torch.Tensor:
        """z of the posterior corneal surface at cylindrical radius r (solved along anterior normals)."""
        b = lambda x: self._b(x, r)  # noqa: E731
        R_a = b(self.R_a)

        def radius_at(theta):
            rho_a = R_a * torch.sin(theta)
            return (R_a - self.cornea_thickness(rho_a)) * torch.sin(theta)

        theta = _bisect(radius_at, r, torch.zeros_like(r), torch.full_like(r, math.pi / 2))
        return b(self.z_ca) + (R_a - self.cornea_thickness(R_a * torch.sin(theta))) * torch.cos(theta)

    def sclera_inner_alpha_at_r(self, r: torch.Tensor) -> torch.Tensor:
        """Polar angle of the point on the inner scleral surface at cylindrical radius r (front half)."""
        R_g = self._b(self.R_g, r)

        def radius_at(alpha):
            return (R_g - self.sclera_thickness(alpha)) * torch.sin(alpha)

        return _bisect(radius_at, r, torch.zeros_like(r), torch.full_like(r, math.pi / 2))

    def sclera_inner_alpha_at_z(self, z: torch.Tensor) -> torch.Tensor:
        """Polar angle of the point on the inner scleral surface at height z."""
        R_g = self._b(self.R_g, z)

        def height_at(alpha):
            return -(R_g - self.sclera_thickness(alpha)) * torch.cos(alpha)

        return _bisect(height_at, -z, torch.zeros_like(z), torch.full_like(z, math.pi))

    def iris_back_z(self, r: torch.Tensor) -> torch.Tensor:
        b = lambda x: self._b(x, r)  # noqa: E731
        return b(self.z_ib) - (r - b(self.r_pupil)) * b(self.iris_slope)

    def inner_wall_z(self, r: torch.Tensor) -> torch.Tensor:
        """z of the inner surface of the corneoscleral shell (front half) at cylindrical radius r."""
        b = lambda x: self._b(x, r)  # noqa: E731
        r_l, r_lw = b(self.r_l), b(self.r_l + self.w_l)
        cornea = self.cornea_posterior_z(torch.minimum(r, r_l))
        limbus = self.limbus_floor_z(torch.clamp(r, min=r_l, max=r_lw))
        alpha = self.sclera_inner_alpha_at_r(torch.maximum(r, r_lw))
        sclera = (b(self.R_g) - self.sclera_thickness(alpha)) * torch.cos(alpha)
        return torch.where(r <= r_l, cornea, torch.where(r <= r_lw, limbus, sclera))

    def lens_anterior_z(self, r: torch.Tensor) -> torch.Tensor:
        b = lambda x: self._b(x, r)  # noqa: E731
        return b(self.z_la) - b(self.R_la) + torch.sqrt(torch.clamp(b(self.R_la) ** 2 - r**2, min=0.0))

    def lens_posterior_z(self, r: torch.Tensor) -> torch.Tensor:
        b = lambda x: self._b(x, r)  # noqa: E731
        return b(self.z_lp) + b(self.R_lp) - torch.sqrt(torch.clamp(b(self.R_lp) ** 2 - r**2, min=0.0))

    def surface_distance(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance (m) from points (B, N, 3) to the eye's outer surface: positive outside.

        The outer surface is the union of the globe and the corneal sphere's cap; the minimum of the two
        spheres' signed distances is exact outside the eye (and a close bound inside).
        """
        b = lambda x: self._b(x, points[..., 0])  # noqa: E731
        d_globe = torch.linalg.vector_norm(points, dim=-1) - b(self.R_g)
        centre = torch.zeros_like(points)
        centre[..., 2] = b(self.z_ca)
        d_cornea = torch.linalg.vector_norm(points - centre, dim=-1) - b(self.R_a)
        return torch.minimum(d_globe, d_cornea)


def _smoothstep(x: torch.Tensor) -> torch.Tensor:
    x = torch.clamp(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _bisect(fn, target, lo, hi, iters: int = 60):
    """Solve fn(x) = target for x in [lo, hi], fn increasing, elementwise."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        below = fn(mid) < target
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _solve_lens_posterior_radius(T, R_a, r_e):
    sag_a = R_a - math.sqrt(R_a**2 - r_e**2)
    sag_p = T - sag_a
    if sag_p <= 0 or sag_p >= r_e:
        raise ValueError(
            f"lens thickness {T * 1e3:.2f} mm and diameter {2 * r_e * 1e3:.2f} mm give no posterior lens surface"
        )
    return (r_e**2 + sag_p**2) / (2 * sag_p), sag_a


def build_geometry(
    params: EyeParams | Sequence[EyeParams],
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> EyeGeometry:
    """Derive the batched geometry (metres) of one or several eyes."""
    plist = [params] if isinstance(params, EyeParams) else list(params)
    if not plist:
        raise ValueError("build_geometry needs at least one EyeParams")
    cols: dict[str, list] = {f.name: [] for f in fields(EyeGeometry)}
    for p in plist:
        derived = _derive_one(p)
        for k, v in derived.items():
            cols[k].append(v)
    out = {}
    for f in fields(EyeGeometry):
        vals = cols[f.name]
        if f.name == "vessel_paths":
            out[f.name] = vals
        elif f.name == "seg_is_vein":
            out[f.name] = torch.as_tensor(np.stack(vals), dtype=torch.bool, device=device)
        else:
            out[f.name] = torch.as_tensor(
                np.stack(vals) if isinstance(vals[0], np.ndarray) else np.array(vals), dtype=dtype, device=device
            )
    geo = EyeGeometry(**out)
    _finish_floor_heights(geo, plist)
    return geo


def sample_eye_params(rng: np.random.Generator, fixed: Mapping[str, Any] | None = None) -> EyeParams:
    """Draw every dimension uniformly inside its published range (domain randomisation), ``fixed`` fields kept at
    the given values; combinations whose parts would intersect (say a large pupil over a wide lens in a shallow
    chamber) are redrawn."""
    for _ in range(100):
        candidate = EyeParams.draw(rng, fixed)
        try:
            build_geometry(candidate, dtype=torch.float64)
        except ValueError:
            continue
        return candidate
    raise ValueError(f"no consistent eye found within the ranges with fixed={dict(fixed or {})}")


def _derive_one(p: EyeParams) -> dict:
    r_l = p.cornea_diameter_mm / 2 * MM
    R_a = p.cornea_anterior_radius_mm * MM
    w_l = p.limbus_width_mm * MM
    sag_a = R_a - math.sqrt(R_a**2 - r_l**2)
    # Axial length = apex height + R_g, apex height = sqrt(R_g^2 - r_l^2) + sag_a (cornea meets globe at r_l).
    S = p.axial_length_mm * MM - sag_a
    R_g = (S**2 + r_l**2) / (2 * S)
    z_ca = math.sqrt(R_g**2 - r_l**2) + sag_a - R_a
    apex = z_ca + R_a
    alpha_lw = math.asin((r_l + w_l) / R_g)

    t_c = p.cornea_central_thickness_mm * MM
    z_la = apex - t_c - p.anterior_chamber_depth_mm * MM
    R_la = p.lens_anterior_radius_mm * MM
    T = p.lens_thickness_mm * MM
    r_le = p.lens_diameter_mm / 2 * MM
    R_lp, sag_la = _solve_lens_posterior_radius(T, R_la, r_le)
    r_pupil = p.pupil_diameter_mm / 2 * MM
    z_ib = z_la - R_la + math.sqrt(R_la**2 - r_pupil**2)  # the pupil margin rests on the lens

    off = math.radians(p.optic_nerve_offset_deg)
    nerve_dir = np.array(
        [math.sin(off) * math.cos(OPTIC_NERVE_AZIMUTH), math.sin(off) * math.sin(OPTIC_NERVE_AZIMUTH), -math.cos(off)]
    )

    layout = vessel_layout(p.vessel_seed)
    paths, seg_a, seg_b, seg_r, seg_v = _vessel_segments(layout, R_g, r_l, alpha_lw)

    return dict(
        R_g=R_g,
        r_l=r_l,
        w_l=w_l,
        R_a=R_a,
        z_ca=z_ca,
        t_c=t_c,
        t_p=p.cornea_peripheral_thickness_mm * MM,
        t_epi=p.epithelium_thickness_mm * MM,
        t_bow=p.bowman_thickness_mm * MM,
        t_des=p.descemet_endothelium_thickness_mm * MM,
        ts_lim=p.sclera_thickness_limbus_mm * MM,
        ts_eq=p.sclera_thickness_equator_mm * MM,
        ts_post=p.sclera_thickness_posterior_mm * MM,
        alpha_lw=alpha_lw,
        z_lim0=0.0,
        z_lim1=0.0,  # filled in by _finish_floor_heights (needs the profile solvers)
        z_ib=z_ib,
        iris_slope=0.0,
        t_iris=p.iris_thickness_mm * MM,
        r_pupil=r_pupil,
        r_iris=p.iris_diameter_mm / 2 * MM,
        z_la=z_la,
        R_la=R_la,
        z_lp=z_la - T,
        R_lp=R_lp,
        r_le=r_le,
        z_le=z_la - sag_la,
        t_cap=p.lens_capsule_thickness_mm * MM,
        nerve_dir=nerve_dir,
        nerve_r=p.optic_nerve_diameter_mm / 2 * MM,
        nerve_s0=0.0,
        nerve_s1=R_g + OPTIC_NERVE_LENGTH_MM * MM,
        seg_a=seg_a,
        seg_b=seg_b,
        seg_radius=seg_r,
        seg_is_vein=seg_v,
        vessel_paths=paths,
    )


def _finish_floor_heights(geo: EyeGeometry, plist: Sequence[EyeParams]) -> None:
    """Quantities that need the profile solvers: limbus floor ends, optic disc depth; checks the iris fits."""
    dt = geo.R_g.dtype
    r_l = geo.r_l[:, None]
    geo.z_lim0 = geo.cornea_posterior_z(r_l)[:, 0]
    alpha1 = geo.sclera_inner_alpha_at_r((geo.r_l + geo.w_l)[:, None])
    geo.z_lim1 = ((geo.R_g[:, None] - geo.sclera_thickness(alpha1)) * torch.cos(alpha1))[:, 0]
    alpha_n = torch.acos(-geo.nerve_dir[:, 2:3].to(dt))  # polar angle of the nerve axis
    geo.nerve_s0 = (geo.R_g[:, None] - geo.sclera_thickness(alpha_n))[:, 0]
    # Tilt the iris just enough for the front of its root to stay IRIS_ROOT_CLEARANCE under the wall.
    wall = geo.inner_wall_z(geo.r_iris[:, None])[:, 0]
    drop = geo.z_ib + geo.t_iris - (wall - IRIS_ROOT_CLEARANCE_MM * MM)
    geo.iris_slope = torch.clamp(drop / (geo.r_iris - geo.r_pupil), min=0.0)
    # Both the iris's back and the lens's front fall with r: compare where the lens ends under the iris.
    r_check = torch.minimum(geo.r_iris, geo.r_le)[:, None]
    gap = (geo.iris_back_z(r_check) - geo.lens_anterior_z(r_check))[:, 0]
    for i, p in enumerate(plist):
        if gap[i] < 0 or geo.iris_slope[i] > 0.5:
            raise ValueError(
                f"iris_diameter_mm={p.iris_diameter_mm} does not fit between the lens and the globe's wall "
                "for these dimensions"
            )


def _vessel_segments(layout, R_g, r_l, alpha_lw):
    """Place the normalised vessel layout on this globe: polylines (for meshes) and segments (for labels)."""
    paths = []
    # Limbal arcade: a closed wavy ring just outside the clear cornea, on the globe's surface.
    r_arc = r_l + (ARCADE_OFFSET_MM + layout["arcade_wiggle_mm"] * 0.5) * MM
    rho = R_g + VESSEL_RISE * ARCADE_RADIUS_MM * MM
    phi = layout["arcade_phi"]
    z = np.sqrt(rho**2 - r_arc**2)
    arc = np.stack([r_arc * np.cos(phi), r_arc * np.sin(phi), z], axis=1)
    paths.append((arc, ARCADE_RADIUS_MM * MM, False, True))
    # Episcleral vessels: from the arcade toward the equator, running posteriorly over the sclera.
    alpha_start = math.asin((r_l + ARCADE_OFFSET_MM * MM) / R_g)
    for phis, reach, vein in zip(layout["phi"], layout["reach"], layout["is_vein"]):
        radius = (VEIN_RADIUS_MM if vein else ARTERY_RADIUS_MM) * MM
        rho = R_g + VESSEL_RISE * radius
        alpha = alpha_start + np.linspace(0.0, 1.0, SEGMENTS_PER_VESSEL + 1) * reach * (
            math.radians(70.0) - alpha_start
        )
        pts = np.stack(
            [rho * np.sin(alpha) * np.cos(phis), rho * np.sin(alpha) * np.sin(phis), rho * np.cos(alpha)], axis=1
        )
        paths.append((pts, radius, bool(vein), False))
    seg_a, seg_b, seg_r, seg_v = [], [], [], []
    for pts, radius, vein, _closed in paths:
        seg_a.append(pts[:-1])
        seg_b.append(pts[1:])
        seg_r.append(np.full(len(pts) - 1, radius))
        seg_v.append(np.full(len(pts) - 1, vein))
    return paths, np.concatenate(seg_a), np.concatenate(seg_b), np.concatenate(seg_r), np.concatenate(seg_v)
