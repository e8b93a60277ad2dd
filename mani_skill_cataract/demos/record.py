"""Recording demonstration sets: a named surgeon's episodes through ManiSkill's ``RecordEpisode``.

Sets are recorded in ``pd_joint_pos``, the one mode ManiSkill's replay converts from (into the ``*ee*`` and joint
delta modes; :mod:`mani_skill_cataract.demos.convert` converts into ``affine``). The surgeon plans in
``pd_ee_delta_pose`` and the env is driven with the joint targets those actions set
(:meth:`~mani_skill_cataract.agents.keratome.Keratome.joint_targets`): the same drives, the same motion.

A set holds actions and env states, no observations (replay makes them in any obs mode), integer reset seeds
(replay asserts seed = episode seed), ``source_type`` / ``source_desc``, the task's constants in the env kwargs,
and the module-qualified env id. Each episode's entry in the ``.json`` also carries what the incision did
(``incision``: sector, wound measures, flags; ``surgeon``, ``defect``), which ManiSkill's tools ignore and keep.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import gymnasium as gym
import torch
from mani_skill.utils.wrappers.record import RecordEpisode
from tqdm import tqdm

from mani_skill_cataract.anatomy.meshes import STAGES
from mani_skill_cataract.demos.files import QUALIFIED_ENV_ID, copy_compressed, set_paths, write_json
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS
from mani_skill_cataract.incision.tracker import WOUND_INDEX_KEYS, WOUND_VALUE_KEYS
from mani_skill_cataract.surgeons.profiles import SurgeonProfile, surgeon
from mani_skill_cataract.surgeons.reference import DEFAULT_MAX_STEPS, ReferenceSurgeon

RECORD_CONTROL_MODE = "pd_joint_pos"
MAX_ATTEMPTS_PER_EPISODE = 4  # successful-only sets give up past this many tries per kept episode
# info entries an episode's summary keeps (scalars per env), beside its flags
SUMMARY_KEYS = WOUND_INDEX_KEYS + WOUND_VALUE_KEYS + ("target_sector", "chamber_depth_mm")


def set_name(surgeon_name: str, stage: str) -> str:
    """The bundled name of a set: no dots (ManiSkill's replay cuts output names at the first one)."""
    return f"{surgeon_name}-{stage}"


def check_name(name: str) -> str:
    if not name or "." in name or "/" in name:
        raise ValueError(f"set name {name!r} is not accepted: a file name without dots or slashes")
    return name


def recording_env(
    stage: str, out_dir: str | Path, name: str, source_type: str, source_desc: str, **env_kwargs
) -> RecordEpisode:
    """``CataractIncision-v1`` in ``pd_joint_pos`` wrapped in ``RecordEpisode`` writing ``out_dir/name.h5``:
    env states on, no video, episodes saved only by ``flush_trajectory(save=...)`` (so an attempt can be
    discarded). Any gym.make kwargs may be added (``obs_mode``, ``render_mode``, ``target_sector``, ...)."""
    if stage not in STAGES:
        raise ValueError(f"stage={stage!r} is not accepted; use one of {list(STAGES)}")
    kwargs = dict(obs_mode="none", control_mode=RECORD_CONTROL_MODE, stage=stage) | env_kwargs
    env = gym.make(QUALIFIED_ENV_ID, **kwargs)
    return RecordEpisode(
        env,
        output_dir=str(out_dir),
        trajectory_name=check_name(name),
        save_video=False,
        save_on_reset=False,
        record_env_state=True,
        source_type=source_type,
        source_desc=source_desc,
    )


def episode_summary(info: dict, steps: int, blade_angle_deg: float | None = None) -> dict:
    """What one episode's incision did, from its last ``info`` (one env): JSON-ready. ``blade_angle_deg``: the
    blade plane's angle to the iris plane when the wound opened (None: it never did)."""
    out = {k: info[k].reshape(-1)[0].item() for k in SUMMARY_KEYS}
    out["blade_angle_deg"] = blade_angle_deg
    out["flags"] = [f for f in TECHNIQUE_FLAGS if bool(info[f"technique_{f}"].reshape(-1)[0])]
    out.update(success=bool(info["success"].reshape(-1)[0]), fail=bool(info["fail"].reshape(-1)[0]), steps=steps)
    return out


def run_surgeon_episode(env, profile: SurgeonProfile, seed: int, max_steps: int) -> tuple[dict, str | None]:
    """One episode of ``profile`` with reset seed ``seed`` on a recording env; returns its summary and defect."""
    params, defect = profile.episode(seed)
    _, info = env.reset(seed=seed, options=dict(target_sector=params.sector))  # the env's target: the surgeon's
    actor = ReferenceSurgeon(env, params)
    actor.reset(seed, info)
    steps, angle = 0, None
    for steps in range(1, max_steps + 1):
        _, _, terminated, truncated, info = env.step(actor.act())
        if angle is None and bool(info["incision_opened"].reshape(-1)[0]):
            angle = float(info["blade_angle_deg"].reshape(-1)[0])  # the blade in the tunnel, its tip in the chamber
        if bool(terminated.any() | truncated.any()) or bool(actor.done.all()):
            break
    return episode_summary(info, steps, angle), defect


def record_set(
    surgeon_name: str,
    stage: str,
    episodes: int,
    out_dir: str | Path,
    *,
    keep_failures: bool | None = None,
    first_seed: int = 0,
    name: str | None = None,
    progress: bool = True,
) -> Path:
    """Record ``episodes`` episodes of the named surgeon in ``stage`` to ``out_dir/name.h5`` (+ ``.json``).

    Seeds run from ``first_seed`` up. By default only successful episodes are kept (the seeds of the others are
    skipped), so the set has ``episodes`` successes; ``keep_failures`` keeps every episode (the default for a
    surgeon that is not ``clean``). Written atomically: until the whole set is recorded, nothing appears at the
    destination, and an interrupted run leaves an existing set as it was. Returns the ``.h5`` path.
    """
    profile = surgeon(surgeon_name)
    if episodes < 1:
        raise ValueError(f"episodes={episodes} is not accepted: at least 1")
    keep_failures = (not profile.clean) if keep_failures is None else keep_failures
    name = check_name(name or set_name(surgeon_name, stage))
    h5_path = set_paths(Path(out_dir) / name)[0]
    desc = (
        f"{profile.name} ({profile.description}), the reference surgeon's script with this surgeon's style, "
        f"planned in pd_ee_delta_pose and driven as pd_joint_pos targets; "
        + ("every episode kept" if keep_failures else "successful episodes only")
        + ("; not clean technique: kept apart from the clean sets" if not profile.clean else "")
    )
    threads = torch.get_num_threads()
    # One env's small tensors: torch's thread pool only adds stalls (an episode took 1.7x as long on 2 threads).
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:  # RecordEpisode writes as it goes: to a scratch folder
            _record(profile, stage, episodes, tmp, name, desc, keep_failures, first_seed, progress, h5_path)
    finally:
        torch.set_num_threads(threads)
    return h5_path


def _record(
    profile: SurgeonProfile,
    stage: str,
    episodes: int,
    tmp: str,
    name: str,
    desc: str,
    keep_failures: bool,
    first_seed: int,
    progress: bool,
    h5_path: Path,
) -> None:
    """:func:`record_set`'s episodes, recorded in the scratch folder ``tmp``, then written to ``h5_path``."""
    env = recording_env(stage, tmp, name, "scripted", desc)
    kept, seed = [], first_seed
    bar = tqdm(total=episodes, desc=name, unit="ep", disable=not progress)
    try:
        while len(kept) < episodes:
            if seed - first_seed >= episodes * MAX_ATTEMPTS_PER_EPISODE:
                raise RuntimeError(
                    f"{name}: only {len(kept)} of {episodes} successful episodes in {seed - first_seed} "
                    "tries; pass keep_failures=True (--keep-failures) to keep every episode"
                )
            # (ManiSkill's specs hold no max_episode_steps; its TimeLimit truncates at the registered 200.)
            summary, defect = run_surgeon_episode(env, profile, seed, DEFAULT_MAX_STEPS)
            save = keep_failures or summary["success"]
            env.flush_trajectory(save=save)
            if save:
                kept.append(dict(surgeon=profile.name, defect=defect, incision=summary))
                bar.update(1)
            seed += 1
    finally:
        bar.close()
        env.close()
    write_set(Path(tmp) / f"{name}.h5", None, kept, h5_path, surgeon=profile.to_dict(), clean=profile.clean)


def write_set(recorded: Path, meta: dict | None, episodes: list[dict], h5_path: Path, **extra) -> None:
    """Finish a set ``RecordEpisode`` wrote to ``recorded`` (``.h5``, its env closed): its description ``meta``
    (None: the ``.json`` RecordEpisode wrote beside it) with each episode's entry updated with ``episodes[i]``, the
    set's with ``extra`` and the module-qualified env id; then the ``.h5`` compressed and both files written
    atomically to ``h5_path`` and its ``.json``."""
    meta = json.loads(set_paths(recorded)[1].read_text()) if meta is None else meta
    for entry, more in zip(meta["episodes"], episodes, strict=True):
        entry.update(more)
    meta["env_info"]["env_id"] = QUALIFIED_ENV_ID
    meta.update(extra)
    copy_compressed(recorded, h5_path)
    write_json(set_paths(h5_path)[1], meta)


def summaries(meta: dict) -> list[dict]:
    """The per-episode incision summaries of a set's metadata (``episodes[i]["incision"]``)."""
    return [ep["incision"] for ep in meta["episodes"] if "incision" in ep]
