"""Shared test setup: keep generated eye meshes out of the user's cache."""
from __future__ import annotations

import pytest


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
