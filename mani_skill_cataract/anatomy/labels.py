"""Tissue labels of world points: the one definition the meshes, the voxel model and the metrics share."""

from __future__ import annotations

import enum

import torch

from mani_skill_cataract.anatomy.geometry import MM, VEIN_RADIUS_MM, VESSEL_RISE, EyeGeometry


class Tissue(enum.IntEnum):
    """Tissue label of a point. Values are stable: they are stored in voxel grids and trajectories."""

    AIR = 0
    CORNEA_EPITHELIUM = 1
    CORNEA_BOWMAN = 2
    CORNEA_STROMA = 3
    CORNEA_ENDOTHELIUM = 4  # Descemet's membrane and the endothelium
    LIMBUS = 5
    SCLERA = 6
    VEIN = 7  # episcleral / conjunctival veins
    ARTERY = 8  # episcleral / conjunctival arteries and the limbal arcade
    IRIS = 9
    AQUEOUS = 10  # anterior and posterior chambers
    LENS_CAPSULE = 11
    LENS = 12
    VITREOUS = 13
    OPTIC_NERVE = 14


CORNEA_LAYERS = (Tissue.CORNEA_EPITHELIUM, Tissue.CORNEA_BOWMAN, Tissue.CORNEA_STROMA, Tissue.CORNEA_ENDOTHELIUM)

# Points further than this from the globe's surface cannot be inside a vessel (largest radius + rise).
_VESSEL_BAND_M = VEIN_RADIUS_MM * (1 + VESSEL_RISE) * MM * 1.05
_VESSEL_CHUNK = 8192


def tissue_at(geo: EyeGeometry, points: torch.Tensor) -> torch.Tensor:
    """Labels (uint8, values of :class:`Tissue`) of points in metres.

    ``points`` is (B, N, 3) for B eyes, or (N, 3) when the geometry holds one eye. The result has the
    points' leading shape. Runs on the geometry's device.
    """
    squeeze = points.dim() == 2
    if squeeze:
        if geo.batch_size != 1:
            raise ValueError(f"points of shape {tuple(points.shape)} need a batch dimension for {geo.batch_size} eyes")
        points = points[None]
    if points.shape[0] != geo.batch_size or points.shape[-1] != 3:
        raise ValueError(f"points must be (B={geo.batch_size}, N, 3); got {tuple(points.shape)}")
    p = points.to(device=geo.device, dtype=geo.R_g.dtype)
    b = lambda x: x[:, None]  # noqa: E731
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = torch.sqrt(x * x + y * y)
    dist_o = torch.linalg.norm(p, dim=-1)
    dist_a = torch.sqrt(r * r + (z - b(geo.z_ca)) ** 2)

    labels = torch.zeros(p.shape[:-1], dtype=torch.uint8, device=p.device)
    in_globe = dist_o < b(geo.R_g)
    in_cap = (dist_a < b(geo.R_a)) & (z > b(geo.z_ca))
    inside = in_globe | in_cap

    # Cornea: depth below the anterior surface against the thickness at the anterior point on that normal.
    cornea_zone = inside & (r <= b(geo.r_l)) & (z > b(geo.z_ca))
    depth = b(geo.R_a) - dist_a
    rho_anterior = r * b(geo.R_a) / torch.clamp(dist_a, min=1e-12)
    thickness = geo.cornea_thickness(rho_anterior)
    cornea = cornea_zone & (depth <= thickness)

    front_ring = inside & (z > 0) & (r > b(geo.r_l)) & (r <= b(geo.r_l + geo.w_l))
    limbus = front_ring & (z >= geo.limbus_floor_z(torch.clamp(r, max=b(geo.r_l + geo.w_l))))

    alpha = torch.atan2(r, z)
    sclera_shell = inside & (b(geo.R_g) - dist_o <= geo.sclera_thickness(alpha))
    sclera = sclera_shell & ~((z > 0) & (r <= b(geo.r_l + geo.w_l)))

    interior = inside & ~cornea & ~limbus & ~sclera
    labels[interior & (z >= b(geo.z_le))] = Tissue.AQUEOUS
    labels[interior & (z < b(geo.z_le))] = Tissue.VITREOUS

    in_lens = interior & (z <= geo.lens_anterior_z(r)) & (z >= geo.lens_posterior_z(r)) & (r <= b(geo.r_le))
    lens_c_a = b(geo.z_la - geo.R_la)
    lens_c_p = b(geo.z_lp + geo.R_lp)
    nucleus = (torch.sqrt(r * r + (z - lens_c_a) ** 2) <= b(geo.R_la - geo.t_cap)) & (
        torch.sqrt(r * r + (z - lens_c_p) ** 2) <= b(geo.R_lp - geo.t_cap)
    )
    labels[in_lens] = Tissue.LENS_CAPSULE
    labels[in_lens & nucleus] = Tissue.LENS

    iris = (
        interior
        & (r >= b(geo.r_pupil))
        & (r <= b(geo.r_iris))
        & (z >= geo.iris_back_z(r))
        & (z <= geo.iris_back_z(r) + b(geo.t_iris))
    )
    labels[iris] = Tissue.IRIS

    labels[sclera] = Tissue.SCLERA
    labels[limbus] = Tissue.LIMBUS
    labels[cornea] = Tissue.CORNEA_STROMA
    labels[cornea & (depth <= b(geo.t_epi + geo.t_bow))] = Tissue.CORNEA_BOWMAN
    labels[cornea & (depth <= b(geo.t_epi))] = Tissue.CORNEA_EPITHELIUM
    labels[cornea & (depth > thickness - b(geo.t_des))] = Tissue.CORNEA_ENDOTHELIUM

    # Optic nerve: a cylinder through the back of the sclera and out of the globe.
    s = (p * geo.nerve_dir[:, None, :].to(p.dtype)).sum(-1)
    radial = torch.linalg.norm(p - s[..., None] * geo.nerve_dir[:, None, :].to(p.dtype), dim=-1)
    nerve = ~interior & (s >= b(geo.nerve_s0)) & (s <= b(geo.nerve_s1)) & (radial <= b(geo.nerve_r))
    labels[nerve] = Tissue.OPTIC_NERVE

    _label_vessels(geo, p, dist_o, labels)
    return labels[0] if squeeze else labels


def _label_vessels(geo: EyeGeometry, p: torch.Tensor, dist_o: torch.Tensor, labels: torch.Tensor) -> None:
    near = (dist_o - geo.R_g[:, None]).abs() <= _VESSEL_BAND_M
    env_idx, pt_idx = torch.nonzero(near, as_tuple=True)
    seg_a, seg_b = geo.seg_a.to(p.dtype), geo.seg_b.to(p.dtype)
    radius = geo.seg_radius.to(p.dtype)
    seg_lo = torch.minimum(seg_a, seg_b) - radius[..., None]
    seg_hi = torch.maximum(seg_a, seg_b) + radius[..., None]
    for start in range(0, env_idx.numel(), _VESSEL_CHUNK):
        e = env_idx[start : start + _VESSEL_CHUNK]
        n = pt_idx[start : start + _VESSEL_CHUNK]
        q = p[e, n]
        # Only segments whose bounding boxes meet the chunk's: points arrive in spatially coherent runs.
        envs = torch.unique(e)
        lo, hi = q.amin(0), q.amax(0)
        cand = ((seg_lo[envs] <= hi) & (seg_hi[envs] >= lo)).all(-1).any(0)
        if not bool(cand.any()):
            continue
        a, bb = seg_a[e][:, cand], seg_b[e][:, cand]  # (K, M', 3)
        ab = bb - a
        t = torch.clamp(((q[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-20), 0.0, 1.0)
        d = torch.linalg.norm(q[:, None] - (a + t[..., None] * ab), dim=-1) - radius[e][:, cand]
        dmin, which = d.min(dim=1)
        hit = dmin <= 0
        if hit.any():
            vein = geo.seg_is_vein[e[hit]][:, cand][torch.arange(int(hit.sum()), device=p.device), which[hit]]
            labels[e[hit], n[hit]] = torch.where(
                vein,
                torch.tensor(int(Tissue.VEIN), dtype=torch.uint8, device=p.device),
                torch.tensor(int(Tissue.ARTERY), dtype=torch.uint8, device=p.device),
            )
