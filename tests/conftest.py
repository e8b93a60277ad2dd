"""Shared test setup: keep generated eye meshes out of the user's cache; one env per distinct kwargs per module."""

from __future__ import annotations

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
