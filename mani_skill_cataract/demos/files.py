"""Demonstration sets on disk: ManiSkill's trajectory format (``NAME.h5`` + ``NAME.json``), checked when read and
written atomically.

Every tool of the package reads a set through :func:`open_set`, which names the file and what is wrong with it
(missing, truncated or corrupt, its ``.json`` missing or not matching, another env's) instead of h5py's or
json's traceback. Writers go through :func:`atomic_path`: a file appears whole or not at all.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import h5py
from mani_skill.utils.io_utils import CustomJsonEncoder

ENV_ID = "CataractIncision-v1"
# The id the files carry: gym.make imports the plugin from it, so ManiSkill's own tools (replay_trajectory,
# merge_trajectory, ManiSkillTrajectoryDataset) work on the sets without this package's wrappers.
REPO_DEMOS = Path(__file__).resolve().parents[2] / "demos"  # the checkout's bundled sets
QUALIFIED_ENV_ID = f"mani_skill_cataract:{ENV_ID}"
ENV_IDS = (ENV_ID, QUALIFIED_ENV_ID)
# Tissue states are wide (a bit per voxel), change little from step to step and are zero almost everywhere: chunks
# that span an episode's steps let gzip find each step's repeat of the last, and all-zero chunks are not stored
# (about 30 kB per high-poly episode at 0.05 mm, not 30 MB).
CHUNK_COLUMNS = 2048


class DemoSetError(ValueError):
    """A demonstration set that cannot be read as one: the message names the file and the problem."""


def set_paths(path: str | Path) -> tuple[Path, Path]:
    """(h5, json) of a set named by either file or by its path without suffix."""
    path = Path(path)
    stem = str(path.with_suffix("") if path.suffix in (".h5", ".json") else path)  # converted names hold dots
    return Path(stem + ".h5"), Path(stem + ".json")


def read_meta(path: str | Path) -> dict:
    """The set's ``.json``, checked to be a ManiSkill trajectory description of this task."""
    h5_path, json_path = set_paths(path)
    if not json_path.is_file():
        raise DemoSetError(f"{json_path}: no such file (a set is NAME.h5 with its NAME.json beside it)")
    try:
        meta = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DemoSetError(f"{json_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("episodes"), list) or "env_info" not in meta:
        raise DemoSetError(f"{json_path}: not a ManiSkill trajectory description (needs 'env_info' and 'episodes')")
    env_id = (meta.get("env_info") or {}).get("env_id")
    if env_id not in ENV_IDS:
        raise DemoSetError(f"{json_path}: recorded for env {env_id!r}, not this task ({' or '.join(ENV_IDS)})")
    return meta


@contextlib.contextmanager
def open_set(path: str | Path):
    """``with open_set(path) as (h5, meta)``: the set's HDF5 file (read-only) and its checked ``.json``; each
    episode of the JSON must have its ``traj_<id>`` group with as many actions as it has steps."""
    h5_path, json_path = set_paths(path)
    meta = read_meta(path)
    if not h5_path.is_file():
        raise DemoSetError(f"{h5_path}: no such file (its description {json_path.name} is there)")
    try:
        f = h5py.File(h5_path, "r")
    except OSError as e:
        raise DemoSetError(f"{h5_path}: not a readable HDF5 file, truncated or corrupt ({e})") from None
    try:
        for ep in meta["episodes"]:
            name = f"traj_{ep['episode_id']}"
            if name not in f:
                raise DemoSetError(f"{h5_path}: has no {name}, which {json_path.name} lists: the two do not match")
            try:
                steps = f[name]["actions"].shape[0]
            except (KeyError, OSError) as e:
                raise DemoSetError(f"{h5_path}: {name} cannot be read ({e})") from None
            if "elapsed_steps" in ep and steps != ep["elapsed_steps"]:
                raise DemoSetError(
                    f"{h5_path}: {name} has {steps} actions, {json_path.name} says {ep['elapsed_steps']} steps"
                )
        yield f, meta
    finally:
        f.close()


@contextlib.contextmanager
def atomic_path(final: str | Path):
    """``with atomic_path(final) as tmp``: write ``tmp``; on success it replaces ``final`` in one step, on any
    error (or an interrupt) it is removed and ``final`` is left as it was."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.", suffix=".part")
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # as an ordinary new file (mkstemp makes it 0600)
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: str | Path, data: dict) -> None:
    """``data`` as indented JSON at ``path``, atomically (NumPy values as ManiSkill's own writer turns them)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, cls=CustomJsonEncoder))


def copy_compressed(src: str | Path, dst: str | Path) -> None:
    """Copy the trajectories of HDF5 file ``src`` to ``dst`` (atomically), compact: HDF5's newest format (its
    metadata a third of the default's, which for a set of small episodes is most of the file), every dataset
    gzip-compressed, wide ones in chunks spanning all of an episode's steps (see :data:`CHUNK_COLUMNS`) and their
    all-zero chunks not stored at all (they read as zeros)."""
    with atomic_path(dst) as tmp, h5py.File(src, "r") as a, h5py.File(tmp, "w", libver="latest") as b:

        def copy(name: str, obj) -> None:
            if isinstance(obj, h5py.Group):
                b.require_group(name)
                return
            x = obj[()]
            if x.ndim == 0:
                b.create_dataset(name, data=x)
            elif x.ndim == 2 and x.shape[0] > 0 and x.shape[1] > CHUNK_COLUMNS:
                d = b.create_dataset(
                    name,
                    shape=x.shape,
                    dtype=x.dtype,
                    chunks=(x.shape[0], CHUNK_COLUMNS),
                    compression="gzip",
                    compression_opts=9,
                    fillvalue=0,
                )
                for c in range(0, x.shape[1], CHUNK_COLUMNS):
                    if x[:, c : c + CHUNK_COLUMNS].any():
                        d[:, c : c + CHUNK_COLUMNS] = x[:, c : c + CHUNK_COLUMNS]
            else:
                b.create_dataset(name, data=x, compression="gzip", compression_opts=9, shuffle=True)

        a.visititems(copy)
