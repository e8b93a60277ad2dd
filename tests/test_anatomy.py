"""The parametric eye: dimensions, label function, and the generated meshes agree with each other."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from mani_skill_cataract.anatomy import EyeParams, Tissue, build_geometry, tissue_at
from mani_skill_cataract.anatomy.geometry import sample_eye_params
from mani_skill_cataract.anatomy.meshes import STAGES, TISSUE_PARTS, weld
from mani_skill_cataract.anatomy.params import PERIPHERAL_PACHYMETRY_RADIUS_MM
from mani_skill_cataract.paths import EYE_ASSET_DIR

MM = 1e-3


def load(stage: str, part: str) -> trimesh.Trimesh:
    mesh = trimesh.load(EYE_ASSET_DIR / stage / "tissue" / f"{part}.glb", force="mesh")
    return weld(mesh)


def axis_hits(mesh: trimesh.Trimesh, x: float = 0.0, y: float = 1e-7) -> np.ndarray:
    """z of every crossing of the vertical line through (x, y) with the mesh, descending."""
    loc, _, _ = mesh.ray.intersects_location([[x, y, 0.05]], [[0, 0, -1]], multiple_hits=True)
    return np.sort(loc[:, 2])[::-1]


# ---------------------------------------------------------------------------------------------- params
def test_defaults_lie_inside_their_published_ranges():
    p = EyeParams()
    for f in dataclasses.fields(p):
        lo, hi = f.metadata["range"]
        assert lo <= getattr(p, f.name) <= hi, f.name
        assert f.metadata["doc"]


def test_out_of_range_and_unknown_parameters_are_rejected_by_name():
    with pytest.raises(ValueError, match=r"cornea_central_thickness_mm=0\.7 .*\[0\.52, 0\.55\]"):
        EyeParams(cornea_central_thickness_mm=0.7)
    with pytest.raises(ValueError, match="unknown eye parameter.*'pupil_mm'.*accepted"):
        EyeParams.from_overrides({"pupil_mm": 7})
    with pytest.raises(ValueError, match="axial_length_mm"):
        EyeParams(axial_length_mm=float("nan"))


def test_sampling_is_seeded_and_stays_in_range():
    a = sample_eye_params(np.random.default_rng(3))
    b = sample_eye_params(np.random.default_rng(3))
    c = sample_eye_params(np.random.default_rng(4))
    assert a == b and a != c
    fixed = sample_eye_params(np.random.default_rng(5), fixed={"pupil_diameter_mm": 6.5})
    assert fixed.pupil_diameter_mm == 6.5  # __post_init__ already range-checked every other field


def test_derived_geometry_matches_the_published_anatomy():
    g = build_geometry(EyeParams(), dtype=torch.float64)
    assert 11.0 * MM < float(g.R_g[0]) < 12.5 * MM  # "sphere of about 12 mm radius"
    assert float(g.apex_z[0] + g.R_g[0]) == pytest.approx(24.0 * MM, abs=1e-9)  # axial length
    assert 5.0 * MM < float(g.R_lp[0]) < 7.0 * MM  # posterior lens radius "about 6 mm"
    # Corneal thickness keeps rising from the pachymetry ring to the limbus.
    rho = torch.linspace(PERIPHERAL_PACHYMETRY_RADIUS_MM * MM, float(g.r_l[0]), 20, dtype=torch.float64)[None]
    assert torch.all(torch.diff(g.cornea_thickness(rho)) > 0)


# ---------------------------------------------------------------------------------------------- labels
def test_labels_along_the_optical_axis_follow_the_anatomy():
    p = EyeParams()
    g = build_geometry(p, dtype=torch.float64)
    z = torch.linspace(-13 * MM, 13 * MM, 26001, dtype=torch.float64)
    pts = torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], -1)
    lab = tissue_at(g, pts).numpy()
    order = [lab[0]] + [b for a, b in zip(lab[:-1], lab[1:]) if a != b]
    assert [Tissue(v) for v in order] == [
        Tissue.AIR,
        Tissue.SCLERA,
        Tissue.VITREOUS,
        Tissue.LENS_CAPSULE,
        Tissue.LENS,
        Tissue.LENS_CAPSULE,
        Tissue.AQUEOUS,
        Tissue.CORNEA_ENDOTHELIUM,
        Tissue.CORNEA_STROMA,
        Tissue.CORNEA_BOWMAN,
        Tissue.CORNEA_EPITHELIUM,
        Tissue.AIR,
    ]
    dz = float(z[1] - z[0])
    run = lambda t: (lab == t).sum() * dz / MM  # noqa: E731
    assert run(Tissue.LENS) + run(Tissue.LENS_CAPSULE) == pytest.approx(p.lens_thickness_mm, abs=0.002)
    assert run(Tissue.AQUEOUS) == pytest.approx(p.anterior_chamber_depth_mm, abs=0.002)
    cornea = sum(
        run(t)
        for t in (Tissue.CORNEA_EPITHELIUM, Tissue.CORNEA_BOWMAN, Tissue.CORNEA_STROMA, Tissue.CORNEA_ENDOTHELIUM)
    )
    assert cornea == pytest.approx(p.cornea_central_thickness_mm, abs=0.002)
    assert run(Tissue.SCLERA) == pytest.approx(p.sclera_thickness_posterior_mm, abs=0.002)


def test_labels_are_batched_per_eye_and_run_on_float32():
    small = EyeParams(cornea_diameter_mm=11.0)
    large = EyeParams(cornea_diameter_mm=12.4)
    g = build_geometry([small, large])
    # A point on the anterior corneal surface 5.8 mm from the axis: limbus for the small eye, cornea for the large.
    r = 5.8 * MM
    z = g.z_ca + torch.sqrt(g.R_a**2 - r**2) - 0.01 * MM
    pts = torch.stack([torch.full((2,), r), torch.zeros(2), z], -1)[:, None, :]
    lab = tissue_at(g, pts)
    assert lab.shape == (2, 1) and lab.dtype == torch.uint8
    assert lab[0, 0] == Tissue.LIMBUS and lab[1, 0] == Tissue.CORNEA_EPITHELIUM
    with pytest.raises(ValueError, match="need a batch dimension"):
        tissue_at(g, pts[:, 0])


def test_vessels_lie_on_the_sclera_and_both_kinds_exist():
    g = build_geometry(EyeParams(), dtype=torch.float64)
    mid = (g.seg_a[0] + g.seg_b[0]) / 2
    lab = tissue_at(g, mid)
    veins = g.seg_is_vein[0]
    assert torch.all(lab[veins] == Tissue.VEIN) and torch.all(lab[~veins] == Tissue.ARTERY)
    assert veins.any() and (~veins).any()
    # Just under each vessel, in the sclera or limbus: the vessels sit on the globe's surface.
    below = mid * (1 - 0.2 * MM / torch.linalg.norm(mid, dim=-1, keepdim=True))
    assert set(tissue_at(g, below).tolist()) <= {Tissue.SCLERA, Tissue.LIMBUS}


# ---------------------------------------------------------------------------------------------- meshes
@pytest.mark.parametrize("stage", STAGES)
def test_dimensions_measured_on_the_meshes_match_the_parameters(stage):
    p = EyeParams()
    tol = 0.05
    epi, endo = load(stage, "cornea_epithelium"), load(stage, "cornea_endothelium")
    cornea = trimesh.util.concatenate(
        [load(stage, n) for n in ("cornea_epithelium", "cornea_bowman", "cornea_stroma", "cornea_endothelium")]
    )
    # Diameter: where a horizontal line through the cornea's edge enters and leaves the epithelium's solid.
    g = build_geometry(p, dtype=torch.float64)
    r_l = float(g.r_l[0])
    z_edge = float(g.z_ca[0]) + np.sqrt(float(g.R_a[0]) ** 2 - r_l**2) - 0.02 * MM  # inside the 0.05 mm layer
    loc, _, _ = epi.ray.intersects_location([[-0.02, 1e-7, z_edge]], [[1, 0, 0]], multiple_hits=True)
    assert (loc[:, 0].max() - loc[:, 0].min()) / MM == pytest.approx(p.cornea_diameter_mm, abs=tol)
    apex = axis_hits(epi)[0]
    posterior_apex = axis_hits(endo)[-1]
    assert (apex - posterior_apex) / MM == pytest.approx(p.cornea_central_thickness_mm, abs=tol)
    # Peripheral thickness: along the anterior normal at the pachymetry ring (a ray toward the sphere's centre).
    centre = np.array([0, 0, float(g.z_ca[0])])
    rp = PERIPHERAL_PACHYMETRY_RADIUS_MM * MM
    surface = centre + np.array([rp, 1e-7, np.sqrt(float(g.R_a[0]) ** 2 - rp**2)])
    normal = (centre - surface) / np.linalg.norm(centre - surface)
    loc, _, _ = cornea.ray.intersects_location([surface - normal * 1e-3], [normal], multiple_hits=True)
    d = np.sort(np.linalg.norm(loc - (surface - normal * 1e-3), axis=1))
    assert (d[-1] - d[0]) / MM == pytest.approx(p.cornea_peripheral_thickness_mm, abs=tol)
    lens = axis_hits(load(stage, "lens_capsule"))
    assert (lens[0] - lens[-1]) / MM == pytest.approx(p.lens_thickness_mm, abs=tol)
    assert (posterior_apex - lens[0]) / MM == pytest.approx(p.anterior_chamber_depth_mm, abs=tol)
    iris = load(stage, "iris")
    r_iris = np.linalg.norm(iris.vertices[:, :2], axis=1)
    assert 2 * r_iris.max() / MM == pytest.approx(p.iris_diameter_mm, abs=tol)
    assert 2 * r_iris.min() / MM == pytest.approx(p.pupil_diameter_mm, abs=tol)


@pytest.mark.parametrize("stage", STAGES)
def test_every_tissue_mesh_is_a_closed_solid(stage):
    for part in TISSUE_PARTS:
        mesh = load(stage, part)
        assert mesh.is_watertight, part
        assert mesh.volume > 0, part


def test_triangle_budgets_of_the_two_stages():
    count = lambda stage, kind: sum(  # noqa: E731
        len(trimesh.load(f, force="mesh").faces) for f in (EYE_ASSET_DIR / stage / kind).glob("*.glb")
    )
    assert 2_000 <= count("low_poly", "tissue") <= 8_000  # "a few thousand in all"
    assert count("high_poly", "tissue") >= 100_000
    assert count("high_poly", "render") > 4 * count("low_poly", "render")


def test_tissue_labels_agree_with_the_high_poly_meshes():
    """Points labelled X lie inside mesh X, and points inside mesh X are labelled X (or a part on top of it)."""
    stage = "high_poly"
    g = build_geometry(EyeParams(), dtype=torch.float64)
    rng = np.random.default_rng(0)
    apex = float(g.apex_z[0])
    boxes = [  # the thin front of the eye densely, the whole globe coarsely
        (np.array([-6.2, -6.2, apex / MM - 3.0]) * MM, np.array([6.2, 6.2, apex / MM + 0.05]) * MM, 300_000),
        (np.array([-8.0, -8.0, 6.0]) * MM, np.array([8.0, 8.0, 10.5]) * MM, 200_000),
        (np.array([-12.0, -12.0, -15.0]) * MM, np.array([12.0, 12.0, 13.0]) * MM, 200_000),
    ]
    pts = np.concatenate([rng.uniform(lo, hi, (n, 3)) for lo, hi, n in boxes])
    labels = tissue_at(g, torch.as_tensor(pts)).numpy()
    on_top = {
        Tissue.SCLERA: {Tissue.VEIN, Tissue.ARTERY, Tissue.OPTIC_NERVE},
        Tissue.LIMBUS: {Tissue.VEIN, Tissue.ARTERY},
    }
    for part, tissue in TISSUE_PARTS.items():
        if tissue in (Tissue.VEIN, Tissue.ARTERY):
            continue  # too thin for random sampling: checked below
        mesh = load(stage, part)
        labelled = labels == tissue
        assert labelled.sum() > 200, part
        # Facets deviate from the true surfaces by up to ~1 um (chord sag): in the 12-15 um layers that is a
        # few percent of the points, in everything else well under one.
        threshold = 0.94 if tissue in (Tissue.CORNEA_BOWMAN, Tissue.CORNEA_ENDOTHELIUM, Tissue.LENS_CAPSULE) else 0.98
        inside_labelled = mesh.contains(pts[labelled]).mean()
        assert inside_labelled > threshold, (part, inside_labelled)
        near = np.all((pts >= mesh.bounds[0]) & (pts <= mesh.bounds[1]), axis=1)
        inside = np.zeros(len(pts), bool)
        inside[near] = mesh.contains(pts[near])
        allowed = {tissue} | on_top.get(tissue, set())
        agree = np.isin(labels[inside], list(allowed)).mean()
        assert agree > threshold, (part, agree)


def test_vessel_tubes_hold_vessel_labels():
    g = build_geometry(EyeParams(), dtype=torch.float64)
    for part, tissue in (("vein", Tissue.VEIN), ("artery", Tissue.ARTERY)):
        mesh = trimesh.load(EYE_ASSET_DIR / "high_poly" / "tissue" / f"{part}.glb", force="mesh")
        pts, face = trimesh.sample.sample_surface(mesh, 2000, seed=1)
        inward = pts - mesh.face_normals[face] * 0.005 * MM
        lab = tissue_at(g, torch.as_tensor(inward)).numpy()
        assert (lab == tissue).mean() > 0.95, part
