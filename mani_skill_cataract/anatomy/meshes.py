"""Meshes of every part of the eye at two levels of detail, and their procedural textures.

Each tissue's mesh is the surface of revolution of its region in the (r, z) half plane, sampled from the
same functions as :func:`~mani_skill_cataract.anatomy.labels.tissue_at` (vessels are swept tubes, the
optic nerve a cylinder), so meshes and labels agree up to the sampling. Profiles include the points the
anatomy is quoted at (apex, 4 mm pachymetry ring, limbus, lens poles), so measured dimensions are exact
at the vertices.

Levels of detail:

- ``low_poly``: a few thousand triangles in all, flat shading, flat colours, no textures;
- ``high_poly``: smooth, well over 100k triangles in all, UV-mapped procedural textures (iris fibres and
  pupil ruff, scleral capillaries, limbal palisades and shading).

Two sets per level, in ``assets/eye/<stage>/``:

- ``tissue/<part>.glb``: closed solids of every tissue (labels of :class:`Tissue`), for measurement, label
  checks and voxelisation;
- ``render/<part>.glb``: the surfaces the cameras draw, only what can be seen (the outer face of the sclera
  above the drape, the top of the limbus and iris, the lens in the pupil), so that rendering on a software
  rasteriser costs little; their shading (smooth, textured) is the stage's.

The cornea is transparent in life. Sensor cameras use SAPIEN's "minimal" shader, which ignores alpha, so
the drawn cornea is not the whole corneal surface but its visible cues: the grey peripheral band that meets
the limbus and the microscope's light reflex at the apex. The iris and pupil show through the clear centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from mani_skill_cataract.anatomy.geometry import MM, EyeGeometry, build_geometry
from mani_skill_cataract.anatomy.labels import Tissue
from mani_skill_cataract.anatomy.params import PERIPHERAL_PACHYMETRY_RADIUS_MM, EyeParams

STAGES = ("low_poly", "high_poly")


@dataclass(frozen=True)
class Detail:
    """Sampling of one level of detail."""

    azimuth: int  # segments around the optical axis
    cornea_arc: int  # samples along each corneal surface
    sclera_arc: int
    limbus_arc: int
    iris_radial: int
    lens_arc: int
    tube_sides: int
    tube_stride: int  # use every n-th vessel path point
    smooth: bool
    textured: bool
    render_azimuth: int  # the drawn surfaces: only what a camera can see, sampled for rendering speed
    render_arc: int


DETAIL = {
    "low_poly": Detail(
        azimuth=18,
        cornea_arc=4,
        sclera_arc=10,
        limbus_arc=3,
        iris_radial=1,
        lens_arc=4,
        tube_sides=3,
        tube_stride=3,
        smooth=False,
        textured=False,
        render_azimuth=18,
        render_arc=2,
    ),
    "high_poly": Detail(
        azimuth=192,
        cornea_arc=40,
        sclera_arc=64,
        limbus_arc=16,
        iris_radial=24,
        lens_arc=32,
        tube_sides=4,
        tube_stride=1,
        smooth=True,
        textured=True,
        render_azimuth=64,
        render_arc=4,
    ),
}

# Width of the grey peripheral corneal band drawn for the sensor cameras, and the light reflex's radius.
CORNEA_BAND_MM = 0.8
REFLEX_RADIUS_MM = 0.22
# The surgical drape meets the globe here (height above the globe's centre); the sclera below is not drawn.
DRAPE_HEIGHT_M = 0.004

# Parts that are drawn, with their look. Colours are linear RGBA; textures are written by write_textures.
APPEARANCE = {
    "cornea": dict(base_color=(0.50, 0.56, 0.62, 1.0), roughness=0.05, metallic=0.0, texture="cornea.png"),
    "limbus": dict(base_color=(0.78, 0.76, 0.76, 1.0), roughness=0.35, metallic=0.0, texture="limbus.png"),
    "sclera": dict(base_color=(0.93, 0.88, 0.85, 1.0), roughness=0.45, metallic=0.0, texture="sclera.png"),
    "iris": dict(base_color=(0.36, 0.22, 0.12, 1.0), roughness=0.7, metallic=0.0, texture="iris.png"),
    "lens": dict(base_color=(0.06, 0.015, 0.01, 1.0), roughness=0.1, metallic=0.0, texture=None),
    "artery": dict(base_color=(0.75, 0.06, 0.06, 1.0), roughness=0.4, metallic=0.0, texture=None),
    "vein": dict(base_color=(0.45, 0.04, 0.08, 1.0), roughness=0.4, metallic=0.0, texture=None),
}
# The whole anterior corneal surface as faint glass, drawn only for the human view (its "default" shader blends).
GLASS_APPEARANCE = dict(base_color=(0.85, 0.92, 1.0, 0.12), roughness=0.03, metallic=0.0, texture=None)

# Which mesh each drawn part uses (the vessels are drawn with their tissue tubes).
RENDER_MESH = {part: f"render/{part}" for part in ("cornea", "limbus", "sclera", "iris", "lens")}
RENDER_MESH.update(artery="tissue/artery", vein="tissue/vein")
RENDERED_PARTS = tuple(APPEARANCE)
assert set(RENDER_MESH) == set(RENDERED_PARTS)

# Tissue meshes: file name -> label.
TISSUE_PARTS = {
    "cornea_epithelium": Tissue.CORNEA_EPITHELIUM,
    "cornea_bowman": Tissue.CORNEA_BOWMAN,
    "cornea_stroma": Tissue.CORNEA_STROMA,
    "cornea_endothelium": Tissue.CORNEA_ENDOTHELIUM,
    "limbus": Tissue.LIMBUS,
    "sclera": Tissue.SCLERA,
    "vein": Tissue.VEIN,
    "artery": Tissue.ARTERY,
    "iris": Tissue.IRIS,
    "aqueous": Tissue.AQUEOUS,
    "lens_capsule": Tissue.LENS_CAPSULE,
    "lens": Tissue.LENS,
    "vitreous": Tissue.VITREOUS,
    "optic_nerve": Tissue.OPTIC_NERVE,
}


# ---------------------------------------------------------------------------------------------------------
def _np(fn, *args):
    """Evaluate a batched-geometry function of (1, N) tensors on numpy arrays."""
    out = fn(*[torch.as_tensor(np.asarray(a, dtype=np.float64))[None] for a in args])
    return out[0].numpy()


def _grid_with(lo: float, hi: float, n: int, keep=()) -> np.ndarray:
    """n+1 samples from lo to hi, with the values in ``keep`` inserted exactly."""
    xs = np.linspace(lo, hi, n + 1)
    extra = [k for k in keep if lo < k < hi]
    return np.unique(np.concatenate([xs, extra]))


def revolve(
    profile: np.ndarray, closed: bool, azimuth: int, v: np.ndarray | None = None, smooth: bool = True
) -> trimesh.Trimesh:
    """Surface of revolution of a (K, 2) polyline of (r, z) about the z axis.

    An open polyline whose ends lie on the axis gives a closed genus-0 surface; a closed polygon off the
    axis gives a torus. ``v`` (K,) is the texture coordinate along the profile (u runs around the axis).
    """
    pts = np.asarray(profile, dtype=np.float64)
    if closed:
        pts = np.concatenate([pts, pts[:1]])
        v = None if v is None else np.concatenate([v, v[:1]])
    K = len(pts)
    phi = np.linspace(0.0, 2 * np.pi, azimuth + 1)
    r, z = pts[:, 0:1], pts[:, 1:2]
    verts = np.stack([r * np.cos(phi), r * np.sin(phi), np.broadcast_to(z, (K, azimuth + 1))], axis=-1).reshape(-1, 3)
    verts[np.abs(verts) < 1e-15] = 0.0
    idx = np.arange(K * (azimuth + 1)).reshape(K, azimuth + 1)
    a, b = idx[:-1, :-1], idx[1:, :-1]
    c, d = idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    uv = None
    if v is not None:
        uu, vv = np.meshgrid(phi / (2 * np.pi), v)
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    mesh = _finish(verts, faces, uv, smooth)
    return mesh


def _finish(verts, faces, uv, smooth) -> trimesh.Trimesh:
    tri = verts[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    faces = faces[area2 > 1e-18]
    visual = trimesh.visual.TextureVisuals(uv=uv) if uv is not None else None
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, visual=visual, process=False)
    welded = weld(mesh)
    if welded.is_watertight and welded.volume < 0:
        mesh.faces = mesh.faces[:, ::-1]
    if not smooth:
        mesh = flat_shaded(mesh)
    return mesh


def weld(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The watertight solid behind a mesh whose seam and poles carry duplicate vertices."""
    out = trimesh.Trimesh(vertices=mesh.vertices.copy(), faces=mesh.faces.copy(), process=False)
    out.merge_vertices(merge_tex=True, merge_norm=True, digits_vertex=12)
    out.remove_unreferenced_vertices()
    return out


def flat_shaded(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """One vertex per face corner, so every face shades flat (the low-poly look)."""
    verts = mesh.vertices[mesh.faces].reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    uv = None
    if isinstance(mesh.visual, trimesh.visual.TextureVisuals) and mesh.visual.uv is not None:
        uv = mesh.visual.uv[mesh.faces].reshape(-1, 2)
    out = trimesh.Trimesh(
        vertices=verts,
        faces=faces,
        visual=trimesh.visual.TextureVisuals(uv=uv) if uv is not None else None,
        process=False,
    )
    return out


def tube(points: np.ndarray, radius: float, sides: int, closed_loop: bool) -> trimesh.Trimesh:
    """A tube of ``sides`` facets swept along a polyline (capped unless it is a closed loop)."""
    pts = np.asarray(points, dtype=np.float64)
    if closed_loop and np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    n = len(pts)
    tangents = np.roll(pts, -1, 0) - np.roll(pts, 1, 0) if closed_loop else np.gradient(pts, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = pts / np.linalg.norm(pts, axis=1, keepdims=True)  # outward from the globe centre: a stable normal
    normal = ref - (ref * tangents).sum(1, keepdims=True) * tangents
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangents, normal)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = (np.cos(ang)[None, :, None] * normal[:, None] + np.sin(ang)[None, :, None] * binormal[:, None]) * radius
    verts = (pts[:, None] + ring).reshape(-1, 3)
    idx = np.arange(n * sides).reshape(n, sides)
    rows = n if closed_loop else n - 1
    faces = []
    for i in range(rows):
        j = (i + 1) % n
        for s in range(sides):
            t = (s + 1) % sides
            faces += [[idx[i, s], idx[j, s], idx[j, t]], [idx[i, s], idx[j, t], idx[i, t]]]
    if not closed_loop:
        verts = np.concatenate([verts, pts[[0, -1]]])
        c0, c1 = len(verts) - 2, len(verts) - 1
        for s in range(sides):
            t = (s + 1) % sides
            faces += [[c0, idx[0, t], idx[0, s]], [c1, idx[-1, s], idx[-1, t]]]
    faces = np.asarray(faces)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    if mesh.volume < 0:
        mesh.faces = mesh.faces[:, ::-1]
    return mesh


# ---------------------------------------------------------------------------------------------------------
def _cornea_surface_curve(geo: EyeGeometry, depth_fn, n: int) -> np.ndarray:
    """(r, z) points of a surface at depth depth_fn(rho_anterior) below the anterior cornea, r in [0, r_l]."""
    R_a, z_ca, r_l = float(geo.R_a[0]), float(geo.z_ca[0]), float(geo.r_l[0])
    theta_edge = _theta_at_r(R_a, depth_fn, r_l)
    theta_p = math.asin(PERIPHERAL_PACHYMETRY_RADIUS_MM * MM / R_a)
    theta = _grid_with(0.0, theta_edge, n, keep=(theta_p,))
    rho = R_a - depth_fn(R_a * np.sin(theta))
    return np.stack([rho * np.sin(theta), z_ca + rho * np.cos(theta)], axis=1)


def _theta_at_r(R_a, depth_fn, r_target) -> float:
    lo, hi = 0.0, math.pi / 2
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        rho = R_a - depth_fn(np.array([R_a * math.sin(mid)]))[0]
        if rho * math.sin(mid) < r_target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _layer_region(top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Polyline axis -> top curve -> wall at r_l -> bottom curve -> axis."""
    return np.concatenate([top, bottom[::-1]])


def profiles(geo: EyeGeometry, detail: Detail) -> dict[str, tuple[np.ndarray, bool, np.ndarray | None]]:
    """(r, z) profiles of every axisymmetric part: name -> (polyline, closed, texture v per point)."""
    g = geo
    f = lambda name: float(getattr(g, name)[0])  # noqa: E731
    thick = lambda rho: _np(g.cornea_thickness, rho)  # noqa: E731
    t_epi, t_bow, t_des = f("t_epi"), f("t_bow"), f("t_des")
    n = detail.cornea_arc
    anterior = _cornea_surface_curve(g, lambda rho: np.zeros_like(rho), n)
    epi = _cornea_surface_curve(g, lambda rho: np.full_like(rho, t_epi), n)
    bow = _cornea_surface_curve(g, lambda rho: np.full_like(rho, t_epi + t_bow), n)
    des = _cornea_surface_curve(g, lambda rho: thick(rho) - t_des, n)
    posterior = _cornea_surface_curve(g, thick, n)
    out = {
        "cornea_epithelium": (_layer_region(anterior, epi), False, None),
        "cornea_bowman": (_layer_region(epi, bow), False, None),
        "cornea_stroma": (_layer_region(bow, des), False, None),
        "cornea_endothelium": (_layer_region(des, posterior), False, None),
    }

    # Limbus: ring under the globe surface between r_l and r_l + w.
    r_l, w, R_g = f("r_l"), f("w_l"), f("R_g")
    rr = np.linspace(r_l, r_l + w, detail.limbus_arc + 1)
    top = np.stack([rr, np.sqrt(R_g**2 - rr**2)], 1)
    floor = np.stack([rr, _np(g.limbus_floor_z, rr)], 1)
    v_lim = np.concatenate([(rr - r_l) / w, (rr[::-1] - r_l) / w])
    out["limbus"] = (np.concatenate([top, floor[::-1]]), True, v_lim)

    # Sclera: inner surface from the back pole to the limbus's posterior edge, the wall, the outer surface back.
    alpha_out0 = math.asin((r_l + w) / R_g)
    alpha_in0 = float(_np(g.sclera_inner_alpha_at_r, np.array([r_l + w]))[0])
    a_out = np.linspace(alpha_out0, math.pi, detail.sclera_arc + 1)
    a_in = np.linspace(math.pi, alpha_in0, detail.sclera_arc + 1)
    rho_in = R_g - _np(g.sclera_thickness, a_in)
    inner = np.stack([rho_in * np.sin(a_in), rho_in * np.cos(a_in)], 1)
    outer = np.stack([R_g * np.sin(a_out), R_g * np.cos(a_out)], 1)
    v_scl = np.concatenate(
        [(a_in - alpha_out0) / (math.pi - alpha_out0), (a_out - alpha_out0) / (math.pi - alpha_out0)]
    )
    out["sclera"] = (np.concatenate([inner, outer]), False, np.clip(v_scl, 0, 1))

    # Iris: a shallow cone, pupil margin to root; texture v = 0 at the pupil, 1 at the root.
    r_p, r_i, t_i = f("r_pupil"), f("r_iris"), f("t_iris")
    ri = np.linspace(r_p, r_i, detail.iris_radial + 1)
    back = _np(g.iris_back_z, ri)
    front = np.stack([ri[::-1], back[::-1] + t_i], 1)
    iris = np.concatenate([np.stack([ri, back], 1), front])
    out["iris"] = (iris, True, np.concatenate([(ri - r_p) / (r_i - r_p), (ri[::-1] - r_p) / (r_i - r_p)]))

    # Lens and capsule.
    t_cap = f("t_cap")
    lens_outer = _lens_curve(g, 0.0, detail.lens_arc)
    lens_inner = _lens_curve(g, t_cap, detail.lens_arc)
    out["lens"] = (lens_inner, False, None)
    out["lens_capsule_outer"] = (lens_outer, False, None)

    # Aqueous: under the cornea, limbus and the front of the sclera down to the lens equator plane, over the lens.
    z_le = f("z_le")
    alpha_eq = float(_np(g.sclera_inner_alpha_at_z, np.array([z_le]))[0])
    a_front = np.linspace(alpha_in0, alpha_eq, max(2, detail.sclera_arc // 4) + 1)
    rho_front = R_g - _np(g.sclera_thickness, a_front)
    front_wall = np.stack([rho_front * np.sin(a_front), rho_front * np.cos(a_front)], 1)
    lens_front = lens_outer[: len(lens_outer) // 2 + 1]  # axis -> equator
    aqueous = np.concatenate([posterior, floor[1:], front_wall[1:], lens_front[::-1]])
    out["aqueous"] = (aqueous, False, None)

    # Vitreous: behind the lens equator plane.
    a_back = np.linspace(alpha_eq, math.pi, detail.sclera_arc + 1)
    rho_back = R_g - _np(g.sclera_thickness, a_back)
    back_wall = np.stack([rho_back * np.sin(a_back), rho_back * np.cos(a_back)], 1)
    lens_back = lens_outer[len(lens_outer) // 2 :]  # equator -> posterior pole
    vitreous = np.concatenate([lens_back[::-1], back_wall])
    out["vitreous"] = (vitreous, False, None)

    return out


def render_profiles(geo: EyeGeometry, detail: Detail) -> dict[str, list[tuple[np.ndarray, np.ndarray, bool]]]:
    """Open (r, z) polylines of the drawn surfaces: name -> pieces of (points, texture v, faces the axis).

    Surfaces are drawn one-sided: most face up and away from the axis, toward the cameras; the pupil's rim
    faces the axis, so it is seen across the pupil.
    """
    g = geo
    f = lambda name: float(getattr(g, name)[0])  # noqa: E731
    n = detail.render_arc
    R_a, z_ca, r_l, w, R_g = f("R_a"), f("z_ca"), f("r_l"), f("w_l"), f("R_g")
    band_r = np.linspace(r_l - CORNEA_BAND_MM * MM, r_l, n + 1)
    band = np.stack([band_r, z_ca + np.sqrt(R_a**2 - band_r**2)], 1)
    reflex_r = np.linspace(0.0, REFLEX_RADIUS_MM * MM, 3)
    reflex = np.stack([reflex_r, z_ca + np.sqrt(R_a**2 - reflex_r**2) + 2e-6], 1)
    glass_r = np.linspace(0.0, r_l, 4 * n + 1)
    glass = np.stack([glass_r, z_ca + np.sqrt(R_a**2 - glass_r**2) + 1e-6], 1)
    rr = np.linspace(r_l, r_l + w, n + 1)
    limbus = np.stack([rr, np.sqrt(R_g**2 - rr**2)], 1)
    a = np.linspace(math.asin((r_l + w) / R_g), math.acos(DRAPE_HEIGHT_M / R_g) + 0.05, 2 * n + 1)
    sclera = np.stack([R_g * np.sin(a), R_g * np.cos(a)], 1)
    r_p, r_i, t_i = f("r_pupil"), f("r_iris"), f("t_iris")
    # The opaque corneal band hides the iris's periphery: drawing it would only cost fill.
    ri = np.linspace(r_p, min(r_i, band_r[0]), n + 1)
    iris_top = np.stack([ri, _np(g.iris_back_z, ri) + t_i], 1)
    back_p = float(_np(g.iris_back_z, np.array([r_p]))[0])
    iris_rim = np.array([[r_p, back_p], [r_p, back_p + t_i]])
    rl = np.linspace(0.0, min(r_p, f("r_le")), n + 1)
    lens = np.stack([rl, _np(g.lens_anterior_z, rl)], 1)
    v = lambda pts, lo, hi: (pts[:, 0] - lo) / (hi - lo)  # noqa: E731
    return {
        "cornea": [(band, v(band, band_r[0], r_l), False), (reflex, np.zeros(len(reflex)), False)],
        "limbus": [(limbus, v(limbus, r_l, r_l + w), False)],
        "sclera": [(sclera, (a - a[0]) / (math.pi - a[0]), False)],
        "iris": [(iris_top, v(iris_top, r_p, r_i), False), (iris_rim, np.zeros(2), True)],
        "lens": [(lens, np.zeros(len(lens)), False)],
        "cornea_glass": [(glass, np.zeros(len(glass)), False)],
    }


def _lens_curve(g: EyeGeometry, inset: float, n: int) -> np.ndarray:
    """Axis (anterior pole) -> equator -> axis (posterior pole), the lens surface moved inward by ``inset``."""
    f = lambda name: float(getattr(g, name)[0])  # noqa: E731
    R_la, R_lp = f("R_la") - inset, f("R_lp") - inset
    c_a, c_p = f("z_la") - f("R_la"), f("z_lp") + f("R_lp")
    # Equator of the inset surfaces: where the two spheres meet.
    z_eq = (R_la**2 - R_lp**2 - c_a**2 + c_p**2) / (2 * (c_p - c_a))
    r_eq = math.sqrt(max(R_la**2 - (z_eq - c_a) ** 2, 0.0))
    ta = np.linspace(0.0, math.asin(min(r_eq / R_la, 1.0)), n + 1)
    tp = np.linspace(math.asin(min(r_eq / R_lp, 1.0)), 0.0, n + 1)
    ant = np.stack([R_la * np.sin(ta), c_a + R_la * np.cos(ta)], 1)
    post = np.stack([R_lp * np.sin(tp), c_p - R_lp * np.cos(tp)], 1)
    return np.concatenate([ant, post[1:]])


def build_meshes(params: EyeParams, stage: str) -> dict[str, trimesh.Trimesh]:
    """Meshes of one eye at one level of detail, in metres: ``tissue/<part>`` and ``render/<part>``."""
    if stage not in DETAIL:
        raise ValueError(f"stage={stage!r} is not accepted; use one of {list(DETAIL)}")
    d = DETAIL[stage]
    geo = build_geometry(params, dtype=torch.float64)
    prof = profiles(geo, d)
    meshes: dict[str, trimesh.Trimesh] = {}
    for name in (
        "cornea_epithelium",
        "cornea_bowman",
        "cornea_stroma",
        "cornea_endothelium",
        "limbus",
        "sclera",
        "iris",
        "aqueous",
        "vitreous",
    ):
        pts, closed, v = prof[name]
        meshes[name] = revolve(pts, closed, d.azimuth, v if d.textured else None, d.smooth)
    # The iris floats in the aqueous: its surface, turned inside out, bounds the aqueous too.
    iris_hole = meshes["iris"].copy()
    iris_hole.faces = iris_hole.faces[:, ::-1]
    iris_hole.visual = trimesh.visual.ColorVisuals()
    meshes["aqueous"] = trimesh.util.concatenate([meshes["aqueous"], iris_hole])
    lens_outer = revolve(prof["lens_capsule_outer"][0], False, d.azimuth, None, d.smooth)
    lens_inner = revolve(prof["lens"][0], False, d.azimuth, None, d.smooth)
    meshes["lens"] = lens_inner
    inner_flipped = lens_inner.copy()
    inner_flipped.faces = inner_flipped.faces[:, ::-1]
    meshes["lens_capsule"] = trimesh.util.concatenate([lens_outer, inner_flipped])
    for name, pieces in render_profiles(geo, d).items():
        surfaces = []
        for pts, v, faces_axis in pieces:
            surf = revolve(pts, False, d.render_azimuth, v if d.textured else None, d.smooth)
            centre = surf.triangles_center
            radial = np.concatenate([centre[:, :2], np.zeros((len(centre), 1))], axis=1)
            wanted = -radial if faces_axis else radial + np.array([0.0, 0.0, 1e-3])
            if (surf.face_normals * wanted).sum(1).mean() < 0:
                surf.faces = surf.faces[:, ::-1]
            surfaces.append(surf)
        meshes[f"render/{name}"] = trimesh.util.concatenate(surfaces)
    for kind in ("artery", "vein"):
        parts = []
        for pts, radius, is_vein, closed in geo.vessel_paths[0]:
            if is_vein != (kind == "vein"):
                continue
            path = pts[:: d.tube_stride]
            if not np.allclose(path[-1], pts[-1]):  # keep the path's end (a closed loop's end is its start)
                path = np.concatenate([path, pts[-1:]])
            parts.append(tube(path, radius, d.tube_sides, closed))
        mesh = trimesh.util.concatenate(parts)
        meshes[kind] = mesh if d.smooth else flat_shaded(mesh)

    n_dir = geo.nerve_dir[0].numpy()
    s0, s1, r_n = float(geo.nerve_s0[0]), float(geo.nerve_s1[0]), float(geo.nerve_r[0])
    nerve = trimesh.creation.cylinder(radius=r_n, height=s1 - s0, sections=64 if d.smooth else 8)
    align = trimesh.geometry.align_vectors([0, 0, 1], n_dir)
    align[:3, 3] = n_dir * (s0 + s1) / 2
    nerve.apply_transform(align)
    meshes["optic_nerve"] = nerve if d.smooth else flat_shaded(nerve)
    return {(k if k.startswith("render/") else f"tissue/{k}"): m for k, m in meshes.items()}


def write_meshes(meshes: dict[str, trimesh.Trimesh], folder: Path) -> list[Path]:
    """Write ``build_meshes`` output as ``folder/<set>/<part>.glb``; returns the paths written."""
    written = []
    for key, mesh in sorted(meshes.items()):
        path = folder / f"{key}.glb"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(mesh.export(file_type="glb"))
        written.append(path)
    return written


# ---------------------------------------------------------------------------------------------------------
def _smooth_noise(rng, shape, scale):
    """Band-limited noise: random values on a coarse grid, bilinearly upsampled (seamless in u)."""
    h, w = shape
    gh, gw = max(2, h // scale), max(2, w // scale)
    grid = rng.standard_normal((gh + 1, gw))
    grid = np.concatenate([grid, grid[:, :1]], axis=1)
    y = np.linspace(0, gh, h)
    x = np.linspace(0, gw, w, endpoint=False)
    y0, x0 = np.floor(y).astype(int).clip(0, gh - 1), np.floor(x).astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    g = grid
    return (
        g[y0][:, x0] * (1 - fy) * (1 - fx)
        + g[y0 + 1][:, x0] * fy * (1 - fx)
        + g[y0][:, x0 + 1] * (1 - fy) * fx
        + g[y0 + 1][:, x0 + 1] * fy * fx
    )


def texture_images(seed: int = 11) -> dict[str, np.ndarray]:
    """Procedural RGBA textures (uint8), u around the axis (columns), v along the profile (rows)."""
    rng = np.random.default_rng(seed)
    out = {}

    # Iris: radial fibres, crypts, collarette, dark pupil ruff and a darker outer rim.
    h, w = 256, 1024
    v = np.linspace(0, 1, h)[:, None]
    u = np.linspace(0, 1, w, endpoint=False)[None, :]
    fibres = sum(
        np.sin(2 * np.pi * (k * u + 0.15 * _smooth_noise(rng, (h, w), 32))) / k**0.5 for k in (61, 97, 149, 233)
    )
    crypts = np.clip(_smooth_noise(rng, (h, w), 8), 0.8, 3.0) - 0.8
    collarette = np.exp(-(((v - 0.33) / 0.04) ** 2))
    base = np.array([0.42, 0.26, 0.13])
    shade = 0.85 + 0.08 * fibres - 0.35 * crypts + 0.25 * collarette - 0.45 * np.exp(-(((1 - v) / 0.08) ** 2))
    shade = np.where(v < 0.035, 0.18, shade)  # pupil ruff
    out["iris.png"] = _rgba(base[None, None] * shade[..., None])

    # Sclera: white with pink tint, fine capillaries densest near the limbus (v = 0).
    h, w = 512, 1024
    img = np.ones((h, w, 3)) * np.array([0.94, 0.89, 0.86])
    img *= (1 + 0.03 * _smooth_noise(rng, (h, w), 16))[..., None]
    for _ in range(220):
        x, y = rng.uniform(0, w), abs(rng.normal(0, 0.12)) * h
        ang = np.pi / 2 + rng.normal(0, 0.5)
        for _step in range(int(rng.uniform(20, 90))):
            xi, yi = int(x) % w, int(y)
            if not 0 <= yi < h:
                break
            img[yi, xi] = img[yi, xi] * 0.55 + np.array([0.8, 0.12, 0.12]) * 0.45
            ang += rng.normal(0, 0.25)
            x, y = x + math.cos(ang), y + math.sin(ang)
    out["sclera.png"] = _rgba(img)

    # Limbus: grey-blue translucent front edge fading to white, with the radial palisades of Vogt.
    h, w = 64, 1024
    v = np.linspace(0, 1, h)[:, None]
    u = np.linspace(0, 1, w, endpoint=False)[None, :]
    palisade = 0.5 + 0.5 * np.sin(2 * np.pi * (180 * u + 0.3 * _smooth_noise(rng, (h, w), 8)))
    front = np.array([0.55, 0.6, 0.66])
    back = np.array([0.92, 0.88, 0.86])
    s = (v**0.7)[..., None]
    img = np.broadcast_to(front * (1 - s) + back * s, (h, w, 3)).copy()
    img *= (1 - 0.08 * palisade * np.exp(-v / 0.5))[..., None]
    out["limbus.png"] = _rgba(img)

    # Cornea band: the iris's rim seen through the cornea at its inner edge, greying toward the limbus (the
    # limbal haze). Opaque: the "minimal" shader blends any alpha with the background, not with the iris.
    h, w = 32, 512
    v = np.linspace(0, 1, h)[:, None, None] ** 1.5
    img = np.broadcast_to(np.array([0.30, 0.19, 0.10]) * (1 - v) + np.array([0.58, 0.63, 0.68]) * v, (h, w, 3))
    out["cornea.png"] = _rgba(img)
    return out


def _rgba(rgb: np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
    rgb = np.clip(rgb, 0, 1)
    a = np.ones(rgb.shape[:2]) if alpha is None else alpha
    return (np.concatenate([rgb, a[..., None]], axis=-1) * 255 + 0.5).astype(np.uint8)
