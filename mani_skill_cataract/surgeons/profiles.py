"""Named surgeons: each a seeded distribution over sectors and a style of the reference surgeon's incision.

The reference paper adapts an agent to one surgeon from that surgeon's demonstrations; its demonstrators each
targeted one sector. A :class:`SurgeonProfile` draws, per episode and from the episode's seed alone, the sector and
the :class:`~mani_skill_cataract.surgeons.reference.SurgeonParams` of one incision: tunnel length, entry offset
from the limbus, speed (in the air and in the tissue) and pauses, the side the hand approaches from (its
handedness), and a hand tremor. :data:`SURGEONS` holds the bundled ones (``python -m
mani_skill_cataract.surgeons.profiles`` prints them):

- ``right_1`` ... ``left_3``: one sector each, the paper's demonstrators;
- ``temporal_right_handed``: mostly Right 2 (the temporal incision a right-handed surgeon makes), some Right 1
  and Right 3; ``temporal_left_handed``: its mirror, mostly Left 2;
- ``novice``: a trembling, hesitant hand whose episodes include bad technique (the reference surgeon's
  :data:`~mani_skill_cataract.surgeons.reference.BAD_INCISIONS`) and failures; its sets are kept apart from the
  clean ones (``clean=False``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from mani_skill_cataract.incision.sectors import SECTOR_NAMES
from mani_skill_cataract.surgeons.reference import BAD_INCISIONS, SurgeonParams

MM, UM = 1e-3, 1e-6
# Drawn tunnels are kept inside the clinical 1.75-2.5 mm and short of 2 mm: on the default eye a longer one needs a
# blade steeper than the path to the chamber allows (the planner then flattens it, or finds no path).
TUNNEL_RANGE_MM = (1.75, 1.95)
ENTRY_RANGE_MM = (0.05, 0.6)  # inside the limbus's front edge: never on it, never central
HANDS = ("right", "left")


@dataclass(frozen=True)
class SurgeonProfile:
    """One surgeon's incisions, as distributions (millimetres, degrees, micrometres; ``(mean, sd)`` pairs).

    Attributes:
        name: the registry key.
        description: one line for tables.
        sector_weights: relative frequency of each sector (``SECTOR_NAMES`` order).
        handedness: ``"right"`` or ``"left"``: the hand approaches from its own side of the incision's line.
        tunnel_length_mm: tunnel the blade angle is chosen for, kept within :data:`TUNNEL_RANGE_MM`.
        entry_offset_mm: how far inside the limbus's front edge the blade enters, within :data:`ENTRY_RANGE_MM`.
        speed: fraction of the per-step limits in the air; ``tissue_speed``: in the eye.
        pause_steps: steps held still at each phase change.
        approach_side_mm: how far to its hand's side of the entry line the approach ends.
        clearance_mm: height of the approach above the corneal apex.
        tremor_um, tremor_deg: the hand's tremor (standard deviation per axis) while the edge is in the eye, or in
            every phase with ``tremor_everywhere``.
        defect_rate: share of episodes made with one of ``defects`` (names of ``BAD_INCISIONS``), drawn evenly.
        clean: whether its episodes are proper technique (the clean sets), or kept apart (a novice's).
    """

    name: str
    description: str
    sector_weights: tuple[float, ...]
    handedness: str = "right"
    tunnel_length_mm: tuple[float, float] = (1.85, 0.05)
    entry_offset_mm: tuple[float, float] = (0.15, 0.03)
    speed: float = 1.0
    tissue_speed: float = 1.0
    pause_steps: int = 0
    approach_side_mm: float = 1.0
    clearance_mm: float = 1.0
    tremor_um: float = 5.0
    tremor_deg: float = 0.05
    tremor_everywhere: bool = False
    defect_rate: float = 0.0
    defects: tuple[str, ...] = ()
    clean: bool = True

    def __post_init__(self):
        if (
            len(self.sector_weights) != len(SECTOR_NAMES)
            or min(self.sector_weights) < 0
            or not sum(self.sector_weights)
        ):
            raise ValueError(
                f"sector_weights={self.sector_weights} is not accepted: {len(SECTOR_NAMES)} non-negative weights "
                f"({', '.join(SECTOR_NAMES)}), not all zero"
            )
        if self.handedness not in HANDS:
            raise ValueError(f"handedness={self.handedness!r} is not accepted; use one of {HANDS}")
        unknown = sorted(set(self.defects) - set(BAD_INCISIONS))
        if unknown:
            raise ValueError(f"defects {unknown} are not accepted; use names of BAD_INCISIONS: {sorted(BAD_INCISIONS)}")
        if not 0.0 <= self.defect_rate <= 1.0 or (self.defect_rate > 0 and not self.defects):
            raise ValueError(f"defect_rate={self.defect_rate} is not accepted: a share in [0, 1], with defects named")

    @property
    def sector_probabilities(self) -> np.ndarray:
        w = np.asarray(self.sector_weights, dtype=np.float64)
        return w / w.sum()

    def episode(self, seed: int) -> tuple[SurgeonParams, str | None]:
        """The incision of the episode with reset seed ``seed``: its params (a fixed sector, the draws made) and
        the name of its defect (None for a proper one). The same seed gives the same episode."""
        rng = np.random.default_rng([int(seed), 7])  # the episode's own stream, apart from the env's
        sector = int(rng.choice(len(SECTOR_NAMES), p=self.sector_probabilities))
        normal = lambda ms, lo, hi: float(np.clip(rng.normal(*ms), lo, hi))  # noqa: E731
        tunnel_mm = normal(self.tunnel_length_mm, *TUNNEL_RANGE_MM)
        entry_mm = normal(self.entry_offset_mm, *ENTRY_RANGE_MM)
        side = 1.0 if self.handedness == "right" else -1.0
        defect = None
        if self.defect_rate > 0 and rng.random() < self.defect_rate:
            defect = self.defects[int(rng.integers(len(self.defects)))]
        params = dict(
            sector=sector,
            seed=int(rng.integers(2**31)),
            tunnel_length_m=tunnel_mm * MM,
            entry_offset_m=entry_mm * MM,
            speed=self.speed,
            tissue_speed=self.tissue_speed,
            pause_steps=self.pause_steps,
            # The blade's +y points to the tool's left: a right hand comes in from the tool's right (-y).
            approach_side_m=-side * self.approach_side_mm * MM,
            clearance_m=self.clearance_mm * MM,
            tremor_m=self.tremor_um * UM,
            tremor_rad=math.radians(self.tremor_deg),
            tremor_everywhere=self.tremor_everywhere,
        )
        if defect is not None:
            params.update(BAD_INCISIONS[defect])
        return SurgeonParams(**params), defect

    def to_dict(self) -> dict:
        """JSON-ready fields (recorded in a demonstration set's metadata)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _one_sector(i: int) -> SurgeonProfile:
    weights = tuple(1.0 if j == i else 0.0 for j in range(len(SECTOR_NAMES)))
    name = SECTOR_NAMES[i]
    return SurgeonProfile(name, f"cuts only in {name}", weights, handedness="right" if i < 3 else "left")


SURGEONS: dict[str, SurgeonProfile] = {p.name: p for p in map(_one_sector, range(len(SECTOR_NAMES)))}
SURGEONS.update(
    temporal_right_handed=SurgeonProfile(
        "temporal_right_handed",
        "right-handed, temporal: mostly right_2, some right_1 and right_3; long tunnels, slow in the tissue, a high approach",
        (0.15, 0.75, 0.10, 0.0, 0.0, 0.0),
        handedness="right",
        tunnel_length_mm=(1.92, 0.02),
        entry_offset_mm=(0.25, 0.05),
        speed=1.0,
        tissue_speed=0.8,
        approach_side_mm=2.0,
        clearance_mm=1.5,
    ),
    temporal_left_handed=SurgeonProfile(
        "temporal_left_handed",
        "left-handed: mostly left_2, some left_1 and left_3; short tunnels, quick, pauses before cutting",
        (0.0, 0.0, 0.0, 0.10, 0.75, 0.15),
        handedness="left",
        tunnel_length_mm=(1.78, 0.02),
        entry_offset_mm=(0.12, 0.03),
        speed=1.0,
        tissue_speed=1.0,
        pause_steps=5,
        approach_side_mm=2.0,
        clearance_mm=1.0,
    ),
    # Not a surgeon to adapt to: a teacher to learn the incision from. The textbook incision in every sector,
    # entered with room on both sides of the entry band, and a hand that trembles 40 um (the most the tissue takes)
    # in every phase: each step then starts a little off the plan and its action corrects back, so a clone learns
    # the corrections too, not only the one path (DART, Laskey et al. 2017), and one told the target cuts there.
    teacher=SurgeonProfile(
        "teacher",
        "a teacher: every sector evenly, entry 0.55 mm inside the limbus, a 40 um tremor in every phase",
        (1.0,) * len(SECTOR_NAMES),
        handedness="right",
        entry_offset_mm=(0.55, 0.03),
        approach_side_mm=0.0,
        tremor_um=40.0,
        tremor_deg=0.4,
        tremor_everywhere=True,
    ),
    novice=SurgeonProfile(
        "novice",
        "a novice: any sector, slow and hesitant, a 20 um tremor, and bad technique in a third of the episodes",
        (1.0,) * len(SECTOR_NAMES),
        handedness="right",
        tunnel_length_mm=(1.85, 0.1),
        entry_offset_mm=(0.25, 0.12),
        speed=0.9,
        tissue_speed=0.7,
        pause_steps=2,
        approach_side_mm=0.5,
        tremor_um=20.0,
        tremor_deg=0.2,
        defect_rate=0.35,
        defects=("too_posterior", "too_flat", "tilted_withdrawal", "blunt_push", "too_deep"),
        clean=False,
    ),
)


def surgeon(name: str) -> SurgeonProfile:
    """The bundled surgeon ``name``."""
    try:
        return SURGEONS[name]
    except KeyError:
        raise ValueError(f"surgeon {name!r} is not known; use one of {sorted(SURGEONS)}") from None


if __name__ == "__main__":
    for p in SURGEONS.values():
        sectors = ", ".join(f"{n} {w:.2f}" for n, w in zip(SECTOR_NAMES, p.sector_probabilities) if w)
        print(f"{p.name:24s} {p.handedness:5s} {'clean' if p.clean else 'apart':5s} {sectors}: {p.description}")
