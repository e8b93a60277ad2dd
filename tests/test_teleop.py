"""Teleoperation (mani_skill_cataract.teleop): the key map's edge cases, the viewer's key reading on a stand-in
window, and a whole scripted session, headless: the set it writes holds the one saved episode, its actions are the
joint targets of the scripted moves, and they replay to the same states."""

from __future__ import annotations

import math
import sys
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from mani_skill_cataract import teleop
from mani_skill_cataract.agents.keratome import Keratome
from mani_skill_cataract.demos.files import QUALIFIED_ENV_ID, open_set
from mani_skill_cataract.rotations import euler_zyx_to_matrix
from mani_skill_cataract.teleop import (
    COMMAND_KEYS,
    MIN_SPEED,
    MOTION_KEYS,
    SAPIEN_KEYS,
    ScriptedKeys,
    SpaceMouse,
    ViewerKeys,
    check_speed,
    ee_action,
    faster,
    motion_command,
    record_session,
    slower,
)

STEP_M = Keratome.MAX_STEP_TRANSLATION_M  # 0.2 mm: one full-speed step
STEP_RAD = Keratome.MAX_STEP_ROTATION_RAD  # 2 deg
QPOS = slice(13, 19)  # an articulation's state: root pose (7), root velocity (6), qpos, qvel


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    return euler_zyx_to_matrix(*(torch.tensor([a], dtype=torch.float64) for a in (yaw, pitch, roll)))[0].numpy()


class Lines:
    """A readout that keeps what it is given."""

    def __init__(self):
        self.lines, self.messages = [], []

    def status(self, line):
        self.lines.append(line)

    def say(self, message):
        self.messages.append(message)


# ------------------------------------------------------------------------------------------------ the key map
def test_the_key_map_uses_keys_sapien_reads_and_not_the_viewers():
    keys = set(MOTION_KEYS) | set(COMMAND_KEYS)
    assert len(keys) == len(MOTION_KEYS) + len(COMMAND_KEYS)  # no key does two things
    assert keys <= SAPIEN_KEYS
    assert not keys & {"w", "a", "s", "d", "f", "esc"}  # the viewer's own camera keys
    # six axes, each with a + and a - key
    assert sorted(MOTION_KEYS.values()) == [(axis, sign) for axis in range(6) for sign in (-1, 1)]


def test_speed_stays_within_0_and_1():
    assert faster(0.5) == 1.0 and faster(1.0) == 1.0 and faster(0.75) == 1.0
    speed = 1.0
    for _ in range(2000):  # halving this often would underflow to 0 without the floor
        speed = slower(speed)
        assert 0 < speed <= 1
    assert speed == MIN_SPEED
    assert slower(MIN_SPEED / 4) == MIN_SPEED / 4  # a smaller starting speed stays, never reaches 0
    assert slower(0.5) == 0.25
    for bad in (0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"speed=.*\(0, 1\]"):
            check_speed(bad)


def test_the_frame_decides_the_direction_of_a_move():
    rot = rotation(0.7, 0.4, 0.2)  # yawed, pitched tip-down, rolled
    forward, up = motion_command({"i"}), motion_command({"u"})
    np.testing.assert_allclose(ee_action(forward, "world", 0.5, rot), [0.5, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(ee_action(forward, "tool", 0.5, rot)[:3], 0.5 * rot[:, 0])
    np.testing.assert_allclose(ee_action(up, "tool", 1.0, rot)[:3], rot[:, 2])
    assert not np.allclose(ee_action(forward, "tool", 1.0, rot), ee_action(forward, "world", 1.0, rot))
    # rotations turn about the tool's axes in the tool frame, the world's in the world frame
    roll = motion_command({"1"})
    np.testing.assert_allclose(ee_action(roll, "tool", 1.0, rot)[3:], rot[:, 0])
    np.testing.assert_allclose(ee_action(roll, "world", 1.0, rot)[3:], [1, 0, 0])
    # opposite keys cancel; a tool-frame diagonal is scaled down whole (per-axis clipping would bend it)
    assert not motion_command({"i", "k"}).any()
    diagonal = ee_action(motion_command({"i", "j"}), "tool", 1.0, rotation(math.pi / 4, 0, 0))
    np.testing.assert_allclose(diagonal, [0, 1, 0, 0, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="frame='body'.*'tool', 'world'"):
        ee_action(forward, "body", 1.0, rot)


def test_viewer_keys_hold_motion_and_press_commands_once():
    window = SimpleNamespace(down=set(), pressed=set())
    window.key_down = lambda k: k in window.down
    window.key_press = lambda k: k in window.pressed
    viewer = SimpleNamespace(window=window, closed=False)
    keys = ViewerKeys(SimpleNamespace(unwrapped=SimpleNamespace(viewer=viewer)))

    window.down, window.pressed = {"i", "t"}, {"t"}
    assert keys.poll() == {"i", "t"}
    window.pressed = {"t"}  # held on: the window's key_press repeats, the frame toggles once
    assert keys.poll() == {"i"}
    window.down, window.pressed = set(), {"enter"}  # pressed and released within one frame
    assert keys.poll() == {"enter"}
    window.pressed = set()
    assert keys.poll() == set()
    viewer.closed = True
    assert keys.poll() is None


def test_scripted_keys_play_then_close_and_reject_unknown_keys():
    keys = ScriptedKeys([{"i"}, set()])
    assert keys.poll() == {"i"} and keys.poll() == set() and keys.poll() is None
    with pytest.raises(ValueError, match=r"keys \['w'\] are not accepted"):
        ScriptedKeys([{"w"}])


def test_space_mouse_is_optional_and_has_a_deadzone(monkeypatch):
    lines = Lines()
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # importing it raises ImportError
    assert SpaceMouse.find(lines) is None
    assert len(lines.messages) == 1 and "keyboard only" in lines.messages[0]
    state = SimpleNamespace(x=0.05, y=-0.5, z=1.5, roll=0.0, pitch=-0.1, yaw=0.9)
    mouse = SpaceMouse(SimpleNamespace(read=lambda: state))
    np.testing.assert_allclose(mouse.read(), [0, -0.5, 1, 0, 0, 0.9])


def test_an_existing_set_is_not_overwritten(tmp_path):
    (tmp_path / "teleop-low_poly.json").write_text("{}")
    with pytest.raises(FileExistsError, match="teleop-low_poly.h5 exists"):
        record_session("low_poly", tmp_path, keys=ScriptedKeys([]))
    with pytest.raises(ValueError, match="frame='side'"):
        record_session("low_poly", tmp_path, name="other", frame="side")


# ------------------------------------------------------------------------------------------------ a session
# Coarse voxels: the tests' fresh cache builds this grid in seconds, the default one in a minute; these tests are about
# the tool's motion and the recording, not the cut.
HEADLESS = dict(obs_mode="state", render_backend="none", voxel_size_m=0.2e-3)
# The saved episode's frames: 3 steps forward along the blade (tool frame, speed 0.5), to the world frame, 2 steps up,
# to full speed, a step to -y and one yawing about the world's z.
SAVED = [{"i"}] * 3 + [{"t"}] + [{"u"}] * 2 + [{"up"}, {"l"}, {"5"}]
SCRIPT = (
    [set()]  # an idle frame: no step
    + SAVED
    + [{"enter"}]  # save (7 steps), reset with seed 1
    + [{"i", "k"}, {"i"}, {"i"}]  # cancelling keys (no step), then two steps
    + [{"delete"}]  # discard, reset with seed 2
    + [{"enter"}]  # nothing to save
    + [{"k"}, {"q"}]  # a step, then quit: dropped
)


def test_a_scripted_session_records_one_episode_that_replays(tmp_path):
    lines = Lines()
    path = record_session("low_poly", tmp_path, keys=ScriptedKeys(SCRIPT), speed=0.5, readout=lines, **HEADLESS)
    assert path == tmp_path / "teleop-low_poly.h5"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["teleop-low_poly.h5", "teleop-low_poly.json"]
    assert any("saved episode 1: seed 0, 7 steps" in m for m in lines.messages)
    assert any("discarded the episode of seed 1 (2 steps)" in m for m in lines.messages)
    assert any("nothing to save" in m for m in lines.messages)

    with open_set(path) as (f, meta):
        assert meta["source_type"] == teleop.SOURCE_TYPE and meta["env_info"]["env_id"] == QUALIFIED_ENV_ID
        env_kwargs = meta["env_info"]["env_kwargs"]
        assert env_kwargs["control_mode"] == "pd_joint_pos" and env_kwargs["obs_mode"] == "none"
        assert "render_mode" not in env_kwargs
        (episode,) = meta["episodes"]
        assert episode["elapsed_steps"] == 7 and episode["episode_seed"] == 0
        assert episode["surgeon"] == "teleop" and episode["defect"] is None and episode["incision"]["steps"] == 7
        traj = f[f"traj_{episode['episode_id']}"]
        actions = traj["actions"][()]
        states = traj["env_states/articulations/keratome"][()]
        assert len(traj["obs"]) == 0  # no observations, as in the scripted sets
    assert actions.shape == (7, 6) and states.shape[0] == 8

    # Each step moved the tip as its keys said, by 0.2 mm x speed, and its action is the joint targets of that move.
    qpos = states[:, QPOS].astype(np.float64)
    tool_x = [rotation(*q[3:6])[:, 0] for q in qpos]
    expected = [0.5 * STEP_M * tool_x[t] for t in range(3)]  # i, tool frame, speed 0.5
    expected += [np.array([0, 0, 0.5 * STEP_M])] * 2  # u, world frame
    expected += [np.array([0, -STEP_M, 0]), np.zeros(3)]  # l at speed 1, then the yaw step
    for t, move in enumerate(expected):
        np.testing.assert_allclose(qpos[t + 1, :3] - qpos[t, :3], move, atol=5e-9, err_msg=f"step {t}")
        np.testing.assert_allclose(actions[t, :3] - qpos[t, :3], move, atol=5e-9, err_msg=f"step {t}")
    turns = np.zeros((7, 3))
    turns[6, 0] = STEP_RAD  # 5: yaw + about the world's z, at speed 1
    np.testing.assert_allclose(np.diff(qpos[:, 3:6], axis=0), turns, atol=1e-5)  # the drives settle to 0.02 %
    np.testing.assert_allclose(actions[:, 3:6] - qpos[:-1, 3:6], turns, atol=1e-6)

    # The readout: a line per step, reset and setting; the first reads the start's edge-to-eye distance.
    assert len(lines.lines) == 3 + 10 + 2  # 3 resets, 10 steps, 2 settings (t, up)
    # reset, 3 steps, t, 2 steps, up, 2 steps: the 7th step's line is the 10th
    assert "step 7/200" in lines.lines[9] and "| world x1" in lines.lines[9]

    # The episode replays: the same actions from the same seed make the same states.
    env = gym.make(QUALIFIED_ENV_ID, **env_kwargs)
    try:
        env.reset(seed=episode["episode_seed"])
        edge_mm = 1e3 * float(env.unwrapped.edge_to_eye_distance()[0])
        assert f"edge-eye {edge_mm:+6.2f} mm" in lines.lines[0] and "sector none" in lines.lines[0]
        replayed = [env.unwrapped.get_state_dict()["articulations"]["keratome"].numpy()[0]]
        for action in actions:
            env.step(torch.as_tensor(action[None]))
            replayed.append(env.unwrapped.get_state_dict()["articulations"]["keratome"].numpy()[0])
    finally:
        env.close()
    np.testing.assert_allclose(np.stack(replayed), states, atol=1e-6)


def test_motion_stops_once_the_episode_has_ended(tmp_path):
    lines = Lines()
    script = [{"u"}] * 5 + [{"enter"}, {"q"}]  # 5 frames up, but the episode is truncated after 3 steps
    path = record_session(
        "low_poly", tmp_path, name="short", keys=ScriptedKeys(script), readout=lines, max_episode_steps=3, **HEADLESS
    )
    assert [m for m in lines.messages if "has ended" in m] == [
        "the episode has ended: enter saves it, delete discards it"
    ]  # said once, though the key stayed down two frames more
    assert "| time up | step 3/3 |" in lines.lines[3] and len(lines.lines) == 1 + 3 + 1  # resets and steps only
    with open_set(path) as (f, meta):
        assert meta["episodes"][0]["elapsed_steps"] == 3
        assert f["traj_0/truncated"][()].tolist() == [False, False, True]
