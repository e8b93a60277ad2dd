"""The constants of CataractIncision-v1's dense reward (the reference paper's equation).

Each is a ``gym.make`` kwarg of the env (``reward_<name>``), registered with its default so that trajectory files
record it. The defaults make success dominate any shaping an episode can collect: 200 steps of correct cuts give at
most 200 * 0.05 = 10 < 20, approaching from 15 mm away 1.5; the time penalty makes hovering cost; failure costs as
much as success earns, so a timeout (at worst -2) beats a failure.

``guide_per_mm`` weighs the ``technique_dense`` reward modes' shaping instead of the paper's two shaping terms: the
decrease of the distance still to go along a textbook incision (:mod:`mani_skill_cataract.incision.guide`), 0.2 per
mm, so a step's full-speed progress (0.2 mm) earns 4x the time penalty.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class RewardParams:
    """Per-step reward terms: ``success`` while successful, ``fail`` on failure, else ``correct`` on a step whose
    edge cuts correct tissue before the wound is opened, otherwise ``-time_penalty + distance_per_mm * delta_d``
    (delta_d: mm closer to the cornea's centroid); in high poly minus ``technique_penalty`` per flag raised.
    ``guide_per_mm``: the ``technique_dense`` modes' potential-based term, per mm of progress along the guide."""

    correct: float = 0.05
    success: float = 20.0
    fail: float = -20.0
    time_penalty: float = 0.01
    distance_per_mm: float = 0.1
    technique_penalty: float = 2.0
    guide_per_mm: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"reward_{f.name}={value!r} is not accepted; give a finite number")
            object.__setattr__(self, f.name, float(value))

    def kwargs(self) -> dict[str, float]:
        """The env kwargs that set these (``reward_<name>``)."""
        return {f"reward_{k}": v for k, v in asdict(self).items()}

    def scale(self, flags: int, max_step_mm: float) -> float:
        """The largest magnitude a step's reward can take with ``flags`` technique flags (0 in low poly), the tip
        moving at most ``max_step_mm`` per axis a step: ``normalized_dense`` divides by it."""
        penalty = flags * abs(self.technique_penalty)
        # A step moves the tip at most sqrt(3) max_step_mm; the guide's distance to go changes at most twice that
        # (the length along it and the distance to it), plus a turn's blade-angle term (small, inside the margin).
        step_mm = math.sqrt(3) * max_step_mm
        shaping = abs(self.time_penalty) + max(abs(self.distance_per_mm), 2 * abs(self.guide_per_mm)) * step_mm
        return max(abs(self.success), abs(self.fail) + penalty, abs(self.correct) + penalty, shaping + penalty)
