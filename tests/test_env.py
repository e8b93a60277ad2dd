"""Tests of the CataractIncision-v1 task: the state observation's layout, cameras, episode start, control modes
through the env, argument checking, the eye API, and the missing-Vulkan error.

ManiSkill's interface checks (every obs/reward/control mode and its spaces, seeding, NaN actions, state round
trips, time limits, record and replay) are in ``test_conformance.py``.

The agent's own precision (every control mode's tracking, IK, clipping) is tested in ``test_keratome.py``;
here the task is exercised end to end. Environments are expensive to make (the first high-poly renderer start
loads textures), so every configuration is made once per module through the ``make_env`` fixture and reused;
tests that need a known state reset it first.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

import mani_skill_cataract  # noqa: F401  (registers the env and the agents)
from mani_skill_cataract.anatomy import CORNEA_LAYERS, EyeParams, Tissue
from mani_skill_cataract.envs.cataract_scene import (
    STAGE_CONTROL_MODE,
    START_HEIGHT_ABOVE_APEX_M,
    START_HELD_HEADING_RAD,
    START_RADIUS_M,
)

ENV_ID = "CataractIncision-v1"
CAMERAS = ("top", "side", "corner")
SIZE = 128
STATE_DIM = (
    6 + 6 + 7 + 9 + 1 + 15 + 15 + 1 + 1
)  # qpos, qvel, tcp_pose, blade axes, edge distance, tissue removed + stress, tip depth, incision opened
STEP_M = 0.2e-3  # Keratome.MAX_STEP_TRANSLATION_M: a normalised action of 1
# A pose whose blade tip is 2 mm above the corneal apex, 3 mm temporal, pitched tip-down: every camera sees it.
TOOL_QPOS_ABOVE_CORNEA = (0.003, 0.0, 0.0145, 0.0, 0.4, 0.0)


def _eye_ids(env) -> list[int]:
    return [
        i for name, i in env.unwrapped.segmentation_ids.items() if not name.startswith("keratome/") and name != "drape"
    ]


def _tool_ids(env) -> list[int]:
    return [i for name, i in env.unwrapped.segmentation_ids.items() if name.startswith("keratome/")]


def _pose_tool(env, qpos=TOOL_QPOS_ABOVE_CORNEA, seed: int = 0) -> dict:
    """Reset with ``seed``, put the tool at ``qpos`` and return fresh observations."""
    u = env.unwrapped
    env.reset(seed=seed)
    u.agent.robot.set_qpos(torch.tensor([qpos], dtype=torch.float32))
    return u.get_obs()


# --------------------------------------------------------------------------------------------- observations
def test_state_obs_is_the_flattened_state_dict(make_env):
    flat = make_env(obs_mode="state")
    tree = make_env(obs_mode="state_dict")
    a, _ = flat.reset(seed=11)
    b, _ = tree.reset(seed=11)
    parts = [b["agent"]["qpos"], b["agent"]["qvel"]] + [
        b["extra"][k]
        for k in (
            "tcp_pose",
            "blade_axes",
            "edge_to_eye_distance_m",
            "tissue_removed",
            "tissue_stress_m3",
            "tip_depth_m",
            "incision_opened",
        )
    ]
    assert torch.allclose(a, torch.cat(parts, dim=1), atol=1e-7)
    # The extras describe the tool: tcp_pose is the blade tip's pose, blade_axes its frame's axes in the world.
    u = tree.unwrapped
    assert torch.allclose(b["extra"]["tcp_pose"], u.agent.tcp_pose.raw_pose, atol=1e-7)
    axes = b["extra"]["blade_axes"].reshape(-1, 3, 3)  # rows: +x, +y, +z
    expected = u.agent.tcp_pose.to_transformation_matrix()[:, :3, :3].transpose(1, 2)
    assert torch.allclose(axes, expected, atol=1e-6)
    assert torch.allclose(b["extra"]["edge_to_eye_distance_m"][:, 0], u.edge_to_eye_distance(), atol=1e-7)


# --------------------------------------------------------------------------------------------- cameras
@pytest.fixture(scope="module")
def posed_obs(make_env):
    """Segmented views of the high- and low-poly eyes with the tool above the cornea."""
    out = {}
    for stage in ("high_poly", "low_poly"):
        env = make_env(obs_mode="rgb+depth+segmentation", stage=stage)
        out[stage] = (env, _pose_tool(env))
    return out


def test_top_camera_centres_the_eye(posed_obs):
    env, obs = posed_obs["high_poly"]
    seg = obs["sensor_data"]["top"]["segmentation"][0, ..., 0].numpy()
    eye = np.isin(seg, _eye_ids(env))
    share = eye.mean()
    assert 0.25 <= share <= 0.90, share
    ys, xs = np.nonzero(eye)
    centre = (SIZE - 1) / 2
    assert abs(xs.mean() - centre) <= 0.1 * SIZE and abs(ys.mean() - centre) <= 0.1 * SIZE, (xs.mean(), ys.mean())


@pytest.mark.parametrize("stage", ["high_poly", "low_poly"])
def test_every_camera_sees_eye_and_tool(posed_obs, stage):
    env, obs = posed_obs[stage]
    ids = env.unwrapped.segmentation_ids
    eye_ids, tool_ids = _eye_ids(env), _tool_ids(env)
    assert {"cornea", "iris", "limbus", "sclera", "drape", "keratome/blade"} <= set(ids)
    assert len(set(ids.values())) == len(ids)  # ids are distinct
    seen = set()
    for cam in CAMERAS:
        seg = obs["sensor_data"][cam]["segmentation"][0, ..., 0].numpy()
        assert np.isin(seg, eye_ids).mean() > 0.10, cam
        assert np.isin(seg, tool_ids).any(), cam
        seen |= {int(i) for i in np.unique(seg)}
    for part in ("cornea", "iris", "keratome/blade"):
        assert ids[part] in seen, part


def test_depth_agrees_with_segmentation(posed_obs):
    # The eye bulges out of the drape toward the top camera, so its pixels are nearer than the drape's.
    env, obs = posed_obs["high_poly"]
    ids = env.unwrapped.segmentation_ids
    seg = obs["sensor_data"]["top"]["segmentation"][0, ..., 0].numpy()
    depth = obs["sensor_data"]["top"]["depth"][0, ..., 0].numpy().astype(np.float64)  # mm
    eye = np.isin(seg, _eye_ids(env))
    drape = seg == ids["drape"]
    assert depth[eye].mean() < depth[drape].mean()
    # The camera is 70 mm from a point 1.5 mm below the apex: the eye's visible surface lies 68-80 mm away.
    assert 60 < np.median(depth[eye]) < 80


def test_stages_render_differently(posed_obs):
    _, high = posed_obs["high_poly"]
    _, low = posed_obs["low_poly"]
    a = high["sensor_data"]["top"]["rgb"][0].numpy().astype(np.float64)
    b = low["sensor_data"]["top"]["rgb"][0].numpy().astype(np.float64)
    # Measured: about 15 grey levels (textured vs flat shaded); the same stage and pose renders identically.
    assert np.abs(a - b).mean() > 5.0
    again = _pose_tool(posed_obs["high_poly"][0])["sensor_data"]["top"]["rgb"][0].numpy().astype(np.float64)
    assert np.abs(a - again).mean() == 0.0


# --------------------------------------------------------------------------------------------- episode start
def _tool_points_world(agent, n_axis: int = 40) -> torch.Tensor:
    """(1, N, 3) world points on the tool: the sharp edges, the plate outline, and the shaft and handle
    (their axis and four points on each capsule's surface around it)."""
    blade = agent.blade
    local = [np.asarray(blade.plate_outline_xy)]
    local = [np.c_[local[0], np.zeros(len(local[0]))]]
    for cap in (blade.shaft_capsule, blade.handle_capsule):
        xs = np.linspace(cap.p0[0], cap.p1[0] - cap.radius_m, n_axis)
        for dy, dz in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
            local.append(np.c_[xs, np.full_like(xs, dy * cap.radius_m), np.full_like(xs, dz * cap.radius_m)])
    local = torch.tensor(np.concatenate(local), dtype=torch.float32)
    pose = agent.tcp_pose
    rot = quaternion_to_matrix(pose.q)
    pts = pose.p[:, None, :] + local[None] @ rot.transpose(1, 2)
    return torch.cat([agent.sharp_edge_points_world(9), pts], dim=1)


def test_tool_starts_outside_the_eye(make_env):
    env = make_env(obs_mode="state_dict")
    u = env.unwrapped
    starts = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        agent = u.agent
        pts = _tool_points_world(agent)
        labels = u.eye.tissue_at(pts)
        assert (labels == Tissue.AIR).all(), (seed, labels.unique())
        assert obs["extra"]["edge_to_eye_distance_m"].item() > 0, seed
        tip = agent.tcp_pos[0]
        height = (tip[2] - u.eye.apex_m[0, 2]).item()
        assert START_HEIGHT_ABOVE_APEX_M[0] - 1e-6 <= height <= START_HEIGHT_ABOVE_APEX_M[1] + 1e-6, (seed, height)
        assert tip[:2].norm().item() <= START_RADIUS_M + 1e-6
        starts.append(tip.clone())
    # The start is random: 20 seeds give 20 different tips.
    assert len({tuple(np.round(t.numpy(), 7)) for t in starts}) == 20


@pytest.mark.parametrize("kwargs", [dict(stage="low_poly", control_mode="pd_ee_delta_pos"), dict(hold_rotation=True)])
def test_a_tool_that_cannot_turn_starts_heading_at_the_eye(make_env, kwargs):
    held, free = make_env(obs_mode="state_dict", **kwargs), make_env(obs_mode="state_dict")
    assert held.unwrapped.rotation_held and not free.unwrapped.rotation_held

    def heading_off_axis_deg(env, seed):  # between the blade's heading and the way to the axis, seen from above
        extra = env.reset(seed=seed)[0]["extra"]
        inward, heading = -extra["tcp_pose"][0, :2], extra["blade_axes"][0, :2]
        cos = (inward @ heading) / (inward.norm() * heading.norm())
        return math.degrees(math.acos(float(cos.clamp(-1, 1))))

    held_deg, yaws = [], []
    for seed in range(40):
        held_deg.append(heading_off_axis_deg(held, seed))
        yaws.append(float(held.unwrapped.agent.robot.get_qpos()[0, 3]))
    assert max(held_deg) <= math.degrees(START_HELD_HEADING_RAD) + 0.5, held_deg
    assert max(map(abs, yaws)) <= math.pi + 1e-6, yaws  # within the yaw joint's range, which a controller clips to
    assert max(heading_off_axis_deg(free, s) for s in range(12)) > 90  # a tool that turns starts at any heading


def test_edge_distance_turns_negative_in_tissue(make_env):
    env = make_env(obs_mode="state_dict")
    u = env.unwrapped
    env.reset(seed=0)
    apex = u.eye.apex_m[0, 2].item()
    # Tip 0.2 mm into the cornea on the axis, blade horizontal.
    u.agent.robot.set_qpos(torch.tensor([[0.0, 0.0, apex - 0.2e-3, 0.0, 0.0, 0.0]]))
    obs = u.get_obs()
    assert obs["extra"]["edge_to_eye_distance_m"].item() < 0
    assert u.eye.tissue_at(u.agent.tcp_pos[:, None, :]).item() in [int(t) for t in CORNEA_LAYERS]


# --------------------------------------------------------------------------------------------- control modes
CONTROL_MODES = ["pd_joint_pos", "pd_joint_delta_pos", "pd_ee_delta_pos", "pd_ee_delta_pose", "affine"]
ACTION_DIM = {"pd_joint_pos": 6, "pd_joint_delta_pos": 6, "pd_ee_delta_pos": 3, "pd_ee_delta_pose": 6, "affine": 12}


def _plus_x_action(env, mode: str, dx_m: float) -> np.ndarray:
    u = env.unwrapped
    if mode == "pd_joint_pos":
        a = u.agent.robot.get_qpos()[0].numpy().astype(np.float32).copy()
        a[0] += dx_m
        return a
    if mode == "affine":
        a = np.eye(3, 4, dtype=np.float32)
        a[0, 3] = dx_m / STEP_M
        return a.ravel()
    a = np.zeros(env.action_space.shape, dtype=np.float32)
    a[0] = dx_m / STEP_M
    return a


@pytest.mark.parametrize("mode", CONTROL_MODES)
def test_control_mode_moves_plus_x(make_env, mode):
    env = make_env(obs_mode="state", control_mode=mode)
    u = env.unwrapped
    assert u.control_mode == mode
    assert env.action_space.shape == (ACTION_DIM[mode],)
    env.reset(seed=3)
    p0, q0 = u.agent.tcp_pose.p.clone(), u.agent.tcp_pose.q.clone()
    dx = 0.1e-3
    env.step(_plus_x_action(env, mode, dx))
    d = (u.agent.tcp_pose.p - p0)[0]
    assert abs(d[0].item() - dx) <= 0.1 * dx, d
    assert d[1:].abs().max().item() <= 0.1 * dx, d
    # Orientation held (quaternion sign-agnostic).
    assert abs(abs((u.agent.tcp_pose.q * q0).sum().item()) - 1) < 1e-6


@pytest.mark.parametrize("mode", ["pd_ee_delta_pose", "affine"])
def test_positive_command_turns_the_tool_positively_about_each_world_axis(make_env, mode):
    """Through the task's own sim and controller config: +1 about world axis k turns the tool +2 deg about k."""
    from mani_skill.utils.geometry.rotation_conversions import (
        axis_angle_to_matrix,
        matrix_to_axis_angle,
        quaternion_to_matrix,
    )

    env = make_env(obs_mode="state", control_mode=mode)
    u = env.unwrapped
    limit = u.agent.MAX_STEP_ROTATION_RAD
    for axis in range(3):
        env.reset(seed=5)
        p0, r0 = u.agent.tcp_pose.p.clone(), quaternion_to_matrix(u.agent.tcp_pose.q)[0]
        if mode == "affine":
            rotvec = torch.zeros(3)
            rotvec[axis] = limit
            a = torch.zeros(3, 4)
            a[:, :3] = axis_angle_to_matrix(rotvec)
            action = a.numpy().ravel()
        else:
            action = np.zeros(6, dtype=np.float32)
            action[3 + axis] = 1.0
        env.step(action)
        r1 = quaternion_to_matrix(u.agent.tcp_pose.q)[0]
        turned = matrix_to_axis_angle((r1 @ r0.T)[None])[0]  # world-frame rotation of this step
        expected = torch.zeros(3)
        expected[axis] = limit
        assert torch.allclose(turned, expected, atol=0.1 * limit), (axis, turned)
        assert (u.agent.tcp_pose.p - p0).abs().max().item() < 1e-6  # about the tip


def test_affine_identity_holds_still(make_env):
    env = make_env(obs_mode="state", control_mode="affine")
    u = env.unwrapped
    env.reset(seed=4)
    p0, q0 = u.agent.tcp_pose.p.clone(), u.agent.tcp_pose.q.clone()
    for _ in range(3):
        env.step(np.eye(3, 4, dtype=np.float32).ravel())
    assert (u.agent.tcp_pose.p - p0).abs().max().item() < 1e-6
    assert abs(abs((u.agent.tcp_pose.q * q0).sum().item()) - 1) < 1e-6


@pytest.mark.parametrize("stage, mode, dim", [("low_poly", "pd_ee_delta_pos", 3), ("high_poly", "pd_ee_delta_pose", 6)])
def test_default_control_mode_per_stage(make_env, stage, mode, dim):
    assert STAGE_CONTROL_MODE[stage] == mode
    env = make_env(obs_mode="state", stage=stage)
    assert env.unwrapped.control_mode == mode
    assert env.action_space.shape == (dim,)


# --------------------------------------------------------------------------------------------- arguments
def _mentions(*fragments: str) -> str:
    """A regex matching a message that contains every fragment (escaped), in any order."""
    import re

    return "".join(f"(?=.*{re.escape(f)})" for f in fragments)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(stage="medium_poly"), _mentions("stage='medium_poly'", "high_poly", "low_poly")),
        (
            dict(control_mode="pd_ee_pose"),
            _mentions(
                "'pd_ee_pose'",
                *(
                    f"'{m}'"
                    for m in ["pd_joint_pos", "pd_joint_delta_pos", "pd_ee_delta_pos", "pd_ee_delta_pose", "affine"]
                ),
            ),
        ),
        (dict(blade_width_mm=3.0), _mentions("3.0", "2.2", "2.4", "2.75")),
        (dict(render_backend="vulkan"), _mentions("render_backend='vulkan'", "'gpu'", "'cpu'", "'none'")),
        (
            dict(eye_params=dict(cornea_radius_mm=7.8)),
            _mentions(
                "unknown eye parameter", "cornea_radius_mm", "accepted", "cornea_anterior_radius_mm", "vessel_seed"
            ),
        ),
        (dict(eye_params=dict(cornea_diameter_mm=15.0)), _mentions("cornea_diameter_mm=15.0", "[10.7, 12.6]")),
        (dict(eye_params=dict(pupil_diameter_mm=float("nan"))), _mentions("pupil_diameter_mm=nan", "[6.0, 8.0]")),
        (
            dict(robot_uids="keratome_2.2mm", blade_width_mm=2.4),
            _mentions("does not match blade_width_mm", "keratome_2.4mm"),
        ),
        (dict(robot_uids="panda"), _mentions("robot_uids='panda'", "keratome_2.2mm", "keratome_2.4mm")),
        (dict(render_backend="none", obs_mode="rgb"), _mentions("render_backend='none'", "obs_mode='rgb'", "'state'")),
    ],
    ids=[
        "stage",
        "control_mode",
        "blade_width",
        "render_backend",
        "eye_key",
        "eye_range",
        "eye_nan",
        "robot_uids",
        "not_keratome",
        "no_render_rgb",
    ],
)
def test_bad_arguments_list_the_accepted(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        gym.make(ENV_ID, **{"obs_mode": "state", **kwargs})


def test_narrower_blade(make_env):
    narrow = make_env(obs_mode="state", blade_width_mm=2.2).unwrapped
    default = make_env(obs_mode="state").unwrapped
    assert narrow.agent.uid == "keratome_2.2mm" and default.agent.uid == "keratome"
    by_uid = make_env(obs_mode="state", robot_uids="keratome_2.4mm").unwrapped  # as other ManiSkill tasks select robots
    assert by_uid.agent.blade.width_m == pytest.approx(2.4e-3)
    assert narrow.agent.blade.width_m == pytest.approx(2.2e-3)
    assert default.agent.blade.width_m == pytest.approx(2.75e-3)
    # The sharp edges span the blade's width (tool frame: shoulders at +-width/2 along y).
    for u, w in ((narrow, 2.2e-3), (default, 2.75e-3)):
        u.reset(seed=0)
        u.agent.robot.set_qpos(torch.zeros(1, 6) + torch.tensor([0, 0, 0.02, 0, 0, 0]))
        pts = u.agent.sharp_edge_points_world(9)[0]
        assert (pts[:, 1].max() - pts[:, 1].min()).item() == pytest.approx(w, rel=1e-4)


# --------------------------------------------------------------------------------------------- eye API
def test_eye_api(make_env):
    u = make_env(obs_mode="state").unwrapped
    eye = u.eye
    assert isinstance(eye.params, tuple) and len(eye.params) == u.num_envs == 1
    assert eye.params[0] == EyeParams()
    p = eye.params[0]
    assert eye.apex_m.shape == (1, 3)
    assert eye.apex_m[0, :2].abs().max().item() == 0.0
    assert eye.apex_m[0, 2].item() == pytest.approx(0.0125, abs=0.5e-3)
    assert eye.limbus_radius_m.shape == (1,)
    assert eye.limbus_radius_m.item() == pytest.approx(p.cornea_diameter_mm / 2 * 1e-3, rel=1e-5)

    apex = eye.apex_m[0, 2].item()
    at = lambda *pts: eye.tissue_at(torch.tensor(pts, dtype=torch.float32)).tolist()  # noqa: E731
    assert at((0, 0, apex - 1e-6), (0, 0, apex + 1e-6)) == [Tissue.CORNEA_EPITHELIUM, Tissue.AIR]
    # The apex is the highest non-air point on the axis (scanned at 10 nm).
    z = torch.linspace(apex - 20e-6, apex + 20e-6, 4001, dtype=torch.float64)
    labels = eye.tissue_at(torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], dim=1).float())
    top = z[labels != Tissue.AIR].max().item()
    assert top == pytest.approx(apex, abs=2e-8)

    g = eye.geometry
    t_c = p.cornea_central_thickness_mm * 1e-3
    lens_mid = (g.z_la + g.z_lp).item() / 2
    r_iris = (p.pupil_diameter_mm + p.iris_diameter_mm) / 4 * 1e-3  # mid-way across the iris
    iris_z = (g.iris_back_z(torch.tensor([[r_iris]])) + g.t_iris / 2).item()
    R = g.R_g.item()
    expected = {
        (0.0, 0.0, 0.0): Tissue.VITREOUS,
        (0.0, 0.0, apex - t_c / 2): Tissue.CORNEA_STROMA,
        (0.0, 0.0, apex - t_c - 0.5e-3): Tissue.AQUEOUS,  # the anterior chamber
        (0.0, 0.0, lens_mid): Tissue.LENS,
        (r_iris, 0.0, iris_z): Tissue.IRIS,
        (0.0, r_iris, iris_z): Tissue.IRIS,
        (R - 0.25e-3, 0.0, 0.0): Tissue.SCLERA,  # at the equator, below the vessels
        (0.0, 0.0, apex + 1e-3): Tissue.AIR,
        (R + 1e-3, 0.0, 0.0): Tissue.AIR,
        tuple((g.nerve_dir[0] * (R + 1e-3)).tolist()): Tissue.OPTIC_NERVE,
    }
    got = at(*expected)
    assert got == [int(v) for v in expected.values()], list(zip(expected.values(), got))


# --------------------------------------------------------------------------------------------- anatomy randomisation
@pytest.fixture(scope="module")
def random_anatomy_env(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        cache = tmp_path_factory.mktemp("eye_cache")
        mp.setenv("MANI_SKILL_CATARACT_CACHE", str(cache))
        env = gym.make(ENV_ID, obs_mode="rgb", stage="low_poly", randomize_anatomy=True)
        yield env, cache
        env.close()


def test_randomize_anatomy(random_anatomy_env):
    env, cache = random_anatomy_env
    u = env.unwrapped

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        assert obs["sensor_data"]["top"]["rgb"].shape == (1, SIZE, SIZE, 3)
        params = u.eye.params
        assert u.eye.limbus_radius_m.item() == pytest.approx(params[0].cornea_diameter_mm / 2e3, rel=1e-5)
        image = _pose_tool(env, seed=seed)["sensor_data"]["top"]["rgb"]
        return params, image

    p1, img1 = episode(1)
    p2, img2 = episode(2)
    p1_again, img1_again = episode(1)
    assert p1 != p2 and p1 == p1_again
    assert p1[0] != EyeParams()
    assert torch.equal(img1, img1_again)
    assert not torch.equal(img1, img2)  # a different eye is rendered
    assert any((cache / "eyes" / "low_poly").glob("*/render/sclera.glb"))


# --------------------------------------------------------------------------------------------- rendering devices
def test_missing_vulkan_device_gives_install_hint():
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json", VK_DRIVER_FILES="/nonexistent/icd.json")
    code = f"import gymnasium as gym, mani_skill_cataract\ngym.make({ENV_ID!r}, obs_mode='rgb')\n"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "mani_skill_cataract.rendering.RenderDeviceError" in proc.stderr, proc.stderr[-2000:]
    assert "mesa-vulkan-drivers" in proc.stderr and "lavapipe" in proc.stderr


# Last on purpose: making a render_backend="none" env drops SAPIEN's texture cache, so a high-poly env made
# after it reloads its textures (about 10 s).
def test_render_backend_none_for_state(make_env):
    env = make_env(obs_mode="state", render_backend="none")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1, STATE_DIM) and obs.dtype == torch.float32
    obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert obs.shape == (1, STATE_DIM)
    # Rendering is off but the task is the same: the same seed gives the same state as with rendering.
    ref, _ = make_env(obs_mode="state").reset(seed=0)
    first, _ = env.reset(seed=0)
    assert torch.equal(first, ref)


# --------------------------------------------------------------------------------------------- the scene alone
def test_the_scene_alone_observes_the_tool_and_never_ends_an_episode():
    """CataractScene-v1: the task's scene without tissue: no reward, success or failure, the same start."""
    scene = gym.make("CataractScene-v1", obs_mode="state_dict", render_backend="none", control_mode="pd_ee_delta_pose")
    task = gym.make(ENV_ID, obs_mode="state_dict", render_backend="none", control_mode="pd_ee_delta_pose")
    try:
        obs, info = scene.reset(seed=3)
        task_obs, _ = task.reset(seed=3)
        assert set(obs["extra"]) == {"tcp_pose", "blade_axes", "edge_to_eye_distance_m"}
        assert "success" not in info and "fail" not in info
        # One seed, one start: the scene and the task draw the tool's pose alike.
        assert torch.equal(obs["agent"]["qpos"], task_obs["agent"]["qpos"])
        assert torch.equal(obs["extra"]["edge_to_eye_distance_m"], task_obs["extra"]["edge_to_eye_distance_m"])
        down = torch.tensor([[0.0, 0.0, -1.0, 0.0, 0.0, 0.0]])
        for _ in range(30):  # 6 mm down: into the eye, which the scene does not cut
            obs, reward, terminated, truncated, info = scene.step(down)
            assert float(reward) == 0.0 and not bool(terminated) and not bool(truncated)
        assert float(obs["extra"]["edge_to_eye_distance_m"]) < 0  # the edge is inside the eye
        assert not hasattr(scene.unwrapped, "tissue")
    finally:
        scene.close()
        task.close()


def test_the_scene_alone_has_no_reward_to_ask_for():
    with pytest.raises(NotImplementedError, match="dense"):
        gym.make("CataractScene-v1", reward_mode="dense", render_backend="none").reset(seed=0)


# --------------------------------------------------------------------------------------------- the curriculum's ids
def test_the_two_stage_ids_share_their_spaces_and_the_low_poly_one_holds_the_rotation():
    envs = {
        eid: gym.make(eid, obs_mode="state", render_backend="none")
        for eid in ("CataractIncisionLowPoly-v1", "CataractIncisionHighPoly-v1")
    }
    try:
        low, high = envs.values()
        assert low.observation_space == high.observation_space and low.action_space == high.action_space
        assert low.action_space.shape == (6,) and low.unwrapped.stage == "low_poly" != high.unwrapped.stage
        turn_and_move = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
        moved = {}
        for eid, env in envs.items():
            env.reset(seed=0)
            before = env.unwrapped.agent.tcp_pose
            env.step(turn_and_move)
            after = env.unwrapped.agent.tcp_pose
            turned = float((quaternion_to_matrix(after.q) - quaternion_to_matrix(before.q)).abs().max())
            moved[eid] = (float(after.p[0, 0] - before.p[0, 0]), turned)
        assert moved["CataractIncisionLowPoly-v1"][1] < 1e-6  # held (float32 rounding of the drive's pose only)
        assert moved["CataractIncisionHighPoly-v1"][1] > 0.01  # turned (2 deg about z)
        for dx, _ in moved.values():
            assert abs(dx - STEP_M) < 1e-5  # both move the tip 0.2 mm along +x
    finally:
        for env in envs.values():
            env.close()


def test_hold_rotation_is_refused_outside_pd_ee_delta_pose():
    with pytest.raises(ValueError, match="hold_rotation=True needs control_mode='pd_ee_delta_pose'"):
        gym.make(ENV_ID, hold_rotation=True, control_mode="pd_joint_delta_pos", render_backend="none")


def test_a_reset_can_set_the_episodes_target_sector(make_env):
    env = make_env(obs_mode="state", render_backend="none", target_sector="right_1")
    _, info = env.reset(seed=0, options=dict(target_sector="left_2"))
    assert int(info["target_sector"]) == 4
    _, info = env.reset(seed=0)
    assert int(info["target_sector"]) == 0  # the next episode draws from target_sector again
    with pytest.raises(ValueError, match="left_9"):
        env.reset(seed=0, options=dict(target_sector="left_9"))
