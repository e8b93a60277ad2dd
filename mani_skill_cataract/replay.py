"""ManiSkill's trajectory replay tool, with this plugin's task registered and the input checked first.

    python -m mani_skill_cataract.replay --traj-path demo.h5 --use-env-states [...]

It takes the same flags as ``python -m mani_skill.trajectory.replay_trajectory`` (``--help``). The package's sets
carry the module-qualified env id, so ManiSkill's own command replays them as well; this one also replays files
recorded with the bare id, and turns a missing, truncated or mismatched file into one line that names it
(ManiSkill's tool stops with h5py's traceback).
"""

from __future__ import annotations

import sys

from mani_skill.trajectory import replay_trajectory

import mani_skill_cataract  # noqa: F401  (registers CataractIncision-v1 in this and in worker processes)
from mani_skill_cataract.demos.files import DemoSetError, open_set


def main(argv: list[str] | None = None) -> None:
    """Run ManiSkill's replay on ``argv`` (the command line's arguments when None)."""
    args = replay_trajectory.parse_args(argv)
    try:
        with open_set(args.traj_path):
            pass
    except DemoSetError as e:
        sys.exit(f"replay: {e}")
    replay_trajectory.main(args)


if __name__ == "__main__":
    main()
