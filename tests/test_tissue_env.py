"""The tissue model inside CataractIncision-v1: info, state save/restore, and the wound in the images.

Record -> replay of a cut (``--use-env-states`` reproduces the tissue state) is in ``test_conformance.py``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import INTO, start_at_temporal_limbus

import mani_skill_cataract  # noqa: F401
from mani_skill_cataract.anatomy import Tissue

ENV_ID = "CataractIncision-v1"
AWAY = np.array([[-0.012, 0.012, 0.028, 0.0, 0.3, 0.0]])  # a tool pose out of the cameras' way


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, obs_mode="rgb+segmentation", control_mode="pd_ee_delta_pose")
    yield e
    e.close()


def test_cutting_into_the_cornea_reports_cut_tissue_per_label(env):
    env.reset(seed=0)
    start_at_temporal_limbus(env)
    totals = []
    for _ in range(10):
        _, _, _, _, info = env.step(INTO)
        totals.append(int(info["tissue_cut"].sum()))
    cut = info["tissue_cut"][0]
    for t in (Tissue.CORNEA_EPITHELIUM, Tissue.CORNEA_STROMA):
        assert cut[t] > 0, t.name
    assert cut[Tissue.IRIS] == 0 and cut[Tissue.LENS] == 0 and int(info["tissue_torn"].sum()) == 0
    assert totals == sorted(totals) and totals[-1] > totals[0]
    assert int(info["tissue_cut_step"].sum()) == totals[-1] - totals[-2]


def test_a_full_entry_into_the_chamber_has_one_internal_opening_and_a_tunnel(env):
    env.reset(seed=0)
    start_at_temporal_limbus(env)
    empty = env.unwrapped.wound_geometry()
    assert torch.isnan(empty["external_width_m"]).all() and int(empty["internal_perforations"][0]) == 0
    for _ in range(16):
        env.step(INTO)
    w = env.unwrapped.wound_geometry()
    assert int(w["internal_perforations"][0]) == 1
    assert 1.5e-3 < float(w["external_width_m"][0]) < 3.2e-3  # the blade is 2.75 mm wide at its shoulders
    assert 0.3e-3 < float(w["tunnel_length_m"][0]) < 2.5e-3
    # Both openings lie on the temporal side, the internal one nearer the axis.
    assert 0 < float(w["internal_center_m"][0, 0]) < float(w["external_center_m"][0, 0])


def _images(env, obs):
    return {c: obs["sensor_data"][c]["rgb"][0].clone() for c in ("top", "side", "corner")}


def _away(env):
    env.unwrapped.agent.robot.set_qpos(torch.tensor(AWAY, dtype=torch.float32))
    return env.unwrapped.get_obs()


def test_the_wound_shows_in_the_cameras_where_it_is_and_nowhere_else(env):
    env.reset(seed=0)
    before = _images(env, _away(env))
    start_at_temporal_limbus(env)
    for _ in range(10):
        env.step(INTO)
    after = _images(env, _away(env))
    for cam in ("top", "side", "corner"):
        assert (after[cam] != before[cam]).any(), cam
    # In the top view (+x right, +y up) the wound lies at the temporal (+x) limbus, on the horizontal meridian.
    changed = (after["top"] != before["top"]).any(-1)
    rows, cols = torch.nonzero(changed, as_tuple=True)
    assert cols.float().mean() > 64 + 25 and (rows.float().mean() - 64).abs() < 10
    far = torch.zeros_like(changed)
    far[:, :60] = True  # the nasal half
    assert not (changed & far).any()


def test_save_cut_more_restore_gives_back_the_grid_counts_and_images(env):
    env.reset(seed=0)
    start_at_temporal_limbus(env)
    for _ in range(6):
        env.step(INTO)
    saved = env.unwrapped.get_state_dict()
    removed = env.unwrapped.tissue.removed.clone()
    images = _images(env, env.unwrapped.get_obs())
    for _ in range(5):
        env.step(INTO)
    assert not torch.equal(env.unwrapped.tissue.removed, removed)
    env.unwrapped.set_state_dict(saved)
    assert torch.equal(env.unwrapped.tissue.removed, removed)
    assert torch.equal(env.unwrapped.tissue.cut_count, saved["tissue"]["cut"])
    restored = _images(env, env.unwrapped.get_obs())
    for cam in images:
        assert torch.equal(restored[cam], images[cam]), cam
    # The flat state vector round-trips too.
    flat = env.unwrapped.get_state()
    env.step(INTO)
    env.unwrapped.set_state(flat)
    assert torch.equal(env.unwrapped.tissue.removed, removed)


def test_a_reset_clears_the_wound(env):
    env.reset(seed=0)
    start_at_temporal_limbus(env)
    for _ in range(8):
        env.step(INTO)
    assert env.unwrapped.tissue.removed.any()
    env.reset(seed=0)
    assert not env.unwrapped.tissue.removed.any() and int(env.unwrapped.tissue.cut_count.sum()) == 0
    clean = gym.make(ENV_ID, obs_mode="rgb", control_mode="pd_ee_delta_pose")
    obs_clean, _ = clean.reset(seed=0)
    obs, _ = env.reset(seed=0)
    assert torch.equal(obs["sensor_data"]["top"]["rgb"], obs_clean["sensor_data"]["top"]["rgb"])
    clean.close()


def _cut(env, steps: int = 10):
    env.reset(seed=0)
    start_at_temporal_limbus(env)
    for _ in range(steps):
        obs, *_ = env.step(INTO)
    return obs


def test_with_state_obs_the_wound_is_painted_when_something_renders(env):
    """Steps queue the wound's painting, and every render path paints it first: with state obs no step paints."""
    state = gym.make(ENV_ID, obs_mode="state", render_mode="rgb_array", control_mode="pd_ee_delta_pose")
    u = state.unwrapped
    state.reset(seed=0)
    clean_view = state.render().clone()
    _cut(state)
    assert u.eye_scene.wound_queued  # queued by the steps
    sensors = u.get_sensor_images()
    assert not u.eye_scene.wound_queued
    obs = _cut(env)  # the same cut with rgb obs
    for cam in ("top", "side", "corner"):
        assert torch.equal(sensors[cam]["rgb"][0], obs["sensor_data"][cam]["rgb"][0]), cam
    _cut(state)
    assert u.eye_scene.wound_queued
    assert (state.render() != clean_view).any() and not u.eye_scene.wound_queued
    state.close()


def test_a_state_env_without_render_mode_builds_no_wound_tiles_and_says_so_when_it_renders():
    """16 actors and textures per env are built only where images are made (thousands of state envs on a GPU
    need none); an image asked of such an env anyway warns that it shows no wound."""
    state = gym.make(ENV_ID, obs_mode="state", control_mode="pd_ee_delta_pose")
    u = state.unwrapped
    assert not u.eye_scene.draws_wound and not any(k.startswith("wound/") for k in u.segmentation_ids)
    _cut(state)
    assert int(u.tissue.cut_count.sum()) > 0  # the model cuts as in any env
    with pytest.warns(UserWarning, match="draws no wound"):
        images = u.get_sensor_images()
    assert images["top"]["rgb"].shape == (1, 128, 128, 3)
    state.close()
    drawn = gym.make(ENV_ID, obs_mode="rgb", control_mode="pd_ee_delta_pose").unwrapped
    assert drawn.eye_scene.draws_wound and sum(k.startswith("wound/") for k in drawn.segmentation_ids) == 16
    drawn.close()
