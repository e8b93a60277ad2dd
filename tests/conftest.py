"""Shared test setup: keep generated eye meshes out of the user's cache; one env per distinct kwargs per module;
a small demonstration set converted for learning."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import pytest

import mani_skill_cataract  # noqa: F401  (registers the task)


@pytest.fixture(scope="session", autouse=True)
def _eye_mesh_cache(tmp_path_factory):
    """Point ``MANI_SKILL_CATARACT_CACHE`` at a fresh folder for the whole session.

    Meshes of non-default eyes (``eye_params``, ``randomize_anatomy``) are generated on first use and cached
    there; ``mani_skill_cataract.anatomy.eye.mesh_dir`` reads the variable each time it is called.
    """
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("mani_skill_cataract_cache")
        mp.setenv("MANI_SKILL_CATARACT_CACHE", str(path))
        yield path


@pytest.fixture(scope="module")
def make_env():
    """``make_env(**kwargs)``: a gym.make'd CataractIncision-v1, made once per distinct kwargs for the whole module."""
    envs: dict[tuple, gym.Env] = {}

    def get(**kwargs) -> gym.Env:
        key = tuple(sorted((k, repr(v)) for k, v in kwargs.items()))
        if key not in envs:
            envs[key] = gym.make("CataractIncision-v1", **kwargs)
        return envs[key]

    yield get
    for env in envs.values():
        env.close()


@pytest.fixture(scope="session")
def surgeon_set(tmp_path_factory):
    """Two high-poly episodes of the right_2 surgeon, recorded by the package's command and converted for learning:
    state observations, pd_ee_delta_pose actions (one per recorded step), rewards in normalized_technique_dense
    (what baselines/ppo.py's --bc-demos and baselines/gail.py's --demos take)."""
    from mani_skill_cataract.demos.convert import convert_set

    folder = tmp_path_factory.mktemp("surgeon_set")
    cmd = [sys.executable, "-m", "mani_skill_cataract.demos", "record", "--surgeon", "right_2"]
    out = subprocess.run(cmd + ["--stage", "high_poly", "--episodes", "2", "--out", str(folder)], capture_output=True)
    assert out.returncode == 0, out.stderr[-3000:]
    source = folder / "right_2-high_poly.h5"
    return convert_set(source, "pd_ee_delta_pose", obs_mode="state", reward_mode="normalized_technique_dense")
