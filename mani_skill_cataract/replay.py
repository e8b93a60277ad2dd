"""ManiSkill's trajectory replay tool, with this plugin's task registered.

    python -m mani_skill_cataract.replay --traj-path demo.h5 --use-env-states [...]

ManiSkill's ``python -m mani_skill.trajectory.replay_trajectory`` imports only ManiSkill's own tasks; this
takes the same flags (``--help``) after importing ``mani_skill_cataract``.
"""

from __future__ import annotations

from mani_skill.trajectory import replay_trajectory

import mani_skill_cataract  # noqa: F401  (registers CataractIncision-v1 in this and in worker processes)


def main(argv: list[str] | None = None) -> None:
    """Run ManiSkill's replay on ``argv`` (the command line's arguments when None)."""
    replay_trajectory.main(replay_trajectory.parse_args(argv))


if __name__ == "__main__":
    main()
