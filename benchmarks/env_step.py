"""env.step throughput of CataractIncision-v1, as a ratio to a bare scene measured in the same run.

    python benchmarks/env_step.py [--steps 15] [--rounds 20] [--obs-modes state rgb] [--sensor-size 128]

The bare scene ("BareKeratomeScene-v0", defined here) is the task's scene (CataractScene-v1: no tissue model) with
the same keratome, cameras, lighting and drape (the dark field around the eye) but no eye: what SAPIEN does on this
machine for these cameras. A second baseline, "EmptyKeratomeScene-v0", drops the drape as well, so the frames are empty apart
from the tool; it shows what filling the frame costs a software rasteriser whatever is drawn.

The complete task ("task ...": the env's defaults, tissue model at 0.05 mm, dense reward, technique rules in
high poly) runs twice: with random actions like the scenes, and driven by the reference surgeon, whose episodes
cut a whole incision (approach, tunnel, chamber entry, withdrawal) and start again when they end.

Shared machines are noisy, so the environments are stepped in turns, round after round, and each figure is
the median over rounds of the per-round ratio (all environments of a round ran within seconds of each other).
Goals: the scenes with rgb, low poly >= 0.8 and high poly >= 0.5 of the bare scene; the complete task >= 0.7 of
the bare scene with state obs and >= 0.8 with rgb.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
from mani_skill.utils.registration import register_env

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.anatomy import Eye
from mani_skill_cataract.envs.cataract_scene import CataractSceneEnv
from mani_skill_cataract.envs.eye_scene import EyeSceneBuilder
from mani_skill_cataract.surgeons import ReferenceSurgeon


@register_env("BareKeratomeScene-v0", max_episode_steps=200)
class BareKeratomeScene(CataractSceneEnv):
    """The task's scene without the eye (the eye's geometry still feeds the proximity observation)."""

    def _load_scene(self, options: dict):
        self.eye = Eye([self.default_eye_params] * self.num_envs, device=self.device)
        self.eye_scene = EyeSceneBuilder(self, self.eye.params, self.stage)
        self.eye_scene.scene_objects = self._objects()

    def _objects(self) -> dict:
        return dict(drape=self.eye_scene.build_drape())


@register_env("EmptyKeratomeScene-v0", max_episode_steps=200)
class EmptyKeratomeScene(BareKeratomeScene):
    """Only the keratome in front of the cameras."""

    def _objects(self) -> dict:
        return {}


class Driver:
    """Steps an env with random actions or the reference surgeon, starting a new episode when one ends."""

    def __init__(self, env, surgeon: bool, rng: np.random.Generator):
        self.env, self.rng = env, rng
        self.surgeon = ReferenceSurgeon(env) if surgeon else None
        env.reset(seed=0)

    def steps_per_s(self, steps: int) -> float:
        env = self.env
        elapsed = 0.0
        for _ in range(steps):
            if self.surgeon is None:
                action = self.rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            else:
                action = self.surgeon.act()  # the policy's time is not the env's: it stays off the clock
            start = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            elapsed += time.perf_counter() - start
            if bool(terminated.any() | truncated.any()):
                env.reset()
        return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=15, help="env steps per environment per round")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--obs-modes", nargs="+", default=["state", "rgb"])
    parser.add_argument("--control-mode", default="pd_ee_delta_pose")
    parser.add_argument(
        "--sensor-size",
        type=int,
        default=None,
        help="width and height of the three cameras (default: the env's 128); a small size leaves "
        "what rendering costs whatever the pixels (geometry, draws)",
    )
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    # The scenes alone have no tissue model (benchmarks/tissue_step.py measures what it adds); the complete
    # task is the env's defaults: tissue at 0.05 mm, dense reward, technique rules (high poly).
    task = dict(id="CataractIncision-v1", reward_mode="dense")
    variants = {
        "empty (tool only)": dict(id="EmptyKeratomeScene-v0"),
        "bare (no eye)": dict(id="BareKeratomeScene-v0"),
        "low_poly": dict(id="CataractScene-v1", stage="low_poly"),
        "high_poly": dict(id="CataractScene-v1", stage="high_poly"),
        "task low_poly, random": dict(task, stage="low_poly"),
        "task high_poly, random": dict(task, stage="high_poly"),
        "task low_poly, surgeon": dict(task, stage="low_poly", surgeon=True),
        "task high_poly, surgeon": dict(task, stage="high_poly", surgeon=True),
    }
    size = f", cameras {args.sensor_size}x{args.sensor_size}" if args.sensor_size else ""
    print(
        f"CataractIncision-v1 env.step, 1 env, CPU sim, control {args.control_mode}, {args.steps} steps x {args.rounds} rounds{size}"
    )
    for obs_mode in args.obs_modes:
        drivers = {}
        for name, spec in variants.items():
            spec = dict(spec)
            surgeon = spec.pop("surgeon", False)
            if args.sensor_size:
                spec["sensor_configs"] = dict(width=args.sensor_size, height=args.sensor_size)
            env = gym.make(spec.pop("id"), obs_mode=obs_mode, control_mode=args.control_mode, **spec)
            drivers[name] = Driver(env, surgeon, rng)
            drivers[name].steps_per_s(5)  # warm-up: first renders compile shaders
        sps = {name: [] for name in drivers}
        for _ in range(args.rounds):
            for name, driver in drivers.items():
                sps[name].append(driver.steps_per_s(args.steps))
        bare = np.array(sps["bare (no eye)"])
        print(f"\nobs_mode={obs_mode}")
        print(f"  {'scene':24s} {'steps/s (median)':>17s} {'ratio to bare':>14s}")
        for name, values in sps.items():
            ratio = statistics.median((np.array(values) / bare).tolist())
            print(f"  {name:24s} {statistics.median(values):17.1f} {ratio:14.2f}")
        for driver in drivers.values():
            driver.env.close()


if __name__ == "__main__":
    main()
