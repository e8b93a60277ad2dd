"""Render the reference surgeon's complete clear corneal incision, for each stage, to a video and PNGs.

    python -m mani_skill_cataract.examples.render_episode [--out runs/demo] [--stages low_poly high_poly]

For each stage it writes ``<out>/<stage>/episode.mp4`` (the 512x512 human view beside the three 128x128 sensor
cameras) and PNGs of every camera at the first and the last step (the wound visible), then prints how the
incision went. The surgeon (:mod:`mani_skill_cataract.surgeons.reference`) approaches, tilts the blade to the
angle of a 2 mm tunnel, cuts through the stroma into the anterior chamber and, in the high-poly stage, withdraws
along the same line; the low-poly stage ends when the wound opens.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import tyro
from PIL import Image

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.anatomy.meshes import STAGES
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, check_sector
from mani_skill_cataract.surgeons.reference import CONTROL_MODE, ReferenceSurgeon

SENSORS = ("top", "side", "corner")


@dataclass
class Args:
    out: Path = Path("runs/demo")
    """folder for the videos and PNGs"""
    stages: list[Literal["low_poly", "high_poly"]] = field(default_factory=lambda: list(STAGES))
    """stages to render"""
    sector: str = "right_2"
    """the corneal sector to cut in (name or index 0-5): right_2 is the temporal one"""
    seed: int = 0
    video: bool = True
    """write episode.mp4 (PNGs are always written)"""


def tile(obs, human: np.ndarray) -> np.ndarray:
    """The human view with the three sensor views stacked beside it, all at the human view's height."""
    h = human.shape[0]
    side = h // 3
    sensors = [
        np.asarray(Image.fromarray(obs["sensor_data"][cam]["rgb"][0].cpu().numpy()).resize((side, side), Image.NEAREST))
        for cam in SENSORS
    ]
    column = np.concatenate(sensors, axis=0)
    column = np.pad(column, ((0, h - column.shape[0]), (0, 0), (0, 0)))
    return np.concatenate([human, column], axis=1)


def render_stage(args: Args, stage: str) -> list[Path]:
    out = args.out / stage
    out.mkdir(parents=True, exist_ok=True)
    sector = check_sector(int(args.sector) if args.sector.isdigit() else args.sector)
    env = gym.make(
        "CataractIncision-v1",
        obs_mode="rgb",
        stage=stage,
        control_mode=CONTROL_MODE,
        render_mode="rgb_array",
        target_sector=sector,
    )
    obs, info = env.reset(seed=args.seed)
    surgeon = ReferenceSurgeon(env)
    surgeon.reset(args.seed, info)
    written, frames = [], []

    def snapshot(tag: str):
        human = env.render()[0].cpu().numpy()
        for cam in SENSORS:
            path = out / f"{cam}_{tag}.png"
            imageio.imwrite(path, obs["sensor_data"][cam]["rgb"][0].cpu().numpy())
            written.append(path)
        path = out / f"human_{tag}.png"
        imageio.imwrite(path, human)
        written.append(path)
        return human

    frames.append(tile(obs, snapshot("start")))
    for _ in range(env.unwrapped.spec.max_episode_steps or 200):
        obs, _, terminated, truncated, info = env.step(surgeon.act())
        if bool(terminated | truncated):
            break
        if args.video:
            frames.append(tile(obs, env.render()[0].cpu().numpy()))
    frames.append(tile(obs, snapshot("end")))
    if args.video:
        path = out / "episode.mp4"
        imageio.mimwrite(path, frames, fps=20, macro_block_size=8)
        written.append(path)
    done = "success" if bool(info["success"]) else ("failure" if bool(info["fail"]) else "not complete")
    sector_now = int(info["sector"][0])
    print(
        f"[{stage}] {done} after {int(info['elapsed_steps'][0])} steps: wound in "
        f"{SECTOR_NAMES[sector_now] if sector_now >= 0 else 'no sector'}, tunnel {float(info['tunnel_length_mm'][0]):.2f} mm, "
        f"external opening {float(info['external_width_mm'][0]):.2f} mm wide"
    )
    env.close()
    return written


def main(args: Args) -> None:
    for stage in args.stages:
        for path in render_stage(args, stage):
            print(f"  wrote {path}")


if __name__ == "__main__":
    main(tyro.cli(Args))
