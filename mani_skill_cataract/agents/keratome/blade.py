"""Geometry of a keratome blade, in the tool frame, for the meshes, the cut model and the proximity observation.

Tool frame (the TCP): origin at the blade tip, +x along the blade from shaft to tip (the cutting direction),
+y across the blade's width, +z normal to its flat face. The whole tool lies at x <= 0.

Plan view of the blade plate (z = 0 is the mid-plane)::

            rear-left  +------------------+ shoulder-left
                       |   side (blunt)    \\
      shaft ===========|                    >  tip (x = 0)     front edges (sharp): tip -> shoulders
                       |   side (blunt)    /
           rear-right  +------------------+ shoulder-right

Sharp: the tip and the two front edges from the tip back to the shoulders (where the blade reaches full width).
Blunt: the flat faces, the shoulders and the parallel sides behind them, the rear of the plate, the shaft
(neck) and the handle.

The plate is double bevelled: its half-thickness is ``half_thickness_m * min(1, d / bevel_width_m)`` where
``d`` is the in-plane distance to the nearest of the four outline lines (front edges and sides; the rear edge,
where the neck is attached, is not bevelled). With ``bevel_width_m`` equal to half the width, every cross
section of the body behind the shoulders is a flat diamond, thickest on the centre line, and the top face is
made of four planes (the "roof" the mesh in ``assets.py`` reproduces exactly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Union

import numpy as np
import torch

BLADE_WIDTHS_MM: tuple[float, ...] = (2.2, 2.4, 2.75)
"""Blade widths (mm) of the keratomes on the market that this package models; 2.75 mm is the default."""
DEFAULT_BLADE_WIDTH_MM: float = 2.75

ArrayLike = Union[np.ndarray, torch.Tensor]
BLUNT_SPACING_M = 0.1e-3  # the tissue model's blunt samples are this far apart (or a voxel, if coarser)
EDGE_CLEARANCE_M = 0.03e-3  # blunt samples keep this far (or a voxel) from the sharp edges


class Capsule(NamedTuple):
    """A segment ``p0 -> p1`` (tool frame, m) swept by a sphere of ``radius_m``."""

    p0: np.ndarray
    p1: np.ndarray
    radius_m: float


def check_blade_width_mm(width_mm: float) -> float:
    """Return the accepted width equal to ``width_mm`` (to 1e-6 mm), else raise ``ValueError`` listing them."""
    for accepted in BLADE_WIDTHS_MM:
        if abs(float(width_mm) - accepted) < 1e-6:
            return accepted
    raise ValueError(
        f"keratome blade width {width_mm!r} mm is not supported; accepted widths (mm): "
        f"{', '.join(str(w) for w in BLADE_WIDTHS_MM)}"
    )


@dataclass(frozen=True)
class BladeGeometry:
    """Dimensions of one keratome (all SI: metres, radians).

    Attributes:
        width_m: full blade width at the shoulders (2.2, 2.4 or 2.75 mm): the width of the incision it makes.
        tip_half_angle_rad: half the included angle at the tip, between the centre line and each front edge
            (28 deg; clinical keratomes have 25-30 deg). The front edge length is then
            ``width / (2 sin(half angle))`` = 1.065 x the width.
        body_length_m: length (along x) of the parallel-sided blunt body behind the shoulders (3.5 mm: long
            enough that the neck stays out of a 2.5 mm tunnel while the shoulders pass into the chamber; a shorter
            body would push the round neck into the wound and tear it).
        half_thickness_m: half the plate thickness on the centre line (0.06 mm, i.e. 0.12 mm thick).
        bevel_width_m: in-plane distance over which the double bevel rises from 0 at the outline to the full
            thickness (half the width, so the cross section is a diamond).
        shaft_radius_m, shaft_length_m: the neck joining the plate's rear to the handle (0.6 mm diameter,
            12 mm long, along -x).
        handle_radius_m, handle_length_m: the handle (3 mm diameter, 50 mm long, along -x behind the shaft).
    """

    width_m: float
    tip_half_angle_rad: float = math.radians(28.0)
    body_length_m: float = 3.5e-3
    half_thickness_m: float = 0.06e-3
    bevel_width_m: float = float("nan")  # filled in from the width by __post_init__ when left NaN
    shaft_radius_m: float = 0.3e-3
    shaft_length_m: float = 12e-3
    handle_radius_m: float = 1.5e-3
    handle_length_m: float = 50e-3

    def __post_init__(self):
        if math.isnan(self.bevel_width_m):
            object.__setattr__(self, "bevel_width_m", self.width_m / 2)
        # The roof mesh assumes the two bevel ridges from the shoulders meet on the centre line within the plate.
        ridge_x = -self.width_m / (2 * math.sin(self.tip_half_angle_rad))
        if not (self.rear_x_m < ridge_x < self.shoulder_x_m):
            raise ValueError("blade body too short for the bevel roof: lengthen body_length_m")

    @classmethod
    def from_width_mm(cls, width_mm: float = DEFAULT_BLADE_WIDTH_MM) -> "BladeGeometry":
        """The standard keratome of ``width_mm`` (one of ``BLADE_WIDTHS_MM``); ValueError for any other value."""
        return cls(width_m=check_blade_width_mm(width_mm) * 1e-3)

    # ---- derived dimensions (m) ----
    @property
    def width_mm(self) -> float:
        return round(self.width_m * 1e3, 6)

    @property
    def half_width_m(self) -> float:
        return self.width_m / 2

    @property
    def front_length_m(self) -> float:
        """Length along x from the tip back to the shoulders."""
        return self.half_width_m / math.tan(self.tip_half_angle_rad)

    @property
    def edge_length_m(self) -> float:
        """Length of each sharp front edge (tip -> shoulder)."""
        return self.half_width_m / math.sin(self.tip_half_angle_rad)

    @property
    def shoulder_x_m(self) -> float:
        return -self.front_length_m

    @property
    def rear_x_m(self) -> float:
        """x of the plate's rear edge, where the shaft is attached."""
        return -(self.front_length_m + self.body_length_m)

    @property
    def tool_length_m(self) -> float:
        """From the tip to the rear end of the handle's segment (the handle capsule's cap adds its radius)."""
        return -self.rear_x_m + self.shaft_length_m + self.handle_length_m

    # ---- sharp parts ----
    @property
    def sharp_edges(self) -> np.ndarray:
        """(2, 2, 3) float64: the two sharp edge segments ``[edge][tip, shoulder][xyz]``; edge 0 at +y."""
        tip = np.zeros(3)
        return np.array(
            [
                [tip, [self.shoulder_x_m, +self.half_width_m, 0.0]],
                [tip, [self.shoulder_x_m, -self.half_width_m, 0.0]],
            ]
        )

    def sharp_edge_points(self, n_per_edge: int) -> np.ndarray:
        """(2 * n_per_edge - 1, 3) float64 points evenly spaced along both sharp edges, tip first and once.

        Each edge gets ``n_per_edge`` points from the tip to its shoulder, both included (so ``n_per_edge >= 2``).
        """
        if n_per_edge < 2:
            raise ValueError(f"n_per_edge must be >= 2, got {n_per_edge}")
        t = np.linspace(0.0, 1.0, n_per_edge)[1:, None]
        edges = self.sharp_edges
        points = [edges[0, 0][None]] + [e[0] + t * (e[1] - e[0]) for e in edges]
        return np.concatenate(points, axis=0)

    # ---- blunt parts ----
    @property
    def plate_outline_xy(self) -> np.ndarray:
        """(5, 2) float64 counter-clockwise outline of the plate in the xy plane:
        tip, shoulder-left, rear-left, rear-right, shoulder-right (left = +y)."""
        hw, xs, xr = self.half_width_m, self.shoulder_x_m, self.rear_x_m
        return np.array([[0.0, 0.0], [xs, hw], [xr, hw], [xr, -hw], [xs, -hw]])

    @property
    def shaft_capsule(self) -> Capsule:
        """The neck, from the plate's rear edge backwards (its cap overlaps the plate's rear by its radius)."""
        x0 = self.rear_x_m
        return Capsule(np.array([x0, 0.0, 0.0]), np.array([x0 - self.shaft_length_m, 0.0, 0.0]), self.shaft_radius_m)

    @property
    def handle_capsule(self) -> Capsule:
        x0 = self.rear_x_m - self.shaft_length_m
        return Capsule(np.array([x0, 0.0, 0.0]), np.array([x0 - self.handle_length_m, 0.0, 0.0]), self.handle_radius_m)

    def cutter_samples(self, voxel_size_m: float) -> dict:
        """The blade sampled for the voxel tissue model at a voxel size: its sharp edges, and the blunt plate and
        shaft behind them (float64 arrays, keyed as :meth:`mani_skill_cataract.tissue.model.Cutter.cutter_samples`
        says)."""
        h = voxel_size_m
        edges = self.sharp_edges  # (2, [tip, shoulder], 3)
        pts, normals = [], []
        for e, sign in ((edges[0], 1.0), (edges[1], -1.0)):
            d = e[1] - e[0]
            n = int(math.ceil(np.linalg.norm(d) / (h / 2))) + 1
            t = np.linspace(0.0, 1.0, n)[:, None]
            pts.append(e[0] + t * d)
            normal = np.array([abs(d[1]), sign * abs(d[0]), 0.0])  # in-plane, pointing away from the blade
            normals.append(np.broadcast_to(normal / np.linalg.norm(normal), (n, 3)))
        edge = np.concatenate(pts)
        edge_normal = np.concatenate(normals)
        edge_normal[np.all(np.abs(edge) < 1e-12, axis=1)] = [1.0, 0.0, 0.0]  # the tip leads straight ahead

        s = max(h, BLUNT_SPACING_M)
        clear = max(h, EDGE_CLEARANCE_M)
        xs = np.arange(self.rear_x_m + s / 2, 0.0, s)
        ys = np.arange(-self.half_width_m + s / 2, self.half_width_m, s)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        gx, gy = gx.ravel(), gy.ravel()
        tan = math.tan(self.tip_half_angle_rad)
        # Inside the plate and behind the front edges by the clearance (distance to the edge line y = -x tan).
        edge_dist = (-gx * tan - np.abs(gy)) * math.cos(self.tip_half_angle_rad)
        keep = (np.abs(gy) <= self.half_width_m) & (edge_dist >= clear)
        gx, gy = gx[keep], gy[keep]
        plate = np.stack([gx, gy, np.zeros_like(gx)], 1)
        plate_area = np.full(len(gx), s * s)
        cap = self.shaft_capsule
        n_shaft = int(math.ceil(np.linalg.norm(cap.p1 - cap.p0) / s))
        ts = (np.arange(n_shaft) + 0.5) / n_shaft
        shaft = cap.p0 + ts[:, None] * (cap.p1 - cap.p0)
        shaft_area = np.full(n_shaft, 2 * cap.radius_m * np.linalg.norm(cap.p1 - cap.p0) / n_shaft)
        return dict(
            edge=edge,
            edge_normal=edge_normal,
            corners=np.stack([edges[0, 0], edges[0, 1], edges[1, 1]]),
            blunt=np.concatenate([plate, shaft]),
            blunt_area=np.concatenate([plate_area, shaft_area]),
            blunt_spacing_m=s,
        )

    def blade_half_thickness_at(self, x: ArrayLike, y: ArrayLike) -> ArrayLike:
        """Half-thickness (m) of the plate at tool-frame points (x, y); 0 outside the plate's outline.

        Accepts numpy arrays or torch tensors (any matching shapes, any device) and returns the same type.
        """
        is_torch = isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor)
        xp = torch if is_torch else np
        if is_torch:
            like = x if isinstance(x, torch.Tensor) else y
            x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
            y = torch.as_tensor(y, dtype=like.dtype, device=like.device)
        else:
            x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        s, c = math.sin(self.tip_half_angle_rad), math.cos(self.tip_half_angle_rad)
        ay = xp.abs(y)
        # Signed distances to the outline lines, positive inside: the front edge on the point's side (the
        # line through the tip at the half angle, inward normal (-sin, -cos) in (x, |y|)), the side, the rear.
        d_front = -x * s - ay * c
        d_side = self.half_width_m - ay
        d_rear = x - self.rear_x_m
        d_bevel = xp.minimum(d_front, d_side)
        inside = (d_front >= 0) & (d_side >= 0) & (d_rear >= 0)
        frac = xp.clip(d_bevel / self.bevel_width_m, 0.0, 1.0)
        return xp.where(inside, self.half_thickness_m * frac, xp.zeros_like(frac))
