"""Wound geometry: the external and internal openings and the tunnel, measured from the removed voxels.

The eye here is a flat "cornea": a slab of epithelium (z in [0.45, 0.5] mm), stroma ([0.05, 0.45] mm) and
endothelium ([0, 0.05] mm) with air above and below. The blade goes in tip first along its own +x, pitched by
``a`` so that it descends: its path (and its plane, which holds the path and the tool's y axis) crosses the top
surface at the path's origin ``top`` and each height z at a distance ``(0.5 mm - z) / sin(a)`` along the path.
The openings' centres are their removed voxels' centroids, at the layers' mid-depths (0.475 and 0.025 mm), so
the tunnel between them is ``0.45 mm / sin(a)`` long.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mani_skill_cataract.agents.keratome.blade import BladeGeometry
from mani_skill_cataract.anatomy import Tissue
from mani_skill_cataract.incision.wound import _opening, count_openings, wound_geometry
from mani_skill_cataract.tissue.grid import VoxelGrid
from mani_skill_cataract.tissue.model import TissueModel

MM = 1e-3
H = 0.05 * MM
BLADE = BladeGeometry.from_width_mm(2.75)
TOP, BOTTOM = 0.5 * MM, 0.0
EPI_MID, ENDO_MID = 0.475 * MM, 0.025 * MM
KEYS = (
    "external_center_m",
    "external_width_m",
    "internal_center_m",
    "internal_width_m",
    "internal_perforations",
    "tunnel_length_m",
)


@pytest.fixture(scope="module")
def grid() -> VoxelGrid:
    """The layered slab, x in [-1, 3] mm, |y| <= 2 mm, in a box with air around it."""
    lo = torch.tensor([-1.5, -2.5, -0.1]) * MM
    shape = tuple(int(round(v / H)) for v in (5.0 * MM, 5.0 * MM, 0.7 * MM))

    def labels(p):
        x, y, z = p.unbind(-1)
        inside = (x >= -1.0 * MM) & (x <= 3.0 * MM) & (y.abs() <= 2.0 * MM)
        lab = torch.full(z.shape, int(Tissue.AIR), dtype=torch.uint8)
        lab[inside & (z >= 0.0) & (z < 0.05 * MM)] = Tissue.CORNEA_ENDOTHELIUM
        lab[inside & (z >= 0.05 * MM) & (z < 0.45 * MM)] = Tissue.CORNEA_STROMA
        lab[inside & (z >= 0.45 * MM) & (z < 0.5 * MM)] = Tissue.CORNEA_EPITHELIUM
        return lab

    def candidates(x, y):
        return torch.tensor([[-0.05 * MM, 0.55 * MM]], dtype=torch.float64).expand(len(x), 1, 2)

    return VoxelGrid.from_columns(H, lo, shape, labels, candidates)


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]


def blade_quat(pitch: float, yaw: float = 0.0):
    """Yaw about the world z, then pitch about the blade's own y (positive pitch tilts its +x toward -z)."""
    return quat_mul(
        [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
    )


def direction(pitch: float, yaw: float = 0.0) -> np.ndarray:
    """World direction of the blade's +x (its path)."""
    return np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])


def path(pitch, s_end, top=(0.0, 0.0), yaw=0.0, steps=40):
    """(steps + 1, 7) poses of the tip going from 0.3 mm above the path's crossing of the top surface to s_end past it."""
    d = direction(pitch, yaw)
    origin = np.array([top[0], top[1], TOP])
    s = np.linspace(-0.3 * MM, s_end, steps + 1)
    q = np.array(blade_quat(pitch, yaw))
    return torch.tensor(np.concatenate([origin + s[:, None] * d, np.broadcast_to(q, (steps + 1, 4))], 1))


def drive(model: TissueModel, *paths: torch.Tensor) -> None:
    """Drive env b along paths[b] (all with the same number of poses)."""
    poses = torch.stack(paths, 0)  # (B, S, 7)
    for i in range(poses.shape[1] - 1):
        model.step(poses[:, i], poses[:, i + 1])


def through(pitch: float, past: float = 0.2 * MM) -> float:
    """Path length that takes the shoulders `past` beyond the bottom surface."""
    return (TOP - BOTTOM) / math.sin(pitch) + BLADE.front_length_m + past


def crossing(pitch, z, top=(0.0, 0.0), yaw=0.0) -> np.ndarray:
    """Where the blade's path crosses height z."""
    return np.array([top[0], top[1], TOP]) + (TOP - z) / math.sin(pitch) * direction(pitch, yaw)


# ------------------------------------------------------------------------------------------- tests
def test_before_any_cut_there_is_no_wound(grid):
    model = TissueModel(grid, BLADE, 2)
    w = wound_geometry(model)
    assert set(w) == set(KEYS)
    for key in KEYS:
        assert w[key].shape[0] == 2 and w[key].device == model.device
    for key in ("external_center_m", "internal_center_m"):
        assert w[key].shape == (2, 3) and w[key].dtype == torch.float32 and bool(w[key].isnan().all())
    for key in ("external_width_m", "internal_width_m", "tunnel_length_m"):
        assert w[key].shape == (2,) and w[key].dtype == torch.float32 and bool(w[key].isnan().all())
    assert w["internal_perforations"].dtype == torch.int64 and w["internal_perforations"].tolist() == [0, 0]


@pytest.mark.parametrize(
    "pitch_deg, yaw_deg, dy_mm", [(25.0, 0.0, 0.0), (40.0, 0.0, 0.025), (25.0, 30.0, 0.0), (30.0, 45.0, 0.0125)]
)
def test_a_tunnel_through_the_cornea(grid, pitch_deg, yaw_deg, dy_mm):
    """Shoulders past the bottom: both openings are as wide as the blade, one perforation, tunnel 0.45 mm / sin(a).

    The yaw turns the wound's long axis off the grid's axes; dy shifts the blade against the voxel boundaries.
    """
    a, yaw, top = math.radians(pitch_deg), math.radians(yaw_deg), (0.0, dy_mm * MM)
    model = TissueModel(grid, BLADE, 1)
    drive(model, path(a, through(a), top=top, yaw=yaw))
    w = wound_geometry(model)
    assert (
        int(model.cut_count[0, Tissue.CORNEA_EPITHELIUM]) > 0 and int(model.cut_count[0, Tissue.CORNEA_ENDOTHELIUM]) > 0
    )
    for side in ("external", "internal"):
        # Partly cut voxels count as removed: 1 voxel over the blade along a grid axis, up to ~2.1 voxels oblique.
        excess = float(w[f"{side}_width_m"][0]) - BLADE.width_m
        assert 0.5 * H <= excess <= 2.5 * H, (side, excess / H)
    np.testing.assert_allclose(w["external_center_m"][0].numpy(), crossing(a, EPI_MID, top, yaw), atol=H)
    np.testing.assert_allclose(w["internal_center_m"][0].numpy(), crossing(a, ENDO_MID, top, yaw), atol=H)
    assert int(w["internal_perforations"][0]) == 1
    expected = (EPI_MID - ENDO_MID) / math.sin(a)
    assert float(w["tunnel_length_m"][0]) == pytest.approx(expected, abs=2 * H)


def test_a_blade_stopped_in_the_stroma_has_only_an_external_opening_as_wide_as_its_front_at_the_surface(grid):
    a = math.radians(25.0)
    s_end = 0.6 * MM  # the tip stops 0.25 mm above the endothelium; the front is 2 s tan(28 deg) wide at the top
    model = TissueModel(grid, BLADE, 1)
    drive(model, path(a, s_end))
    w = wound_geometry(model)
    front = 2 * s_end * math.tan(BLADE.tip_half_angle_rad)
    assert float(w["external_width_m"][0]) == pytest.approx(front, abs=2 * H)
    assert float(w["external_width_m"][0]) < BLADE.width_m - 0.5 * MM
    assert bool(w["internal_center_m"].isnan().all()) and bool(w["internal_width_m"].isnan().all())
    assert bool(w["tunnel_length_m"].isnan().all()) and int(w["internal_perforations"][0]) == 0


def test_two_punctures_of_the_posterior_layer_are_two_perforations(grid):
    a = math.radians(60.0)
    s_end = (TOP - BOTTOM) / math.sin(a) + 0.15 * MM  # the tip only: 0.15 mm past the bottom
    one, two = TissueModel(grid, BLADE, 1), TissueModel(grid, BLADE, 1)
    drive(one, path(a, s_end, top=(0.0, -1.0 * MM)))
    drive(two, path(a, s_end, top=(0.0, -1.0 * MM)))
    drive(two, path(a, s_end, top=(0.0, 1.0 * MM)))
    w1, w2 = wound_geometry(one), wound_geometry(two)
    assert int(w1["internal_perforations"][0]) == 1
    assert int(w2["internal_perforations"][0]) == 2
    # Each puncture is small; together the internal opening spans both (2 mm apart along y).
    assert float(w1["internal_width_m"][0]) < 0.5 * MM
    assert float(w2["internal_width_m"][0]) == pytest.approx(2.0 * MM + float(w1["internal_width_m"][0]), abs=2 * H)
    assert float(w2["internal_center_m"][0, 1]) == pytest.approx(0.0, abs=H)


def test_each_environment_gets_its_own_wound(grid):
    pitches = [math.radians(25.0), math.radians(40.0), math.radians(25.0)]
    s_ends = [through(pitches[0]), through(pitches[1]), 0.6 * MM]
    tops = [(0.0, 0.0), (0.5 * MM, 0.3 * MM), (0.0, 0.0)]
    model = TissueModel(grid, BLADE, 3)
    drive(model, *(path(a, s, top=t) for a, s, t in zip(pitches, s_ends, tops)))
    w = wound_geometry(model)
    for b in (0, 1):
        expected = (EPI_MID - ENDO_MID) / math.sin(pitches[b])
        assert float(w["tunnel_length_m"][b]) == pytest.approx(expected, abs=2 * H), b
        np.testing.assert_allclose(
            w["external_center_m"][b].numpy(), crossing(pitches[b], EPI_MID, top=tops[b]), atol=2 * H
        )
        np.testing.assert_allclose(
            w["internal_center_m"][b].numpy(), crossing(pitches[b], ENDO_MID, top=tops[b]), atol=2 * H
        )
        assert 0.5 * H <= float(w["internal_width_m"][b]) - BLADE.width_m <= 2.5 * H
    assert float(w["tunnel_length_m"][0]) - float(w["tunnel_length_m"][1]) > 0.3 * MM
    assert w["internal_perforations"].tolist() == [1, 1, 0]
    assert bool(w["internal_width_m"][2].isnan()) and bool(w["tunnel_length_m"][2].isnan())
    assert float(w["external_width_m"][2]) < BLADE.width_m - 0.5 * MM


def test_specks_beside_an_opening_are_not_perforations():
    h = 0.05e-3
    square = np.argwhere(np.ones((6, 6), dtype=bool)) + 10  # a 0.3 x 0.3 mm opening
    assert count_openings(square, h) == 1
    assert count_openings(np.vstack([square, square[::-1]]), h) == 1  # repeated columns count once
    assert count_openings(np.vstack([square, [[40, 40]] * 10]), h) == 1  # a repeated speck is still a speck
    assert count_openings(np.vstack([square, [[10, 18]]]), h) == 1  # a clipped voxel two columns away: no hole
    assert count_openings(np.vstack([square, square + [0, 9]]), h) == 2  # three columns apart: two holes
    assert count_openings(np.vstack([square, [[40, 40]]]), h) == 1  # a lone speck far away is no hole either
    assert count_openings(np.zeros((0, 2), dtype=np.int64), h) == 0


@pytest.mark.parametrize("n", [0, 1, 500])
def test_an_opening_measures_its_centre_and_long_axis_extent_per_env(n):
    """Batched over envs, an opening's centre and width are each env's own: its voxels' mean, and their extent
    along their principal axis plus a voxel; NaN for an env without voxels (env 1 always)."""
    rng = np.random.default_rng(n)
    h = 0.05e-3
    centres = rng.normal(size=(n, 3)) * np.array([1.0, 0.3, 0.05]) * 1e-3
    env = rng.choice([0, 2], size=n)
    mean, width = (x.numpy() for x in _opening(torch.from_numpy(centres), torch.from_numpy(env), 3, h))
    for e in range(3):
        mine = centres[env == e]
        if not len(mine):
            assert np.isnan(mean[e]).all() and np.isnan(width[e])
            continue
        d = mine - mine.mean(0)
        axis = np.linalg.eigh(d.T @ d)[1][:, -1]
        np.testing.assert_allclose(mean[e], mine.mean(0), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(width[e], np.ptp(d @ axis) + h, rtol=1e-9)
