"""Demonstration sets from the command line.

python -m mani_skill_cataract.demos record --surgeon left_2 --stage high_poly --episodes 50 --out demos
python -m mani_skill_cataract.demos bundle                 # every bundled set, into demos/ (regenerates them)
python -m mani_skill_cataract.demos table demos            # their statistics as Markdown
python -m mani_skill_cataract.demos show demos/left_2-high_poly.h5 --out runs/show   # frames, wounds, table
python -m mani_skill_cataract.demos convert demos/left_2-high_poly.h5                # into affine actions
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import tyro

from mani_skill_cataract.demos.convert import ACTIONS, convert_set
from mani_skill_cataract.demos.files import REPO_DEMOS, DemoSetError, atomic_path
from mani_skill_cataract.demos.record import record_set
from mani_skill_cataract.demos.show import show_sets
from mani_skill_cataract.demos.stats import find_sets, markdown_table
from mani_skill_cataract.surgeons.profiles import SURGEONS

BUNDLED_EPISODES = 50
# The set the study's general agent clones holds more: a clone's coverage of the states grows with it.
BUNDLED_SCALE = {("teacher", "high_poly"): 4}
TABLE_BEGIN, TABLE_END = (
    "<!-- table: python -m mani_skill_cataract.demos table demos --readme -->",
    "<!-- end table -->",
)


def record(
    surgeon: str,
    stage: Literal["low_poly", "high_poly"],
    episodes: int,
    out: Path,
    keep_failures: bool = False,
    first_seed: int = 0,
    name: str | None = None,
) -> None:
    """Record a set of a named surgeon's episodes (successful ones unless --keep-failures).

    Args:
        surgeon: a name of mani_skill_cataract.surgeons.SURGEONS.
        stage: the task's stage.
        episodes: how many episodes the set holds.
        out: folder the set (NAME.h5 + NAME.json) is written to.
        keep_failures: keep every episode, with success false where it failed (default for the novice).
        first_seed: the first episode's reset seed; the next ones count up.
        name: the set's name (no dots); default SURGEON-STAGE.
    """
    path = record_set(
        surgeon, stage, episodes, out, keep_failures=keep_failures or None, first_seed=first_seed, name=name
    )
    print(path)


def bundle(out: Path = REPO_DEMOS, episodes: int = BUNDLED_EPISODES, only: list[str] | None = None) -> None:
    """Record every bundled set: each surgeon of SURGEONS in both stages, seeds from 0 (the teacher's high-poly
    set four times as many episodes).

    Args:
        out: folder of the sets.
        episodes: episodes per set.
        only: record only these surgeons.
    """
    names = only or list(SURGEONS)
    for name in names:
        for stage in ("low_poly", "high_poly"):
            print(record_set(name, stage, episodes * BUNDLED_SCALE.get((name, stage), 1), out))


def table(folder: tyro.conf.Positional[Path] = REPO_DEMOS, readme: bool = False) -> None:
    """Print the statistics of the sets in a folder as a Markdown table.

    Args:
        folder: where the sets are.
        readme: also write the table into the folder's README.md, between its table markers.
    """
    text = markdown_table(find_sets(folder))
    print(text)
    if readme:
        path = folder / "README.md"
        doc = path.read_text()
        if TABLE_BEGIN not in doc or TABLE_END not in doc:
            raise SystemExit(f"{path}: no table markers ({TABLE_BEGIN} ... {TABLE_END}) to write between")
        head, rest = doc.split(TABLE_BEGIN, 1)
        _, tail = rest.split(TABLE_END, 1)
        with atomic_path(path) as tmp:
            tmp.write_text(f"{head}{TABLE_BEGIN}\n{text}\n{TABLE_END}{tail}")


def show(paths: tyro.conf.Positional[list[Path]], out: Path, episodes: int = 4, video: bool = True) -> None:
    """Look at sets: the last top-camera frames of a few episodes side by side (PNG) and frame by frame (MP4), a
    polar plot of every episode's wound (PNG) and the sets' table (table.md, printed).

    Args:
        paths: the sets, each by its .h5, its .json or its path without suffix; a folder stands for its sets.
        out: folder the outputs are written to (episodes.png, episodes.mp4, wounds.png, table.md).
        episodes: how many episodes are shown, taken in turn from each set.
        video: write episodes.mp4 (--no-video: only each episode's first and last states are rendered, much
            faster).
    """
    if not paths or episodes < 1:
        raise SystemExit("show: name at least one set (PATH ...) and show at least one episode (--episodes)")
    try:
        shown, files = show_sets(paths, out, episodes=episodes, video=video)
    except DemoSetError as e:
        raise SystemExit(str(e)) from None
    for ep in shown.episodes:
        where = f"{int(ep.wound_mask.sum())} px of the top view changed by the wound" if ep.wound_px else "no wound"
        print(f"{ep.set_name} #{ep.entry['episode_id']}: {len(ep.frames)} frames, {where}")
    print(shown.table)
    for path in files.values():
        print(f"wrote {path}")


def convert(
    path: tyro.conf.Positional[Path],
    out: Path | None = None,
    control_mode: str = "affine",
    obs_mode: str = "none",
    reward_mode: str | None = None,
    observe_target: bool = False,
) -> None:
    """Convert a pd_joint_pos set into the reference paper's affine actions (ManiSkill's replay converts only into
    its *ee* and joint-delta modes) or into pd_ee_delta_pose with one action per recorded step (ManiSkill's replay
    pads its conversion with zero actions), written as NAME.<obs mode>.<control mode>.physx_cpu.h5 (+ .json).

    Args:
        path: the set.
        out: folder of the converted set; default: beside the set.
        control_mode: affine or pd_ee_delta_pose.
        obs_mode: observations to record with it (none: replay makes them later).
        reward_mode: rewards to record with it (default: the set's reward mode).
        observe_target: observations with the target sector's one-hot (the surgeon's sector), for a policy that is
            told where to cut.
    """
    if control_mode not in ACTIONS:
        raise SystemExit(f"--control-mode {control_mode!r} is not accepted; give one of {', '.join(ACTIONS)}")
    try:
        print(
            convert_set(
                path, control_mode, out, obs_mode=obs_mode, reward_mode=reward_mode, observe_target=observe_target
            )
        )
    except DemoSetError as e:
        raise SystemExit(str(e)) from None


def main() -> None:
    tyro.extras.subcommand_cli_from_dict(dict(record=record, bundle=bundle, table=table, show=show, convert=convert))


if __name__ == "__main__":
    main()
