"""The path of a textbook clear corneal incision, as a distance still to go: the potential of the task's
``technique_dense`` reward mode (potential-based shaping, Ng, Harada and Russell 1999).

The guide follows the blade rather than imposing an azimuth: the entry is the point ``entry_offset`` inside the
limbus at the azimuth the blade's tip heads toward (its axis pointing at the optical axis), on the anterior corneal
surface. The path is straight, along the blade's own axis: from a stand-off point outside the eye, through the entry,
a tunnel of the technique's mid length, and on until the blade's shoulders (80 % of its width, where the incision
counts as opened) are past the internal opening. Before the wound opens, the distance to go is the tip's distance to
that line, plus the length left along it, plus the withdrawal that will follow; in high poly also a term for the blade
angle's distance from the technique's mid angle. Once opened, it is the depth of the sharp edge's deepest point in
the eye: what the withdrawal still has to cover. The two parts meet (approximately) at the opening, so opening the
wound neither pays nor costs by itself. Torn tissue adds to the distance in both parts (``TEAR_MM_PER_MM2`` per mm^2
of torn area): a tear is technique undone, and a potential that grows with it charges each step for what it tears.

Moving the blade along its axis is what the sharp edge cuts with; moving it sideways presses its blunt face. The
potential pays progress only along the blade's own axis, so it never rewards a sideways push.
"""

from __future__ import annotations

import torch

from mani_skill_cataract.anatomy import Eye
from mani_skill_cataract.incision.technique import TechniqueRules
from mani_skill_cataract.incision.tracker import ToolReading

MM = 1e-3
STANDOFF_M = 1.5e-3  # where the straight path starts, before the entry (the reference surgeon's default)
ANGLE_MM_PER_DEG = 0.05  # high poly: a blade 10 deg off the technique's mid angle counts as 0.5 mm still to go
# The reference surgeon tears nothing; early policies, pressing the blade's face instead of cutting with its edge,
# tear 2-15 mm^2 (a gross tear, high poly's failure, is 0.5 mm^2): 2 mm per mm^2 makes that the largest term.
TEAR_MM_PER_MM2 = 2.0


class IncisionGuide:
    """Distance (m) still to go to a complete clear corneal incision, per env, from the blade's pose.

    ``reach_m``: how far the tip goes past the internal opening before the incision counts as opened (the env's
    blade: shoulder distance x opened width fraction). ``angle_term``: count the blade angle (high poly, where the
    tool turns and the angle is a technique rule).
    """

    def __init__(self, eye: Eye, rules: TechniqueRules, reach_m: float, angle_term: bool):
        g = eye.geometry
        self.entry_r = (eye.limbus_radius_m - MM * sum(rules.entry_band_mm) / 2).float()  # (B,)
        self.entry_z = eye.cornea_anterior_z_m(self.entry_r).float()
        self.cut_m = MM * sum(rules.tunnel_length_mm) / 2 + reach_m  # tip travel from the entry to the opening
        self.angle_deg = sum(rules.blade_angle_deg) / 2
        self.angle_term = angle_term
        self.device = g.device

    def distance_to_go_m(self, tool: ToolReading, opened: torch.Tensor, torn_area_m2: torch.Tensor) -> torch.Tensor:
        """(B,) metres still to go for the blade at ``tool``, the wound opened (B, bool) or not, ``torn_area_m2``
        (B,) of tissue torn so far."""
        tip = tool.pose[:, :3].to(self.device, torch.float32)
        axis = tool.rotation[:, :, 0].to(self.device, torch.float32)  # the tool's +x: where the tip points
        heading = -axis[:, :2]  # from the optical axis toward the entry: opposite to where the tip points
        norm = torch.linalg.vector_norm(heading, dim=1, keepdim=True)
        # A blade pointing straight down has no heading: take the tip's own azimuth then.
        heading = torch.where(
            norm > 1e-6,
            heading / norm.clamp(min=1e-12),
            tip[:, :2] / tip[:, :2].norm(dim=1, keepdim=True).clamp(min=1e-12),
        )
        entry = torch.cat([heading * self.entry_r[:, None], self.entry_z[:, None]], 1)
        start = entry - STANDOFF_M * axis
        length = STANDOFF_M + self.cut_m
        along = ((tip - start) * axis).sum(1).clamp(0.0, length)
        lateral = torch.linalg.vector_norm(tip - (start + along[:, None] * axis), dim=1)
        before = lateral + (length - along) + self.cut_m  # the withdrawal still to come
        if self.angle_term:
            before = before + MM * ANGLE_MM_PER_DEG * (tool.blade_angle_deg.float() - self.angle_deg).abs()
        after = (-tool.edge_to_eye_m.float()).clamp(min=0.0)  # the deepest edge point's depth in the eye
        torn = MM * TEAR_MM_PER_MM2 * (torn_area_m2.to(self.device, torch.float32) / MM**2)
        return torch.where(opened, after, before) + torn
