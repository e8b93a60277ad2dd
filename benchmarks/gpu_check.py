"""GPU check of CataractIncision-v1 (issue 2): run on a machine with a CUDA GPU.

    python benchmarks/gpu_check.py [--num-envs 16] [--bench-envs 256] [--steps 50] [--out runs/gpu_check]

1. ``num_envs=16``, ``sim_backend="physx_cuda"``, rgb obs: checks shapes, dtypes and device of every camera's
   images, that each image shows the eye (segmentation ids of eye parts cover a share of the top view), and a
   partial reset (``env_idx=[1, 3, 4, 13]``) changes only those environments' tool poses; writes the top
   images of the first 4 environments to ``<out>/top_env<i>.png``.
2. Throughput at ``--bench-envs`` environments with rgb obs (steps/s summed over environments), for both stages.

Exits non-zero if a check fails.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import torch

import mani_skill_cataract  # noqa: F401  (registers the task)


def check_batch(num_envs: int, out: Path) -> None:
    env = gym.make("CataractIncision-v1", num_envs=num_envs, sim_backend="physx_cuda", obs_mode="rgb+depth+segmentation")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    eye_ids = [v for k, v in u.segmentation_ids.items() if not k.startswith("keratome/") and k != "drape"]
    for cam in ("top", "side", "corner"):
        data = obs["sensor_data"][cam]
        assert data["rgb"].shape == (num_envs, 128, 128, 3) and data["rgb"].dtype == torch.uint8, (cam, data["rgb"].shape)
        assert data["rgb"].device.type == "cuda", data["rgb"].device
        seg = data["segmentation"][..., 0]
        share = torch.isin(seg, torch.tensor(eye_ids, device=seg.device)).float().mean(dim=(1, 2))
        print(f"{cam}: eye covers {share.min().item():.2f}-{share.max().item():.2f} of the image over {num_envs} envs")
        assert share.min() > 0.1, (cam, share)
    out.mkdir(parents=True, exist_ok=True)
    for i in range(min(4, num_envs)):
        imageio.imwrite(out / f"top_env{i}.png", obs["sensor_data"]["top"]["rgb"][i].cpu().numpy())
    before = u.agent.tcp_pose.raw_pose.clone()
    idx = torch.tensor([1, 3, 4, 13], device=u.device) % num_envs
    env.reset(options=dict(env_idx=idx))
    after = u.agent.tcp_pose.raw_pose
    changed = (after - before).abs().amax(dim=1) > 1e-6
    expected = torch.zeros(num_envs, dtype=torch.bool, device=u.device)
    expected[idx] = True
    assert torch.equal(changed, expected), (changed, expected)
    print(f"partial reset of {idx.tolist()}: only those changed")
    env.close()


def throughput(num_envs: int, steps: int, stage: str) -> float:
    env = gym.make("CataractIncision-v1", num_envs=num_envs, sim_backend="physx_cuda", obs_mode="rgb", stage=stage)
    env.reset(seed=0)
    action = torch.zeros((num_envs,) + env.single_action_space.shape, device=env.unwrapped.device)
    for _ in range(5):
        env.step(action)
    torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        env.step(torch.rand_like(action) * 2 - 1)
    torch.cuda.synchronize()
    sps = num_envs * steps / (time.perf_counter() - start)
    env.close()
    return sps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--bench-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--out", type=Path, default=Path("runs/gpu_check"))
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check needs a CUDA device")
    print(f"device: {torch.cuda.get_device_name()}")
    check_batch(args.num_envs, args.out)
    for stage in ("low_poly", "high_poly"):
        print(f"{stage}: {throughput(args.bench_envs, args.steps, stage):.0f} env-steps/s at {args.bench_envs} envs, rgb 3x128x128")


if __name__ == "__main__":
    main()
