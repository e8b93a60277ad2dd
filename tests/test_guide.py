"""The technique reward's potential (``mani_skill_cataract.incision.guide``) on hand-placed blades, without an env."""

from __future__ import annotations

import math

import pytest
import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion  # wxyz

from mani_skill_cataract.anatomy import Eye, EyeParams
from mani_skill_cataract.incision.guide import ANGLE_MM_PER_DEG, TEAR_MM_PER_MM2, IncisionGuide
from mani_skill_cataract.incision.technique import TechniqueRules
from mani_skill_cataract.incision.tracker import ToolReading
from mani_skill_cataract.rotations import euler_zyx_to_matrix

RULES = TechniqueRules()
REACH_M = 1.5e-3


def blade(tip: list[float], phi_deg: float, tilt_down_deg: float, edge_m: float = 1e-3) -> ToolReading:
    """A blade at ``tip`` pointing at the optical axis from clock angle ``phi_deg``, its tip ``tilt_down_deg`` below
    the horizontal; its sharp edge ``edge_m`` from the eye (negative: inside)."""
    phi, tilt = torch.tensor([math.radians(phi_deg)]), torch.tensor([math.radians(tilt_down_deg)])
    rot = euler_zyx_to_matrix(phi + math.pi, tilt, torch.zeros(1)).float()
    pose = torch.cat([torch.tensor([tip], dtype=torch.float32), matrix_to_quaternion(rot)], 1)
    return ToolReading(pose, torch.full((1, 3), edge_m))


@pytest.fixture(scope="module")
def eye():
    return Eye([EyeParams()])


def guide(eye, angle_term=False):
    return IncisionGuide(eye, RULES, REACH_M, angle_term=angle_term)


def _entry(eye, phi_deg: float) -> torch.Tensor:
    g = guide(eye)
    phi = math.radians(phi_deg)
    r, z = float(g.entry_r[0]), float(g.entry_z[0])
    return torch.tensor([r * math.cos(phi), r * math.sin(phi), z])


def _along(phi_deg: float, tilt_down_deg: float) -> torch.Tensor:
    phi, tilt = math.radians(phi_deg), math.radians(tilt_down_deg)
    return torch.tensor([-math.cos(phi) * math.cos(tilt), -math.sin(phi) * math.cos(tilt), -math.sin(tilt)])


def test_progress_along_the_blade_counts_metre_for_metre(eye):
    g, no, torn = guide(eye), torch.tensor([False]), torch.zeros(1)
    axis, entry = _along(30.0, 20.0), _entry(eye, 30.0)
    distances = []
    for s_mm in (-1.0, 0.0, 1.0, 2.0):  # from 1 mm before the entry to 2 mm into the cornea, along the blade
        tip = entry + 1e-3 * s_mm * axis
        distances.append(float(g.distance_to_go_m(blade(tip.tolist(), 30.0, 20.0), no, torn)[0]))
    steps = [a - b for a, b in zip(distances, distances[1:])]
    assert steps == pytest.approx([1e-3] * 3, abs=2e-6)
    # At the entry: the stand-off is behind it; still to go, the cut and then the withdrawal of as much.
    assert distances[1] == pytest.approx(2 * g.cut_m, abs=2e-6)


def test_the_guide_follows_the_blade_heading_and_charges_distance_from_its_line(eye):
    g, no, torn = guide(eye), torch.tensor([False]), torch.zeros(1)
    for phi in (0.0, 100.0, -135.0):  # any clock angle: the guide turns with the blade
        tip = _entry(eye, phi) - 1e-3 * _along(phi, 20.0)
        on = float(g.distance_to_go_m(blade(tip.tolist(), phi, 20.0), no, torn)[0])
        assert on == pytest.approx(2 * g.cut_m + 1e-3, abs=2e-6)
        side = torch.tensor([-math.sin(math.radians(phi)), math.cos(math.radians(phi)), 0.0])  # across the blade
        off = float(g.distance_to_go_m(blade((tip + 0.5e-3 * side).tolist(), phi, 20.0), no, torn)[0])
        assert off == pytest.approx(on + 0.5e-3, abs=2e-6)


def test_once_opened_the_withdrawal_is_left_and_tears_add_to_the_distance(eye):
    g = guide(eye)
    tool = blade([0.0, 0.0, 0.0], 0.0, 20.0, edge_m=-1.2e-3)  # the deepest edge point 1.2 mm inside the eye
    opened = float(g.distance_to_go_m(tool, torch.tensor([True]), torch.zeros(1))[0])
    assert opened == pytest.approx(1.2e-3)
    outside = blade([0.0, 0.0, 0.0], 0.0, 20.0, edge_m=0.5e-3)
    assert float(g.distance_to_go_m(outside, torch.tensor([True]), torch.zeros(1))[0]) == 0.0
    torn = float(g.distance_to_go_m(tool, torch.tensor([True]), torch.tensor([0.25e-6]))[0])  # 0.25 mm^2 torn
    assert torn - opened == pytest.approx(1e-3 * TEAR_MM_PER_MM2 * 0.25)


def test_high_poly_counts_the_blade_angle(eye):
    flat, tilted = guide(eye), guide(eye, angle_term=True)
    no, torn = torch.tensor([False]), torch.zeros(1)
    for tilt in (25.0, 40.0):
        tool = blade((_entry(eye, 0.0) - 1e-3 * _along(0.0, tilt)).tolist(), 0.0, tilt)
        extra = float(tilted.distance_to_go_m(tool, no, torn)[0] - flat.distance_to_go_m(tool, no, torn)[0])
        off_deg = abs(float(tool.blade_angle_deg[0]) - sum(RULES.blade_angle_deg) / 2)
        assert extra == pytest.approx(1e-3 * ANGLE_MM_PER_DEG * off_deg, abs=1e-7)
    assert off_deg == pytest.approx(15.0, abs=0.01)
