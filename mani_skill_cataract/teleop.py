"""The surgeon in the loop: drive the keratome's tip by keyboard (or a space mouse) and record demonstrations.

    python -m mani_skill_cataract.teleop --stage low_poly --out demos [--name NAME] [--frame tool] [--speed 0.5]

SAPIEN's viewer shows the scene, with a "Sensor cameras" window holding the task's three sensor views (top, side,
corner: what a policy sees); the terminal prints the key map, then one line per step (edge-to-eye distance, the
wound's sector, tunnel length, the flags raised, success or failure). Episodes are recorded as the scripted sets
are (:mod:`mani_skill_cataract.demos.record`): ``pd_joint_pos`` joint targets of the commanded
``pd_ee_delta_pose`` motion, env states, no observations. A kept episode ends with Enter, a discarded one with
Delete; q (or closing the viewer's window) writes the set. An interrupted session (Ctrl+C) writes nothing:
episodes are recorded into a temporary folder and the set appears at the destination whole, or not at all.

The env steps only while a motion key is held (or the space mouse is deflected): time spent looking costs no
episode steps, and the tool, position driven and settled within a step, does not move between them. Once the
episode has ended (success, failure, or its step limit) motion stops; save or discard it.

The loop (:class:`Teleoperator`) takes its keys from any object with ``poll() -> set[str] | None`` (the keys of
this frame, None once the source is closed): :class:`ViewerKeys` reads the viewer's window, :class:`ScriptedKeys`
plays a list, so the whole loop runs headless (``render_mode=None``) in tests.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import h5py
import numpy as np
import torch
import tyro
from mani_skill.utils import gym_utils
from sapien import internal_renderer as R
from sapien.utils.viewer.plugin import Plugin

from mani_skill_cataract.demos.files import set_paths
from mani_skill_cataract.demos.record import check_name, episode_summary, recording_env, set_name, write_set
from mani_skill_cataract.incision.sectors import SECTOR_NAMES
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS
from mani_skill_cataract.rotations import quat_to_matrices

FRAMES = ("tool", "world")
SOURCE_TYPE = "teleoperation"
SURGEON = "teleop"
EE_MODE = "pd_ee_delta_pose"  # what the keys command; recorded as the joint targets it sets
SPEED_STEP = 2.0  # faster / slower multiply / divide the speed by this
MIN_SPEED = 1 / 32  # slower stops here (6 um per step); a smaller starting speed is kept as it is
SPACEMOUSE_DEADZONE = 0.15  # deflections below this read as zero: a resting space mouse must not step the env
SENSORS = ("top", "side", "corner")
SENSOR_VIEW_PX = 256  # the 128 px sensor images, shown twice their size

# Motion keys, held: key -> (index into the 6-d command, sign). Translation of the tip along x, y, z, then rotation
# about x, y, z through the tip; in the tool frame x runs along the blade to the tip, y across it, z off its face.
# The keys are ManiSkill's manual-control ones (i/k, j/l, u/o, 1-6), none of which the viewer uses (w/a/s/d, f, esc).
MOTION_KEYS: dict[str, tuple[int, int]] = {
    "i": (0, 1),
    "k": (0, -1),
    "j": (1, 1),
    "l": (1, -1),
    "u": (2, 1),
    "o": (2, -1),
    "1": (3, 1),
    "2": (3, -1),
    "3": (4, 1),
    "4": (4, -1),
    "5": (5, 1),
    "6": (5, -1),
}
# Command keys, acting once per press. The order is the order they act in within one frame: settings, then (after
# the motion) the episode's end.
COMMAND_KEYS: dict[str, str] = {
    "h": "help",
    "t": "frame",
    "up": "faster",
    "down": "slower",
    "enter": "save",
    "delete": "discard",
    "q": "quit",
}
SETTINGS, ENDINGS = ("help", "frame", "faster", "slower"), ("save", "discard", "quit")
# Every key name SAPIEN 3.0's window accepts (others raise): what the key map may use.
SAPIEN_KEYS = frozenset(
    [chr(c) for c in range(ord("a"), ord("z") + 1)]
    + [str(d) for d in range(10)]
    + "space esc escape tab enter insert home delete end pageup pagedown up down left right".split()
)
KEY_HELP = """\
keratome teleoperation: keys act in the viewer window (its mouse and w/a/s/d move the view)
  i / k    tip forward / back  (+x / -x)      1 / 2    roll  about x  + / -
  j / l    tip left / right    (+y / -y)      3 / 4    pitch about y  + / -
  u / o    tip up / down       (+z / -z)      5 / 6    yaw   about z  + / -
  t        frame: tool (x along the blade, z off its face) or world (x temporal, z up the optical axis)
  up/down  speed x2 / /2  (1 = 0.2 mm and 2 deg per step)
  enter    save the episode, next seed      delete   discard it, next seed
  q        quit: write the saved episodes   h        this help"""


# ------------------------------------------------------------------------------------------------ commands
def check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise ValueError(f"frame={frame!r} is not accepted; use one of {list(FRAMES)}")
    return frame


def check_speed(speed: float) -> float:
    if not 0 < speed <= 1:
        raise ValueError(f"speed={speed!r} is not accepted: a fraction of the per-step limits in (0, 1]")
    return float(speed)


def faster(speed: float) -> float:
    return min(1.0, speed * SPEED_STEP)


def slower(speed: float) -> float:
    # Never to zero (the tip would not move) nor below the floor, unless it started there.
    return max(speed / SPEED_STEP, min(speed, MIN_SPEED))


def motion_command(keys: Iterable[str]) -> np.ndarray:
    """(6,) the held motion keys as -1, 0 or 1 per axis (translation x y z, rotation about x y z); opposite keys
    cancel."""
    command = np.zeros(6)
    for key in keys:
        if key in MOTION_KEYS:
            axis, sign = MOTION_KEYS[key]
            command[axis] += sign
    return command


def ee_action(command: np.ndarray, frame: str, speed: float, rotation: np.ndarray) -> np.ndarray:
    """(6,) the normalised ``pd_ee_delta_pose`` action (world translation, then world rotation vector about the tip)
    of a command in ``frame`` at ``speed``; ``rotation`` (3, 3) is the tool's, its columns the tool axes in world.

    A translation whose world components would exceed 1 (a tool-frame diagonal) is scaled down whole, keeping its
    direction, which the controller's per-axis clip would bend; the controller clips the rotation vector to norm 1
    itself, keeping its axis."""
    command = np.asarray(command, dtype=np.float64) * speed
    move, turn = command[:3], command[3:]
    if check_frame(frame) == "tool":
        move, turn = rotation @ move, rotation @ turn
    largest = np.abs(move).max()
    if largest > 1:
        move = move / largest
    return np.concatenate([move, turn])


def tool_rotation(env) -> np.ndarray:
    """(3, 3) the blade tip's world rotation (first env): columns are the tool's x, y, z axes."""
    q = env.unwrapped.agent.tcp_pose.q[:1].to(torch.float64).cpu()
    return quat_to_matrices(q)[0, 0].numpy()


# ------------------------------------------------------------------------------------------------ readout
def readout_line(env, info: dict, steps: int, max_steps: int | None, frame: str, speed: float) -> str:
    """The terminal's one-line readout (mm only here): edge-to-eye distance, wound sector (and the target),
    tunnel length, flags raised, success or failure, the step count and the controls."""
    first = lambda key: info[key].reshape(-1)[0].item()  # noqa: E731
    edge_mm = 1e3 * float(env.unwrapped.edge_to_eye_distance().reshape(-1)[0])
    sector, target = int(first("sector")), int(first("target_sector"))
    flags = [f for f in TECHNIQUE_FLAGS if bool(first(f"technique_{f}"))]
    if bool(first("success")):
        state = "SUCCESS"
    elif bool(first("fail")):
        state = "FAIL"
    elif max_steps is not None and steps >= max_steps:
        state = "time up"
    else:
        state = "cutting" if edge_mm < 0 else "running"
    return (
        f"edge-eye {edge_mm:+6.2f} mm | sector {SECTOR_NAMES[sector] if sector >= 0 else 'none'}"
        f" (target {SECTOR_NAMES[target]}) | tunnel {first('tunnel_length_mm'):4.2f} mm"
        f" | flags {','.join(flags) or '-'} | {state} | step {steps}/{max_steps or '-'} | {frame} x{speed:.3g}"
    )


class Readout(Protocol):
    def status(self, line: str) -> None: ...
    def say(self, message: str) -> None: ...


class Terminal:
    """The status line, overwritten in place each step; messages scroll above it."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout

    def status(self, line: str) -> None:
        self.stream.write(f"\r\x1b[K{line}")
        self.stream.flush()

    def say(self, message: str) -> None:
        self.stream.write(f"\r\x1b[K{message}\n")
        self.stream.flush()


# ------------------------------------------------------------------------------------------------ input
class KeySource(Protocol):
    def poll(self) -> set[str] | None:
        """The keys of this frame: motion keys while held, command keys on the frame they are pressed; None once
        the source is closed (the window closed, the script played)."""


class ScriptedKeys:
    """Plays a list of frames, each the keys of one frame; then closes."""

    def __init__(self, frames: Iterable[Iterable[str]]):
        self.frames = [set(f) for f in frames]
        unknown = sorted({k for f in self.frames for k in f} - MOTION_KEYS.keys() - COMMAND_KEYS.keys())
        if unknown:
            raise ValueError(f"keys {unknown} are not accepted; use {sorted(MOTION_KEYS) + sorted(COMMAND_KEYS)}")
        self._next = 0

    def poll(self) -> set[str] | None:
        if self._next >= len(self.frames):
            return None
        self._next += 1
        return set(self.frames[self._next - 1])


class ViewerKeys:
    """The keys of SAPIEN's viewer window (``env.unwrapped.viewer``, made by ``env.render()``).

    A command key counts on the frame it goes down: the window's own key_press repeats while a key is held, which
    would toggle the frame or step the speed on and on."""

    def __init__(self, env):
        self.env = env
        self._down_before: set[str] = set()

    def poll(self) -> set[str] | None:
        viewer = self.env.unwrapped.viewer
        if viewer is None or viewer.closed:
            return None
        window = viewer.window
        down = {k for k in (*MOTION_KEYS, *COMMAND_KEYS) if window.key_down(k)}
        pressed = {k for k in COMMAND_KEYS if k not in self._down_before and (k in down or window.key_press(k))}
        self._down_before = down
        return (down & MOTION_KEYS.keys()) | pressed


class SpaceMouse:
    """A 3Dconnexion space mouse through the optional ``pyspacemouse`` package: its six axes (x, y, z, roll, pitch,
    yaw, each in [-1, 1]) as the 6-d command, in the selected frame, signs as the device reports them."""

    def __init__(self, device):
        self.device = device

    @classmethod
    def find(cls, readout: Readout) -> SpaceMouse | None:
        """The first space mouse found, or None (saying why once)."""
        try:
            import pyspacemouse
        except ImportError:  # (or its HID library missing)
            readout.say("no space mouse: the pyspacemouse package is not installed; keyboard only")
            return None
        try:
            device = pyspacemouse.open()
        except Exception as e:  # hidapi's errors are its own; any means no device to read
            readout.say(f"no space mouse: pyspacemouse could not open one ({e}); keyboard only")
            return None
        if not device:
            readout.say("no space mouse found; keyboard only")
            return None
        readout.say("space mouse found: it moves the tip as the keys do")
        return cls(device if hasattr(device, "read") else pyspacemouse)

    def read(self) -> np.ndarray:
        s = self.device.read()
        axes = np.array([s.x, s.y, s.z, s.roll, s.pitch, s.yaw], dtype=np.float64)
        return np.where(np.abs(axes) < SPACEMOUSE_DEADZONE, 0.0, np.clip(axes, -1, 1))


# ------------------------------------------------------------------------------------------------ viewer
class SensorViews(Plugin):
    """A viewer window showing the task's sensor cameras side by side (top, side, corner), along the bottom edge
    between SAPIEN's panels. Their pictures are the observation's (obs_mode "rgb" takes them every step), so
    showing them costs no render; between steps nothing they see moves."""

    def __init__(self, env):
        self.env = env
        self.ui_window = None
        self.pictures: dict[str, R.UIPicture] = {}

    def get_ui_windows(self):
        if self.ui_window is None:
            _, height = self.viewer.window.size
            size = (len(SENSORS) * (SENSOR_VIEW_PX + 8) + 16, SENSOR_VIEW_PX + 60)
            self.ui_window = R.UIWindow().Label("Sensor cameras").Pos(310, height - size[1] - 10).Size(*size)
            self.pictures = {uid: R.UIPicture().Size(SENSOR_VIEW_PX, SENSOR_VIEW_PX) for uid in SENSORS}
            self.ui_window.append(
                R.UIDisplayText().Text(", ".join(SENSORS) + " (left to right)"),
                R.UISameLine().append(*self.pictures.values()),
            )
        sensors = self.env.unwrapped.scene.sensors  # looked up every frame: a reconfiguration makes new cameras
        for uid, picture in self.pictures.items():
            picture.Picture(sensors[uid].camera._render_cameras[0]._internal_renderer, "Color")
        return [self.ui_window]

    def close(self):
        self.ui_window, self.pictures = None, {}


def prepare_viewer(env, viewer) -> None:
    """The viewer seeing what the human render camera sees (SAPIEN sets its near plane at 0.1 m, behind an eye
    seen from 84 mm), and, when the observation holds the sensors' images, showing them."""
    camera = env.unwrapped.scene.human_render_cameras["render_camera"].camera._render_cameras[0]
    viewer.window.set_camera_parameters(camera.near, camera.far, camera.fovy)
    shown = any(isinstance(p, SensorViews) for p in viewer.plugins)
    if env.unwrapped.obs_mode_struct.visual.rgb and not shown:
        plugin = SensorViews(env)
        plugin.init(viewer)
        viewer.plugins.append(plugin)


# ------------------------------------------------------------------------------------------------ the loop
class Teleoperator:
    """Runs a recording env (``recording_env``) from a key source: one frame per :meth:`tick`, stepping while a
    motion key is held; every reset takes the next seed from ``first_seed``. ``realtime`` paces steps to the
    control rate (20 Hz: full speed is 4 mm/s); off, they run as fast as frames come."""

    def __init__(
        self,
        env,
        keys: KeySource,
        *,
        frame: str = "tool",
        speed: float = 0.5,
        first_seed: int = 0,
        readout: Readout | None = None,
        spacemouse: SpaceMouse | None = None,
        realtime: bool = False,
    ):
        self.env, self.keys, self.spacemouse, self.realtime = env, keys, spacemouse, realtime
        self.frame, self.speed = check_frame(frame), check_speed(speed)
        self.readout = readout or Terminal()
        self.seed = int(first_seed)
        self.max_steps = gym_utils.find_max_episode_steps_value(env)
        self.saved: list[dict] = []  # the saved episodes' entries for the set's .json
        self.steps, self.info, self.ended, self._told_ended, self.episode_seed = 0, None, False, False, None
        self._next_step_time = 0.0
        self._viewer_prepared = False

    def run(self) -> list[dict]:
        """Until quit (or the key source closes); the episode under way then is dropped. Returns :attr:`saved`."""
        self.readout.say(KEY_HELP)
        self.reset()
        while self.tick():
            pass
        self.env.flush_trajectory(save=False)
        self.readout.say("")
        return self.saved

    def reset(self) -> None:
        _, self.info = self.env.reset(seed=self.seed)
        self.episode_seed, self.seed = self.seed, self.seed + 1
        self.steps, self.ended, self._told_ended = 0, False, False
        self._viewer_prepared = False  # a reset may reconfigure the scene, and SAPIEN then resets the near plane
        self.show()

    def tick(self) -> bool:
        """One frame: render (with a viewer), read the keys, act. False when the session ends."""
        if self.env.unwrapped.render_mode == "human":
            viewer = self.env.render()
            if viewer.closed:
                return False
            if not self._viewer_prepared:
                prepare_viewer(self.env, viewer)
                self._viewer_prepared = True
        keys = self.keys.poll()
        if keys is None:
            return False
        commands = {COMMAND_KEYS[k] for k in keys if k in COMMAND_KEYS}
        for command in SETTINGS:
            if command in commands:
                self.setting(command)
        motion = motion_command(keys)
        if self.spacemouse is not None:
            motion = np.clip(motion + self.spacemouse.read(), -1, 1)
        if motion.any() and not self.ended:
            self.step(motion)
        elif motion.any() and not self._told_ended:  # once, not every frame the keys stay down
            self.readout.say("the episode has ended: enter saves it, delete discards it")
            self._told_ended = True
        for command in ENDINGS:
            if command in commands:
                return self.end(command)
        return True

    def setting(self, command: str) -> None:
        if command == "help":
            self.readout.say(KEY_HELP)
        elif command == "frame":
            self.frame = FRAMES[1 - FRAMES.index(self.frame)]
        elif command == "faster":
            self.speed = faster(self.speed)
        elif command == "slower":
            self.speed = slower(self.speed)
        self.show()

    def step(self, motion: np.ndarray) -> None:
        action = ee_action(motion, self.frame, self.speed, tool_rotation(self.env))
        targets = self.env.unwrapped.agent.joint_targets(torch.as_tensor(action[None], dtype=torch.float32), EE_MODE)
        if self.realtime:
            wait = self._next_step_time - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._next_step_time = time.monotonic() + self.env.unwrapped.control_timestep
        _, _, terminated, truncated, self.info = self.env.step(targets)
        self.steps += 1
        self.ended = bool(terminated.any() | truncated.any())
        self.show()

    def end(self, command: str) -> bool:
        """Save, discard (both then reset) or quit; False on quit."""
        if command == "quit":
            return False
        if command == "save":
            if self.steps == 0:
                self.readout.say("nothing to save: the episode has no step yet")
                return True
            self.env.flush_trajectory(save=True)
            summary = episode_summary(self.info, self.steps)
            self.saved.append(dict(surgeon=SURGEON, defect=None, incision=summary))
            outcome = "success" if summary["success"] else "fail" if summary["fail"] else "not finished"
            self.readout.say(f"saved episode {len(self.saved)}: seed {self.episode_seed}, {self._steps()}, {outcome}")
        else:
            self.env.flush_trajectory(save=False)
            self.readout.say(f"discarded the episode of seed {self.episode_seed} ({self._steps()})")
        self.reset()
        return True

    def _steps(self) -> str:
        return f"{self.steps} step{'' if self.steps == 1 else 's'}"

    def show(self) -> None:
        self.readout.status(readout_line(self.env, self.info, self.steps, self.max_steps, self.frame, self.speed))


# ------------------------------------------------------------------------------------------------ the session
def strip_observations(recorded: Path, meta: dict) -> None:
    """The set as the scripted ones are: no observations (an empty ``obs`` group per episode) and env kwargs that
    remake the task, not this session's viewer and cameras (replay makes observations in any obs mode)."""
    with h5py.File(recorded, "r+") as f:
        for group in f.values():
            if "obs" in group:
                del group["obs"]
            group.create_group("obs")
    kwargs = meta["env_info"]["env_kwargs"]
    kwargs["obs_mode"] = "none"
    kwargs.pop("render_mode", None)


def record_session(
    stage: str,
    out_dir: str | Path,
    *,
    name: str | None = None,
    keys: KeySource | None = None,
    frame: str = "tool",
    speed: float = 0.5,
    first_seed: int = 0,
    readout: Readout | None = None,
    spacemouse: SpaceMouse | None = None,
    realtime: bool = False,
    overwrite: bool = False,
    **env_kwargs,
) -> Path | None:
    """Record a teleoperation session to ``out_dir/name.h5`` (+ ``.json``; default name ``teleop-STAGE``) and return
    its path, or None when no episode was saved (then nothing is written). ``keys`` default to the viewer's
    (``env_kwargs`` then need ``render_mode="human"``); ``env_kwargs`` go to ``recording_env``."""
    check_frame(frame), check_speed(speed)
    name = check_name(name or set_name(SURGEON, stage))
    h5_path, json_path = set_paths(Path(out_dir) / name)
    if not overwrite and (h5_path.exists() or json_path.exists()):
        raise FileExistsError(f"{h5_path} exists: pass another name (--name) or overwrite=True (--overwrite)")
    readout = readout or Terminal()
    desc = (
        "a person at the keyboard or a space mouse, commanding the blade tip in pd_ee_delta_pose (tool or world "
        "frame), driven as pd_joint_pos targets; episodes kept by hand"
    )
    with tempfile.TemporaryDirectory() as tmp:  # RecordEpisode writes as it goes: to a scratch folder
        env = recording_env(stage, tmp, name, SOURCE_TYPE, desc, **env_kwargs)
        try:
            operator = Teleoperator(
                env,
                ViewerKeys(env) if keys is None else keys,
                frame=frame,
                speed=speed,
                first_seed=first_seed,
                readout=readout,
                spacemouse=spacemouse,
                realtime=realtime,
            )
            episodes = operator.run()
        finally:
            env.close()
        if not episodes:
            readout.say("no episode saved: nothing written")
            return None
        recorded = Path(tmp) / f"{name}.h5"
        meta = json.loads(set_paths(recorded)[1].read_text())  # as RecordEpisode wrote it
        strip_observations(recorded, meta)
        surgeon = dict(name=SURGEON, description="teleoperation: a person drives the blade tip")
        # Not vetted as clean technique: kept apart from the scripted clean sets in the tables.
        write_set(recorded, meta, episodes, h5_path, surgeon=surgeon, clean=False)
    readout.say(f"wrote {len(episodes)} episode(s) to {h5_path}")
    return h5_path


@dataclass
class Args:
    stage: Literal["low_poly", "high_poly"]
    """the task's stage"""
    out: Path
    """folder the set (NAME.h5 + NAME.json) is written to"""
    name: str | None = None
    """the set's name (no dots); default teleop-STAGE"""
    frame: Literal["tool", "world"] = "tool"
    """the frame the keys move the tip in at the start (t toggles)"""
    speed: float = 0.5
    """the starting speed, a fraction of the per-step limits 0.2 mm / 2 deg, in (0, 1] (up/down arrows change it)"""
    first_seed: int = 0
    """the first episode's reset seed; each reset takes the next"""
    target_sector: str | None = None
    """the sector to cut in (name or index 0-5); default drawn per episode"""
    spacemouse: bool = True
    """look for a space mouse (needs the optional pyspacemouse package)"""
    overwrite: bool = False
    """replace an existing set of the same name"""


def main(args: Args) -> None:
    readout = Terminal()
    env_kwargs = dict(obs_mode="rgb", render_mode="human")
    if args.target_sector is not None:
        env_kwargs["target_sector"] = args.target_sector
    try:
        record_session(
            args.stage,
            args.out,
            name=args.name,
            frame=args.frame,
            speed=args.speed,
            first_seed=args.first_seed,
            readout=readout,
            spacemouse=SpaceMouse.find(readout) if args.spacemouse else None,
            realtime=True,
            overwrite=args.overwrite,
            **env_kwargs,
        )
    except KeyboardInterrupt:
        readout.say("interrupted: nothing written (q quits and writes the saved episodes)")
        raise SystemExit(130) from None


if __name__ == "__main__":
    main(tyro.cli(Args))
