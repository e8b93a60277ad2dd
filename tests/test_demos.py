"""Demonstration sets: recording (``python -m mani_skill_cataract.demos record``), ManiSkill's own tools on them
(replay by env states and by actions, obs and control-mode conversion, merge, its dataset), the package's
``affine`` conversion and transition dataset, and bad input.

One small set (3 episodes of ``left_1`` in low poly, the cheap stage) is recorded once for the module through the
command line; the tools run on it in subprocesses, as a user runs them.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from mani_skill_cataract.demos import QUALIFIED_ENV_ID, DemoSetError, open_set, record_set
from mani_skill_cataract.demos import record as record_module
from mani_skill_cataract.demos.convert import convert_set
from mani_skill_cataract.demos.dataset import DemoTransitions
from mani_skill_cataract.envs.cataract_incision import DEFAULT_REWARD
from mani_skill_cataract.incision.sectors import check_sector
from mani_skill_cataract.incision.technique import TechniqueRules
from mani_skill_cataract.surgeons import SurgeonParams, surgeon

SURGEON, STAGE, EPISODES = "left_1", "low_poly", 3
NAME = f"{SURGEON}-{STAGE}"
MANISKILL_REPLAY = [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory"]


def run(cmd: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def demo_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demos")
    cmd = [sys.executable, "-m", "mani_skill_cataract.demos", "record", "--surgeon", SURGEON, "--stage", STAGE]
    out = run(cmd + ["--episodes", str(EPISODES), "--out", str(folder)])
    assert out.returncode == 0, out.stderr[-3000:]
    return folder / f"{NAME}.h5"


def _final_states(path) -> list[dict]:
    """Per episode: the last env state's tissue bits and the articulation, from a set's file."""
    with h5py.File(path) as f:
        return [
            {
                "removed": f[f"{t}/env_states/tissue/removed"][-1],
                "keratome": f[f"{t}/env_states/articulations/keratome"][-1],
            }
            for t in sorted(f.keys(), key=lambda t: int(t.split("_")[1]))
        ]


def _replayed(folder, suffix: str):
    return folder / f"{NAME}.{suffix}.h5"


# --------------------------------------------------------------------------------------------- recording
def test_the_record_command_writes_a_maniskill_trajectory_set(demo_set):
    meta = json.loads(demo_set.with_suffix(".json").read_text())
    info = meta["env_info"]
    assert info["env_id"] == QUALIFIED_ENV_ID
    kwargs = info["env_kwargs"]
    assert kwargs["control_mode"] == "pd_joint_pos" and kwargs["stage"] == STAGE and kwargs["obs_mode"] == "none"
    assert kwargs["technique_rules"] == TechniqueRules().to_dict()
    assert all(kwargs[k] == v for k, v in DEFAULT_REWARD.items())  # the task's constants
    assert meta["source_type"] == "scripted" and SURGEON in meta["source_desc"]
    assert meta["surgeon"]["name"] == SURGEON and meta["clean"] is True
    episodes = meta["episodes"]
    assert len(episodes) == EPISODES
    for ep in episodes:
        assert isinstance(ep["episode_seed"], int) and ep["reset_kwargs"]["seed"] == ep["episode_seed"]
        assert ep["control_mode"] == "pd_joint_pos" and ep["success"] is True
        assert ep["incision"]["sector"] == 3 and ep["incision"]["target_sector"] == 3  # left_1's, and the env's
        assert ep["reset_kwargs"]["options"] == {"target_sector": 3}
        assert 1.5 < ep["incision"]["tunnel_length_mm"] < 2.0 and 10 < ep["incision"]["blade_angle_deg"] < 40
    with open_set(demo_set) as (f, _):
        group = f["traj_0"]
        assert "obs" not in group or not len(group["obs"])  # no observations: replay makes them
        removed = group["env_states/tissue/removed"]
        assert removed.compression == "gzip" and removed.chunks[0] == removed.shape[0]  # chunks span the episode
        assert removed.id.get_storage_size() < removed.size * removed.dtype.itemsize / 100  # zero chunks not stored
        assert removed[-1].any()  # the episode cut
        assert group["actions"].shape == (episodes[0]["elapsed_steps"], 6)


def test_regenerating_a_set_from_its_seeds_gives_the_same_actions(demo_set, tmp_path):
    again = record_set(SURGEON, STAGE, 1, tmp_path, first_seed=1, progress=False)
    with h5py.File(demo_set) as a, h5py.File(again) as b:
        assert np.array_equal(a["traj_1/actions"][()], b["traj_0/actions"][()])  # seed 1 is the set's 2nd episode


def test_successful_episodes_only_unless_failures_are_kept(tmp_path):
    # The novice's seed 3 is a too_posterior entry (the limbus cut: wrong tissue in low poly), seed 2 a success.
    assert surgeon("novice").episode(3)[1] == "too_posterior" and surgeon("novice").episode(2)[1] is None
    kept = json.loads(
        record_set("novice", STAGE, 2, tmp_path, first_seed=2, progress=False).with_suffix(".json").read_text()
    )
    assert [(e["episode_seed"], e["success"], e["defect"]) for e in kept["episodes"]] == [
        (2, True, None),
        (3, False, "too_posterior"),
    ]  # the novice keeps failures by default (it is not clean technique)
    assert kept["clean"] is False and "kept apart" in kept["source_desc"]
    assert kept["episodes"][1]["fail"] is True
    clean = record_set("novice", STAGE, 2, tmp_path, first_seed=2, keep_failures=False, name="only", progress=False)
    seeds = [e["episode_seed"] for e in json.loads(clean.with_suffix(".json").read_text())["episodes"]]
    assert seeds[0] == 2 and 3 not in seeds  # the failing seed skipped


def test_an_interrupted_recording_leaves_the_destination_as_it_was(demo_set, tmp_path, monkeypatch):
    shutil.copy(demo_set, tmp_path / demo_set.name)
    shutil.copy(demo_set.with_suffix(".json"), tmp_path / demo_set.with_suffix(".json").name)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    calls = []
    real = record_module.run_surgeon_episode

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(record_module, "run_surgeon_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        record_set(SURGEON, STAGE, 3, tmp_path, progress=False)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no half file, no stray file


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda d: record_set("nobody", STAGE, 1, d), "surgeon 'nobody' is not known; use one of"),
        (lambda d: record_set(SURGEON, "mid_poly", 1, d), "stage='mid_poly' is not accepted"),
        (lambda d: record_set(SURGEON, STAGE, 1, d, name="a.b"), "without dots"),
        (lambda d: record_set(SURGEON, STAGE, 0, d), "episodes=0"),
        (lambda d: SurgeonParams.for_sector("right_7"), "right_7"),
        (lambda d: SurgeonParams.for_sector(6), "6"),
    ],
)
def test_bad_recording_arguments_are_refused_by_name(tmp_path, call, match):
    with pytest.raises(ValueError, match=match):
        call(tmp_path)
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------- ManiSkill's tools
@pytest.fixture(scope="module")
def replays(demo_set):
    """ManiSkill's own replay command (not the package's wrapper), by env states and by actions, into state
    obs; and by actions into the other obs modes and control modes."""
    traj = ["--traj-path", str(demo_set), "--save-traj", "--allow-failure"]
    jobs = {
        "state": ["--use-env-states", "-o", "state"],
        "actions": ["-o", "state_dict"],
        **{mode: ["-o", mode] for mode in ("rgb", "depth", "pointcloud")},
        **{c: ["-c", c] for c in ("pd_ee_delta_pose", "pd_joint_delta_pos")},
    }
    pending, running, results = list(jobs.items()), {}, {}
    while pending or running:
        while pending and len(running) < 2:  # two at a time: this machine has two cores
            name, args = pending.pop(0)
            running[name] = subprocess.Popen(
                MANISKILL_REPLAY + traj + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        name = next(iter(running))
        proc = running.pop(name)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, (name, err[-3000:])
        results[name] = proc.returncode
    return results


def _episodes(path) -> list[dict]:
    return json.loads(path.with_suffix(".json").read_text())["episodes"]


def test_maniskill_replays_by_env_states_and_by_actions_reproduce_the_cut(demo_set, replays):
    folder = demo_set.parent
    recorded = _final_states(demo_set)
    for suffix in ("state.pd_joint_pos.physx_cpu", "state_dict.pd_joint_pos.physx_cpu"):
        path = _replayed(folder, suffix)
        assert path.exists(), (suffix, sorted(p.name for p in folder.iterdir()))
        assert [e["success"] for e in _episodes(path)] == [True] * EPISODES
        for a, b in zip(recorded, _final_states(path), strict=True):
            assert np.array_equal(a["removed"], b["removed"]), suffix  # the same wound, voxel for voxel
            np.testing.assert_allclose(a["keratome"], b["keratome"], atol=1e-6)


def test_maniskill_converts_observations_and_control_modes_keeping_the_successes(demo_set, replays):
    folder = demo_set.parent
    for suffix in (
        "rgb.pd_joint_pos.physx_cpu",
        "depth.pd_joint_pos.physx_cpu",
        "pointcloud.pd_joint_pos.physx_cpu",
        "none.pd_ee_delta_pose.physx_cpu",
        "none.pd_joint_delta_pos.physx_cpu",
    ):
        path = _replayed(folder, suffix)
        assert path.exists(), (suffix, sorted(p.name for p in folder.iterdir()))
        successes = [e["success"] for e in _episodes(path)]
        assert len(successes) == EPISODES and np.mean(successes) >= 0.98, (suffix, successes)
    with h5py.File(_replayed(folder, "rgb.pd_joint_pos.physx_cpu")) as f:
        rgb = f["traj_0/obs/sensor_data/top/rgb"]
        assert rgb.shape[1:] == (128, 128, 3) and rgb[-1].astype(int).std() > 5
        assert (rgb[-1] != rgb[0]).any()  # the wound and the moved tool show


def test_the_package_converts_to_affine_actions_keeping_the_successes(demo_set, tmp_path):
    path = convert_set(demo_set, "affine", tmp_path)
    assert path.name == f"{NAME}.none.affine.physx_cpu.h5"
    episodes = _episodes(path)
    assert [e["control_mode"] for e in episodes] == ["affine"] * EPISODES
    assert np.mean([e["success"] for e in episodes]) >= 0.98
    with h5py.File(path) as f:
        assert f["traj_0/actions"].shape[1] == 12
    for a, b in zip(_final_states(demo_set), _final_states(path), strict=True):
        assert np.array_equal(a["removed"], b["removed"])


def test_the_package_converts_to_ee_delta_pose_one_action_per_recorded_step(demo_set, tmp_path):
    path = convert_set(demo_set, "pd_ee_delta_pose", tmp_path, obs_mode="state", reward_mode="technique_dense")
    assert path.name == f"{NAME}.state.pd_ee_delta_pose.physx_cpu.h5"
    episodes = _episodes(path)
    assert [e["control_mode"] for e in episodes] == ["pd_ee_delta_pose"] * EPISODES
    assert np.mean([e["success"] for e in episodes]) >= 0.98
    with h5py.File(demo_set) as f, h5py.File(path) as g:
        for i in range(EPISODES):
            actions = g[f"traj_{i}/actions"][()]
            # As many steps as recorded (ManiSkill's replay pads with zero actions), none still.
            assert actions.shape == (f[f"traj_{i}/actions"].shape[0], 6) and np.abs(actions).max() <= 1.0 + 1e-5
            assert len(g[f"traj_{i}/rewards"]) == len(actions) and g[f"traj_{i}/obs"].ndim == 2
    data = DemoTransitions(path, "state", "pd_ee_delta_pose")
    assert data.reward_mode == "technique_dense" and data.rewards is not None
    for a, b in zip(_final_states(demo_set), _final_states(path), strict=True):
        assert np.array_equal(a["removed"], b["removed"])
    with pytest.raises(ValueError, match="control_mode='pd_joint_delta_pos' is not accepted; give one of affine"):
        convert_set(demo_set, "pd_joint_delta_pos", tmp_path)


def test_a_conversion_can_observe_the_target_sector(demo_set, tmp_path):
    # The same states with the target's one-hot (the surgeon's sector, the env's target when recorded) among them.
    plain = convert_set(demo_set, "pd_ee_delta_pose", tmp_path, obs_mode="state")
    told = convert_set(demo_set, "pd_ee_delta_pose", tmp_path, obs_mode="state", observe_target=True)
    assert told.name == f"{NAME}.state+target.pd_ee_delta_pose.physx_cpu.h5"
    with h5py.File(plain) as f, h5py.File(told) as g:
        a, b = f["traj_0/obs"][()], g["traj_0/obs"][()]
    assert b.shape == (a.shape[0], a.shape[1] + 6)
    one_hot = np.eye(6)[check_sector(SURGEON)]
    where = [
        k
        for k in range(a.shape[1] + 1)
        if np.array_equal(b[:, :k], a[:, :k])
        and np.array_equal(b[:, k + 6 :], a[:, k:])
        and (b[:, k : k + 6] == one_hot).all()
    ]
    assert len(where) == 1


def test_maniskill_merges_two_sets_and_its_dataset_loads_a_converted_one(demo_set, replays, tmp_path):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

    for i in range(2):
        (tmp_path / f"in{i}").mkdir()
        for suffix in (".h5", ".json"):
            shutil.copy(demo_set.with_suffix(suffix), tmp_path / f"in{i}" / f"set{suffix}")
    out = tmp_path / "merged.h5"
    cmd = [sys.executable, "-m", "mani_skill.trajectory.merge_trajectory", "-i", str(tmp_path / "in0")]
    done = run(cmd + [str(tmp_path / "in1"), "-o", str(out), "-p", "set.h5"])
    assert done.returncode == 0, done.stderr[-2000:]
    with open_set(out) as (f, meta):
        assert len(meta["episodes"]) == 2 * EPISODES == len(f.keys())
        assert [e["episode_seed"] for e in meta["episodes"]] == [0, 1, 2, 0, 1, 2]
    data = ManiSkillTrajectoryDataset(str(_replayed(demo_set.parent, "state.pd_joint_pos.physx_cpu")))
    steps = sum(e["elapsed_steps"] for e in _episodes(demo_set))
    assert len(data) == steps and data[0]["action"].shape == (6,)


# --------------------------------------------------------------------------------------------- learning data
def test_transitions_pair_each_observation_with_the_next(demo_set, replays):
    path = _replayed(demo_set.parent, "state.pd_joint_pos.physx_cpu")
    data = DemoTransitions(path, obs_mode="state", control_mode="pd_joint_pos")
    lengths = [e["elapsed_steps"] for e in _episodes(demo_set)]
    assert len(data) == sum(lengths) and data.episodes == EPISODES
    first = data[0]
    assert torch.equal(data[1]["obs"], first["next_obs"]) and not torch.equal(first["obs"], first["next_obs"])
    ends = np.cumsum(lengths) - 1
    assert bool(data.terminated[ends].all()) and not bool(data.terminated[: ends[0]].any())  # success ends each
    nested = DemoTransitions(_replayed(demo_set.parent, "rgb.pd_joint_pos.physx_cpu"), "rgb", "pd_joint_pos")
    assert nested[3]["obs"]["sensor_data"]["top"]["rgb"].shape == (128, 128, 3)


def test_transitions_refuse_another_obs_or_control_mode_by_name(demo_set, replays):
    path = _replayed(demo_set.parent, "state.pd_joint_pos.physx_cpu")
    with pytest.raises(DemoSetError, match=r"observations are 'state', not obs_mode='rgb'.*-o rgb"):
        DemoTransitions(path, obs_mode="rgb", control_mode="pd_joint_pos")
    with pytest.raises(DemoSetError, match=r"control mode \['pd_joint_pos'\], not control_mode='pd_ee_delta_pose'"):
        DemoTransitions(path, obs_mode="state", control_mode="pd_ee_delta_pose")
    with pytest.raises(DemoSetError, match="observations are 'none'"):
        DemoTransitions(demo_set, obs_mode="state", control_mode="pd_joint_pos")


# --------------------------------------------------------------------------------------------- bad input
@pytest.fixture
def copy_of(demo_set, tmp_path):
    for suffix in (".h5", ".json"):
        shutil.copy(demo_set.with_suffix(suffix), tmp_path / f"set{suffix}")
    return tmp_path / "set.h5"


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _drop_json(path):
    path.with_suffix(".json").unlink()


def _drop_episode(path):
    with h5py.File(path, "a") as f:
        del f["traj_1"]


def _other_env(path):
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["env_info"]["env_id"] = "PickCube-v1"
    path.with_suffix(".json").write_text(json.dumps(meta))


def _not_json(path):
    path.with_suffix(".json").write_text("{ not json")


@pytest.mark.parametrize(
    "damage, match",
    [
        (_truncate, r"set\.h5: not a readable HDF5 file, truncated or corrupt"),
        (_drop_json, r"set\.json: no such file"),
        (_drop_episode, r"set\.h5: has no traj_1, which set\.json lists"),
        (_other_env, r"set\.json: recorded for env 'PickCube-v1', not this task"),
        (_not_json, r"set\.json: not valid JSON"),
    ],
)
def test_a_damaged_set_is_refused_naming_the_file_and_the_problem(copy_of, damage, match):
    damage(copy_of)
    with pytest.raises(DemoSetError, match=match):
        with open_set(copy_of):
            pass
    with pytest.raises(DemoSetError, match=match):
        DemoTransitions(copy_of, obs_mode="none", control_mode="pd_joint_pos")
    with pytest.raises(DemoSetError, match=match):
        convert_set(copy_of)


def test_the_package_replay_names_a_corrupt_file_and_writes_nothing(copy_of):
    _truncate(copy_of)
    before = sorted(p.name for p in copy_of.parent.iterdir())
    out = run([sys.executable, "-m", "mani_skill_cataract.replay", "--traj-path", str(copy_of), "--save-traj"])
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert str(copy_of) in last and "truncated or corrupt" in last, last
    assert sorted(p.name for p in copy_of.parent.iterdir()) == before
