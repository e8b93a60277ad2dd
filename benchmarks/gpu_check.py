"""GPU check of CataractIncision-v1 (issues 2-4): run on a machine with a CUDA GPU.

    python benchmarks/gpu_check.py [--num-envs 16] [--bench-envs 256 1024] [--steps 50] [--out runs/gpu_check]

1. ``num_envs=16``, ``sim_backend="physx_cuda"``, rgb obs: checks shapes, dtypes and device of every camera's
   images, that each image shows the eye (segmentation ids of eye parts cover a share of the top view), and a
   partial reset (``env_idx=[1, 3, 4, 13]``) changes only those environments' tool poses; writes the top
   images of the first 4 environments to ``<out>/top_env<i>.png``.
2. The same cut on CPU and CUDA: the reference surgeon's actions, recorded on the CPU sim, replayed on
   ``physx_cuda``; prints how many voxels the two removed and how many differ (a check: none may differ).
3. ``num_envs=16`` with wounds: the reference surgeon cuts in every env; a partial reset of ``[1, 3, 4, 13]`` clears
   exactly those envs' cut state and wound measures and keeps the others'.
4. Throughput of the complete task (default voxel size, dense reward) at each ``--bench-envs`` count, state and
   rgb obs (env-steps/s summed over environments, random actions), and GPU memory: torch's peak allocation (the
   task's tensors) and the device's memory in use at the end of the run (PhysX and the renderer included).

Every check runs even when an earlier one fails; exits non-zero if any failed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import torch

import mani_skill_cataract  # noqa: F401  (registers the task)
from mani_skill_cataract.surgeons import ReferenceSurgeon, SurgeonParams


def check_batch(num_envs: int, out: Path) -> None:
    env = gym.make(
        "CataractIncision-v1", num_envs=num_envs, sim_backend="physx_cuda", obs_mode="rgb+depth+segmentation"
    )
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    eye_ids = [v for k, v in u.segmentation_ids.items() if not k.startswith("keratome/") and k != "drape"]
    for cam in ("top", "side", "corner"):
        data = obs["sensor_data"][cam]
        assert data["rgb"].shape == (num_envs, 128, 128, 3) and data["rgb"].dtype == torch.uint8, (
            cam,
            data["rgb"].shape,
        )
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


def surgeon_actions(steps: int) -> torch.Tensor:
    """The reference surgeon's actions of one CPU-sim episode (seed 0, sector right_2)."""
    env = gym.make("CataractIncision-v1", obs_mode="state", render_backend="none", control_mode="pd_ee_delta_pose")
    env.reset(seed=0)
    surgeon = ReferenceSurgeon(env, SurgeonParams.for_sector("right_2"))
    actions = []
    for _ in range(steps):
        actions.append(surgeon.act())
        _, _, terminated, truncated, _ = env.step(actions[-1])
        if bool(terminated.any() | truncated.any()):
            break
    removed = env.unwrapped.tissue.removed.clone()
    env.close()
    return torch.cat(actions), removed


def check_cpu_cuda_cut(steps: int) -> None:
    actions, cpu_removed = surgeon_actions(steps)
    env = gym.make(
        "CataractIncision-v1", num_envs=1, sim_backend="physx_cuda", obs_mode="state", control_mode="pd_ee_delta_pose"
    )
    env.reset(seed=0)
    for a in actions:
        env.step(a[None].cuda())
    gpu_removed = env.unwrapped.tissue.removed.cpu()
    count = lambda w: int(sum(bin(int(x) & 0xFFFFFFFF).count("1") for x in w[w != 0].tolist()))  # noqa: E731
    differ = count(cpu_removed ^ gpu_removed)
    print(f"same cut on CPU and CUDA: {count(cpu_removed)} vs {count(gpu_removed)} voxels removed, {differ} differ")
    env.close()
    assert differ == 0 and count(cpu_removed) > 0, f"CPU and CUDA cut differently: {differ} voxels differ"


def check_partial_reset_of_wounds(num_envs: int, steps: int) -> None:
    env = gym.make(
        "CataractIncision-v1",
        num_envs=num_envs,
        sim_backend="physx_cuda",
        obs_mode="state",
        control_mode="pd_ee_delta_pose",
        target_sector="right_2",
    )
    env.reset(seed=0)
    u = env.unwrapped
    surgeon = ReferenceSurgeon(env, SurgeonParams.for_sector("right_2"))
    for _ in range(steps):
        _, _, _, _, info = env.step(surgeon.act())
        if bool((info["tissue_cut"].sum(1) > 0).all()) and bool(info["incision_opened"].all()):
            break
    assert bool((info["tissue_cut"].sum(1) > 0).all()), "the surgeon did not cut in every env"
    before = u.tissue.removed.clone()
    width = u.evaluate()["external_width_mm"].clone()
    idx = torch.tensor([1, 3, 4, 13], device=u.device) % num_envs
    _, info = env.reset(options=dict(env_idx=idx))
    kept = torch.ones(num_envs, dtype=torch.bool, device=u.device)
    kept[idx] = False
    assert int(u.tissue.removed[idx].abs().sum()) == 0 and int(info["tissue_cut"][idx].sum()) == 0
    assert torch.equal(u.tissue.removed[kept], before[kept]), "a partial reset changed other envs' wounds"
    assert bool((info["external_width_mm"][idx] == 0).all()) and torch.equal(
        info["external_width_mm"][kept], width[kept]
    )
    print(f"partial reset of {idx.tolist()} with wounds: those cleared, the other {int(kept.sum())} kept")
    env.close()


def throughput(num_envs: int, steps: int, stage: str, obs_mode: str = "rgb") -> tuple[float, float, float]:
    """(env-steps/s, torch's peak GPU allocation GiB, the device's memory in use GiB) of the complete task with
    random actions."""
    torch.cuda.reset_peak_memory_stats()
    env = gym.make(
        "CataractIncision-v1",
        num_envs=num_envs,
        sim_backend="physx_cuda",
        obs_mode=obs_mode,
        stage=stage,
        reward_mode="dense",
    )
    env.reset(seed=0)
    action = torch.zeros((num_envs,) + env.unwrapped.single_action_space.shape, device=env.unwrapped.device)
    for _ in range(5):
        env.step(action)
    torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        env.step(torch.rand_like(action) * 2 - 1)
    torch.cuda.synchronize()
    sps = num_envs * steps / (time.perf_counter() - start)
    free, total = torch.cuda.mem_get_info()
    env.close()
    return sps, torch.cuda.max_memory_allocated() / 2**30, (total - free) / 2**30


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--bench-envs", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--out", type=Path, default=Path("runs/gpu_check"))
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check needs a CUDA device")
    print(f"device: {torch.cuda.get_device_name()}")
    failed = []
    checks = [
        ("batch", lambda: check_batch(args.num_envs, args.out)),
        ("cpu-cuda cut", lambda: check_cpu_cuda_cut(200)),
        ("partial reset of wounds", lambda: check_partial_reset_of_wounds(args.num_envs, 200)),
    ]
    for name, check in checks:
        try:
            check()
        except Exception as error:  # report and go on: one GPU session has to learn all it can
            print(f"FAILED {name}: {type(error).__name__}: {error}")
            failed.append(name)
    for n in args.bench_envs:
        for stage in ("low_poly", "high_poly"):
            for obs_mode in ("state", "rgb"):
                sps, peak, used = throughput(n, args.steps, stage, obs_mode)
                print(
                    f"{stage} {obs_mode}: {sps:.0f} env-steps/s at {n} envs; GPU memory: torch peak {peak:.2f} GiB, "
                    f"device in use {used:.2f} GiB"
                )
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
