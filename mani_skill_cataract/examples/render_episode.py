"""Render an episode of the keratome approaching the temporal limbus, for each stage, to a video and PNGs.

    python -m mani_skill_cataract.examples.render_episode [--out runs/demo] [--stages low_poly high_poly]

For each stage it writes ``<out>/<stage>/episode.mp4`` (the 512x512 human view beside the three 128x128
sensor cameras) and PNGs of every camera at the first and last step, then prints where they are. A scripted
controller (``pd_ee_delta_pose``) drives the blade tip to just above the clear cornea at the temporal limbus,
blade pointing at the optical axis and tilted 25 degrees to the iris plane, the pose an incision starts from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import torch
import tyro
from PIL import Image
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle, quaternion_to_matrix

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.agents.keratome.controllers import euler_zyx_to_matrix
from mani_skill_cataract.anatomy.meshes import STAGES

SENSORS = ("top", "side", "corner")


@dataclass
class Args:
    out: Path = Path("runs/demo")
    """folder for the videos and PNGs"""
    stages: list[Literal["low_poly", "high_poly"]] = field(default_factory=lambda: list(STAGES))
    """stages to render"""
    steps: int = 120
    """control steps (20 Hz)"""
    seed: int = 0
    video: bool = True
    """write episode.mp4 (PNGs are always written)"""
    entry_inside_limbus_mm: float = 0.5
    """how far inside the limbus the tip is aimed, on the temporal (+x) side"""
    blade_tilt_deg: float = 25.0
    """blade plane angle to the iris plane (a ~2 mm tunnel needs 20-30 degrees)"""


def approach_action(env, target_p: torch.Tensor, target_r: torch.Tensor) -> torch.Tensor:
    """Normalised pd_ee_delta_pose action moving the tip to ``target_p`` and the tool to ``target_r``."""
    agent = env.unwrapped.agent
    pose = agent.tcp_pose
    dp = (target_p - pose.p) / agent.MAX_STEP_TRANSLATION_M
    rot_err = matrix_to_axis_angle(target_r @ quaternion_to_matrix(pose.q).transpose(1, 2))
    dr = rot_err / agent.MAX_STEP_ROTATION_RAD
    norm = torch.linalg.norm(dr, dim=1, keepdim=True).clamp(min=1.0)
    return torch.cat([dp.clamp(-1, 1), dr / norm], dim=1)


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
    env = gym.make("CataractIncision-v1", obs_mode="rgb", stage=stage, control_mode="pd_ee_delta_pose", render_mode="rgb_array")
    obs, _ = env.reset(seed=args.seed)
    eye = env.unwrapped.eye
    g = eye.geometry
    x = g.r_l - args.entry_inside_limbus_mm * 1e-3
    z = g.z_ca + torch.sqrt(g.R_a**2 - x**2) + 0.3e-3  # 0.3 mm above the corneal surface
    target_p = torch.stack([x, torch.zeros_like(x), z], dim=1)
    # Blade pointing at the axis (-x), tip down by the tilt: yaw pi, pitch = tilt.
    one = torch.ones_like(x)
    target_r = euler_zyx_to_matrix(math.pi * one, math.radians(args.blade_tilt_deg) * one, 0 * one)
    written = []
    frames = []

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
    for step in range(args.steps):
        obs, *_ = env.step(approach_action(env, target_p, target_r))
        if args.video and step < args.steps - 1:
            frames.append(tile(obs, env.render()[0].cpu().numpy()))
    frames.append(tile(obs, snapshot("end")))
    if args.video:
        path = out / "episode.mp4"
        imageio.mimwrite(path, frames, fps=20, macro_block_size=8)
        written.append(path)
    tip = env.unwrapped.agent.tcp_pose.p[0].cpu().numpy() * 1e3
    dist = float(obs["extra"]["edge_to_eye_distance_m"][0, 0]) * 1e3 if "extra" in obs else float("nan")
    print(f"[{stage}] tip at ({tip[0]:.2f}, {tip[1]:.2f}, {tip[2]:.2f}) mm, sharp edge {dist:.2f} mm from the eye")
    env.close()
    return written


def main(args: Args) -> None:
    for stage in args.stages:
        for path in render_stage(args, stage):
            print(f"  wrote {path}")


if __name__ == "__main__":
    main(tyro.cli(Args))
