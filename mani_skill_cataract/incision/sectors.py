"""Corneal sectors and halves: where on the clock face an incision lands (one definition, imported everywhere).

Frames: in the top camera's image +x is to the viewer's right and +y to 12 o'clock, and a point's
angle about the optical axis is ``phi = atan2(y, x)``. A wound's sector is taken from ``phi`` of its external
opening's centre. The cornea is split into a right and a left half, and each half into three equal sectors,
upper to lower:

========  ======  =================  ==================
index     name    symmetric (deg)    paper (deg)
========  ======  =================  ==================
0         right_1 [30, 90)           [45, 135)
1         right_2 [-30, 30)          [-45, 45)
2         right_3 [-90, -30)         [-135, -45)
3         left_1  [90, 150)          [135, 165)
4         left_2  [150, 210)         [165, 195)
5         left_3  [210, 270)         [195, 225)
========  ======  =================  ==================

Halves: index 0 = right (sectors 0-2), 1 = left (3-5). The default layout is symmetric (the right half is
[-90, 90) deg). ``SectorLayout.paper()`` reproduces the reference paper's split, whose right half covered three
quarters of the clock face (chance levels 25 % left, 75 % right) by an accident of its mesh. Any split is a
:class:`SectorLayout` with the right half's boundary angles as parameters.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Iterable, Sequence

import torch

SECTOR_NAMES: tuple[str, ...] = ("right_1", "right_2", "right_3", "left_1", "left_2", "left_3")
HALF_NAMES: tuple[str, ...] = ("right", "left")
SECTOR_LAYOUTS: tuple[str, ...] = ("symmetric", "paper")
NO_SECTOR = -1  # the sector (and half) of a wound that does not exist yet


@dataclass(frozen=True)
class SectorLayout:
    """The right half spans ``[right_lower_rad, right_upper_rad)`` counter-clockwise; the left half is the rest.

    Each half is cut into three equal sectors, numbered from the top of the clock face down (right 1 is the
    right half's upper third, left 1 the left half's upper third).
    """

    right_lower_rad: float = -math.pi / 2
    right_upper_rad: float = math.pi / 2

    def __post_init__(self):
        span = self.right_upper_rad - self.right_lower_rad
        if not 0.0 < span < 2 * math.pi:
            raise ValueError(
                f"right half [{math.degrees(self.right_lower_rad):.1f}, {math.degrees(self.right_upper_rad):.1f}) deg "
                "must span more than 0 and less than 360 deg"
            )

    @classmethod
    def named(cls, name: str) -> "SectorLayout":
        """``"symmetric"`` (halves of 180 deg) or ``"paper"`` (right 270 deg, left 90 deg, as in the paper)."""
        if name == "symmetric":
            return cls()
        if name == "paper":
            return cls.paper()
        raise ValueError(f"sector layout {name!r} is not accepted; use one of {list(SECTOR_LAYOUTS)}")

    @classmethod
    def paper(cls) -> "SectorLayout":
        return cls(-0.75 * math.pi, 0.75 * math.pi)

    @property
    def right_span_rad(self) -> float:
        return self.right_upper_rad - self.right_lower_rad

    def sector_bounds_rad(self, sector: int) -> tuple[float, float]:
        """``[lower, upper)`` angles (rad, counter-clockwise, ``upper`` may exceed pi) of a sector index 0-5."""
        sector = check_sector(sector)
        if sector < 3:  # right half, from its upper end clockwise
            third = self.right_span_rad / 3
            upper = self.right_upper_rad - sector * third
            return upper - third, upper
        third = (2 * math.pi - self.right_span_rad) / 3
        lower = self.right_upper_rad + (sector - 3) * third  # left half, from its upper end counter-clockwise
        return lower, lower + third

    def sector_center_rad(self, sector: int) -> float:
        lower, upper = self.sector_bounds_rad(sector)
        return math.remainder((lower + upper) / 2, 2 * math.pi)

    def sector_of(self, phi: torch.Tensor) -> torch.Tensor:
        """Sector index (int64, 0-5) of angles ``phi`` (rad, any range); ``NO_SECTOR`` where ``phi`` is NaN.

        Computed in float64; an angle within rounding error (~1e-15 rad) of a boundary may fall on either side.
        """
        phi = phi.to(torch.float64)
        nan = torch.isnan(phi)
        # Angle counter-clockwise from the right half's lower boundary, in [0, 2 pi): sectors are [lower, upper).
        ccw = torch.remainder(torch.where(nan, 0.0, phi) - self.right_lower_rad, 2 * math.pi)
        right = ccw < self.right_span_rad
        third_r = self.right_span_rad / 3
        third_l = (2 * math.pi - self.right_span_rad) / 3
        in_right = 2 - torch.clamp(torch.floor(ccw / third_r), 0, 2)  # right 3 is the lowest
        in_left = 3 + torch.clamp(torch.floor((ccw - self.right_span_rad) / third_l), 0, 2)
        out = torch.where(right, in_right, in_left).to(torch.int64)
        return torch.where(nan, NO_SECTOR, out)

    def half_of(self, phi: torch.Tensor) -> torch.Tensor:
        """Half index (0 right, 1 left) of angles ``phi``; ``NO_SECTOR`` where ``phi`` is NaN."""
        return half_of_sector(self.sector_of(phi))


def half_of_sector(sector: torch.Tensor) -> torch.Tensor:
    """Half index (0 right, 1 left) of sector indices; ``NO_SECTOR`` stays ``NO_SECTOR``."""
    return torch.where(sector < 0, sector, sector // 3)


def angle_about_axis(points: torch.Tensor) -> torch.Tensor:
    """``phi = atan2(y, x)`` (rad, in (-pi, pi]) of points (..., 3) about the optical axis; NaN stays NaN."""
    return torch.atan2(points[..., 1], points[..., 0])


def check_sector(sector: int | str) -> int:
    """The index 0-5 of a sector given by index or name (``"right_1"``, ``"Right 1"``, ``"L2"``...)."""
    if isinstance(sector, str):
        key = sector.strip().lower().replace(" ", "_")
        aliases = {n: i for i, n in enumerate(SECTOR_NAMES)}
        aliases.update({f"{n[0]}{n[-1]}": i for i, n in enumerate(SECTOR_NAMES)})  # r1 ... l3
        if key in aliases:
            return aliases[key]
    elif not isinstance(sector, bool):
        try:
            index = operator.index(sector)  # ints and numpy / torch integer scalars, not floats
        except TypeError:
            index = -1
        if 0 <= index < len(SECTOR_NAMES):
            return index
    raise ValueError(f"sector {sector!r} is not accepted; use an index 0-5 or a name: {', '.join(SECTOR_NAMES)}")


def check_sectors(sectors: int | str | Iterable[int | str] | None) -> tuple[int, ...]:
    """Sector indices from one sector, a collection of them, or None (all six); duplicates removed, order kept."""
    if sectors is None:
        return tuple(range(len(SECTOR_NAMES)))
    if isinstance(sectors, (str, int)) or not isinstance(sectors, Iterable):
        return (check_sector(sectors),)
    out: list[int] = []
    for s in sectors:
        i = check_sector(s)
        if i not in out:
            out.append(i)
    if not out:
        raise ValueError("target sectors must name at least one sector; use None for all six")
    return tuple(out)


def sector_names(indices: Sequence[int]) -> list[str]:
    return [SECTOR_NAMES[i] if i >= 0 else "none" for i in indices]
