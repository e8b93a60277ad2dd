"""Tests of the keratome agent: blade geometry, generated assets, and every control mode's tracking."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import gymnasium as gym
import numpy as np
import pytest
import torch
import trimesh
from mani_skill.agents.registration import REGISTERED_AGENTS
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle, quaternion_to_matrix
from mani_skill.utils.registration import REGISTERED_ENVS, register_env
from mani_skill.utils.structs.types import SceneConfig, SimConfig

import mani_skill_cataract.agents.keratome  # noqa: F401  (registers the agents)
from mani_skill_cataract.agents.keratome import (
    BLADE_WIDTHS_MM,
    JOINT_NAMES,
    WORKSPACE_HIGH_M,
    WORKSPACE_LOW_M,
    BladeGeometry,
    Keratome,
    keratome_uid_for_width,
    write_keratome_assets,
)
from mani_skill_cataract.agents.keratome.assets import blade_plate_mesh
from mani_skill_cataract.agents.keratome.controllers import (
    joints_from_tool_pose,
    project_to_rotation,
    tool_pose_from_joints,
)
from mani_skill_cataract.anatomy import EyeParams, build_geometry
from mani_skill_cataract.paths import KERATOME_ASSET_DIR

TEST_ENV_ID = "KeratomeAgentTest-v0"
Q0 = (0.001, -0.002, 0.020, 0.7, 0.4, 0.2)  # tip 1 mm / -2 mm / 20 mm, blade tilted (yaw, pitch, roll)
STEP_M = Keratome.MAX_STEP_TRANSLATION_M
STEP_RAD = Keratome.MAX_STEP_ROTATION_RAD
TOL = 0.10  # tracking within 10 % of the command in one control step


if TEST_ENV_ID not in REGISTERED_ENVS:

    @register_env(TEST_ENV_ID, max_episode_steps=1000)
    class KeratomeTestEnv(BaseEnv):
        """Empty scene holding only the keratome, at Q0 or at ``options["qpos"]``."""

        SUPPORTED_REWARD_MODES = ["none"]

        def __init__(self, *args, robot_uids="keratome", **kwargs):
            super().__init__(*args, robot_uids=robot_uids, **kwargs)

        @property
        def _default_sim_config(self):
            return SimConfig(sim_freq=100, control_freq=20, scene_config=SceneConfig(gravity=[0, 0, 0]))

        def _load_scene(self, options: dict):
            pass

        def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
            qpos = options.get("qpos", Q0)
            self.agent.reset(torch.tensor([qpos], dtype=torch.float32, device=self.device))

        def evaluate(self):
            return {}

        def _get_obs_extra(self, info: dict):
            return {}


@pytest.fixture(scope="module")
def env():
    e = gym.make(TEST_ENV_ID, render_backend="none", obs_mode="state")
    yield e.unwrapped
    e.close()


def _reset(env, mode: str, qpos=Q0):
    env.agent.set_control_mode(mode)
    env.reset(seed=0, options=dict(qpos=list(qpos)))


def _tcp(env) -> tuple[np.ndarray, np.ndarray]:
    pose = env.agent.tcp_pose
    return pose.p[0].double().numpy().copy(), quaternion_to_matrix(pose.q[0].double()).numpy().copy()


def _step_and_measure(env, action) -> tuple[np.ndarray, np.ndarray]:
    """One control step; returns the measured world translation (m) and rotation vector (rad) of the tool."""
    p0, r0 = _tcp(env)
    env.step(torch.as_tensor(np.asarray(action, dtype=np.float32))[None])
    p1, r1 = _tcp(env)
    return p1 - p0, matrix_to_axis_angle(torch.from_numpy(r1 @ r0.T)).numpy()


def _assert_tracks(measured: np.ndarray, commanded: np.ndarray, what: str):
    err = np.linalg.norm(measured - commanded)
    assert err <= TOL * np.linalg.norm(commanded), f"{what}: measured {measured}, commanded {commanded}"


# ------------------------------------------------------------------------------------------------------- #
# Blade geometry
# ------------------------------------------------------------------------------------------------------- #
@pytest.mark.parametrize("width_mm", BLADE_WIDTHS_MM)
def test_sharp_edges_end_at_the_shoulders(width_mm):
    blade = BladeGeometry.from_width_mm(width_mm)
    edges = blade.sharp_edges
    assert edges.shape == (2, 2, 3)
    np.testing.assert_allclose(edges[:, 0], 0.0)  # both start at the tip, the tool frame's origin
    np.testing.assert_allclose(sorted(edges[:, 1, 1]), [-width_mm / 2e3, width_mm / 2e3], rtol=1e-12)
    np.testing.assert_allclose(edges[:, 1, 0], blade.shoulder_x_m)
    assert np.all(edges[..., 0] <= 0) and np.allclose(edges[..., 2], 0)
    # Clinical proportions: edge length about the width, tip half-angle 25-30 deg.
    edge_len = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    np.testing.assert_allclose(edge_len, blade.edge_length_m)
    assert 0.9 < blade.edge_length_m / blade.width_m < 1.2
    assert 25 <= math.degrees(blade.tip_half_angle_rad) <= 30
    # The blade reaches full width at the shoulders: the outline's widest points are there.
    outline = blade.plate_outline_xy
    assert np.isclose(outline[:, 1].max(), blade.half_width_m) and outline[:, 0].max() == 0.0


def test_sharp_edge_points_lie_on_the_edges():
    blade = BladeGeometry.from_width_mm(2.75)
    pts = blade.sharp_edge_points(5)
    assert pts.shape == (9, 3)
    np.testing.assert_allclose(pts[0], 0.0)
    for p in pts[1:]:
        # On a front edge: |y| / -x = tan(half angle), and not beyond the shoulders.
        assert np.isclose(abs(p[1]), -p[0] * math.tan(blade.tip_half_angle_rad), atol=1e-12)
        assert blade.shoulder_x_m - 1e-12 <= p[0] < 0
    assert np.isclose(np.abs(pts[:, 1]).max(), blade.half_width_m)
    with pytest.raises(ValueError):
        blade.sharp_edge_points(1)


def test_blade_half_thickness_profile():
    blade = BladeGeometry.from_width_mm(2.75)
    h0 = blade.half_thickness_m
    assert 0.05e-3 <= h0 <= 0.07e-3  # ~0.12 mm thick on the centre line
    x_body = (blade.shoulder_x_m + blade.rear_x_m) / 2
    xs = np.array([0.0, blade.shoulder_x_m, x_body, x_body, x_body, 1e-4, blade.rear_x_m - 1e-4, x_body])
    ys = np.array([0.0, blade.half_width_m, 0.0, blade.half_width_m / 2, -blade.half_width_m, 0.0, 0.0, 2e-3])
    h = blade.blade_half_thickness_at(xs, ys)
    # Sharp tip and edges: zero thickness; thickest on the centre line behind the shoulders; bevel halfway.
    np.testing.assert_allclose(h, [0, 0, h0, h0 / 2, 0, 0, 0, 0], atol=1e-15)
    # Torch in, torch out, same values.
    ht = blade.blade_half_thickness_at(torch.tensor(xs), torch.tensor(ys))
    assert isinstance(ht, torch.Tensor)
    np.testing.assert_allclose(ht.numpy(), h, atol=1e-15)


def test_blunt_parts_are_capsules_behind_the_plate():
    blade = BladeGeometry.from_width_mm(2.4)
    shaft, handle = blade.shaft_capsule, blade.handle_capsule
    assert shaft.p0[0] == blade.rear_x_m and np.isclose(shaft.p0[0] - shaft.p1[0], 12e-3)
    np.testing.assert_allclose(handle.p0, shaft.p1)
    assert 0.5e-3 <= 2 * shaft.radius_m <= 0.7e-3 and np.isclose(2 * handle.radius_m, 3e-3)
    assert np.isclose(handle.p0[0] - handle.p1[0], 50e-3)


@pytest.mark.parametrize("width_mm", BLADE_WIDTHS_MM)
def test_accepted_widths(width_mm):
    assert BladeGeometry.from_width_mm(width_mm).width_m == pytest.approx(width_mm * 1e-3)
    uid = keratome_uid_for_width(width_mm)
    assert uid in REGISTERED_AGENTS
    assert REGISTERED_AGENTS[uid].agent_cls.blade.width_mm == width_mm


@pytest.mark.parametrize("bad", [2.0, 2.5, 3.0, 0.0275])
def test_rejected_widths_list_the_accepted(bad):
    for fn in (BladeGeometry.from_width_mm, keratome_uid_for_width):
        with pytest.raises(ValueError) as info:
            fn(bad)
        msg = str(info.value)
        assert str(bad) in msg and all(str(w) in msg for w in BLADE_WIDTHS_MM)


def test_default_uid_is_the_2_75mm_blade():
    assert keratome_uid_for_width(2.75) == "keratome" and Keratome.blade.width_mm == 2.75


# ------------------------------------------------------------------------------------------------------- #
# Assets
# ------------------------------------------------------------------------------------------------------- #
def test_generated_assets_are_deterministic_and_committed(tmp_path):
    written = write_keratome_assets(tmp_path)
    names = sorted(p.name for p in written)
    assert names == sorted(p.name for p in tmp_path.iterdir())
    for w in BLADE_WIDTHS_MM:
        assert f"keratome_{w:g}mm.urdf" in names and f"blade_{w:g}mm.glb" in names
    for p in written:
        committed = KERATOME_ASSET_DIR / p.name
        assert committed.is_file(), f"{committed} missing: regenerate the assets"
        assert committed.read_bytes() == p.read_bytes(), f"{p.name} differs from the committed file"


@pytest.mark.parametrize("width_mm", BLADE_WIDTHS_MM)
def test_urdf_structure(width_mm):
    agent_cls = REGISTERED_AGENTS[keratome_uid_for_width(width_mm)].agent_cls
    urdf = agent_cls.urdf_path
    assert urdf.startswith("/") and KERATOME_ASSET_DIR.joinpath(f"keratome_{width_mm:g}mm.urdf").samefile(urdf)
    root = ET.parse(urdf).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    kinds = [joints[n].get("type") for n in JOINT_NAMES]
    assert kinds == ["prismatic"] * 3 + ["revolute"] * 3
    axes = [joints[n].find("axis").get("xyz") for n in JOINT_NAMES]
    assert axes == ["1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0"]
    lims = [
        (float(joints[n].find("limit").get("lower")), float(joints[n].find("limit").get("upper"))) for n in JOINT_NAMES
    ]
    assert lims[:3] == list(zip(WORKSPACE_LOW_M, WORKSPACE_HIGH_M))
    assert lims[4] == (-1.4, 1.4)
    assert not list(root.iter("collision"))  # visual only
    for link in root.findall("link"):
        assert float(link.find("inertial/mass").get("value")) > 0
        for mesh in link.iter("mesh"):
            fname = mesh.get("filename")
            assert not fname.startswith("/") and (KERATOME_ASSET_DIR / fname).is_file()


@pytest.mark.parametrize("width_mm", BLADE_WIDTHS_MM)
def test_plate_mesh_is_closed_and_matches_the_thickness_profile(width_mm):
    blade = BladeGeometry.from_width_mm(width_mm)
    mesh = blade_plate_mesh(blade)
    merged = mesh.copy()
    merged.merge_vertices()
    assert merged.is_watertight and merged.volume > 0
    # Points on the top and bottom facets lie at +-blade_half_thickness_at (the roof is exact).
    tri = mesh.triangles[mesh.face_normals[:, 2] != 0]
    w = np.random.default_rng(0).dirichlet([1, 1, 1], (len(tri), 20))
    pts = np.einsum("fkj,fjd->fkd", w, tri).reshape(-1, 3)
    h = blade.blade_half_thickness_at(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(np.abs(pts[:, 2]), h, atol=1e-12)
    glb = trimesh.load(KERATOME_ASSET_DIR / f"blade_{width_mm:g}mm.glb")
    np.testing.assert_allclose(glb.bounds, mesh.bounds, atol=1e-9)


# ------------------------------------------------------------------------------------------------------- #
# Kinematics
# ------------------------------------------------------------------------------------------------------- #
def test_analytic_ik_inverts_forward_kinematics():
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor([-0.016, -0.016, 0.002, -6.0, -1.39, -3.1], dtype=torch.float64)
    hi = torch.tensor([0.016, 0.016, 0.030, 6.0, 1.39, 3.1], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(256, 6, generator=g, dtype=torch.float64)
    p, r = tool_pose_from_joints(q)
    q_back = joints_from_tool_pose(p, r, q)
    torch.testing.assert_close(q_back, q, atol=1e-9, rtol=0)
    # Yaw unwraps to the branch nearest the reference (a full turn away is the same rotation).
    q_ref = q.clone()
    q_ref[:, 3] += 2 * math.pi
    torch.testing.assert_close(joints_from_tool_pose(p, r, q_ref)[:, 3], q[:, 3] + 2 * math.pi, atol=1e-9, rtol=0)


def test_project_to_rotation():
    g = torch.Generator().manual_seed(1)
    m = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)  # half of these have det < 0
    r = project_to_rotation(m)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(r @ r.transpose(1, 2), eye, atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(64, dtype=torch.float64), atol=1e-10, rtol=0)
    rot = tool_pose_from_joints(torch.tensor([[0, 0, 0, 0.3, -0.2, 0.5]], dtype=torch.float64))[1]
    torch.testing.assert_close(project_to_rotation(rot * 1.7), rot)  # scaled rotation -> the rotation


# ------------------------------------------------------------------------------------------------------- #
# Agent and controllers (one env for the module)
# ------------------------------------------------------------------------------------------------------- #
def test_agent_basics(env):
    agent = env.agent
    assert agent.control_mode == "pd_ee_delta_pose"  # the default
    assert set(agent.supported_control_modes) == {
        "pd_joint_pos",
        "pd_joint_delta_pos",
        "pd_ee_delta_pos",
        "pd_ee_delta_pose",
        "affine",
    }
    assert agent.tcp.name == "blade_tip"
    assert all(bool(link.disable_gravity.all()) for link in agent.robot.links)
    _reset(env, "pd_ee_delta_pose")
    for _ in range(2):
        # The CPU's direct read of the tip is ManiSkill's, to the bit, and a new tensor (kept values stay put).
        raw = agent.tcp_raw_pose
        assert raw.dtype == torch.float32 and raw.shape == (1, 7) and torch.equal(raw, agent.tcp.pose.raw_pose)
        kept = raw.clone()
        env.step(torch.tensor([[0.3, -0.5, 0.2, 0.4, -0.2, 0.6]]))
        assert torch.equal(raw, kept) and not torch.equal(agent.tcp_raw_pose, kept)
    _reset(env, "pd_ee_delta_pose")
    p, r = _tcp(env)
    np.testing.assert_allclose(p, Q0[:3], atol=1e-7)  # TCP position == prismatic joint values
    r_expected = tool_pose_from_joints(torch.tensor([Q0], dtype=torch.float64))[1][0].numpy()
    np.testing.assert_allclose(r, r_expected, atol=1e-6)  # R = Rz(yaw) Ry(pitch) Rx(roll)
    # The sharp edges in the world: the tip at the TCP, the shoulders at +-width/2 along the tool's y axis.
    pts = agent.sharp_edge_points_world(3)[0].double().numpy()
    np.testing.assert_allclose(pts[0], p, atol=1e-7)
    np.testing.assert_allclose(pts[2], p + r @ Keratome.blade.sharp_edges[0, 1], atol=1e-7)


def test_rest_keyframe_is_above_the_apex_blade_horizontal(env):
    kf = Keratome.keyframes["rest"]
    _reset(env, "pd_ee_delta_pose", qpos=kf.qpos)
    p, r = _tcp(env)
    apex_z = float(build_geometry(EyeParams()).apex_z[0])
    assert 0.007 < p[2] - apex_z < 0.009 and np.allclose(p[:2], 0)  # about 8 mm above the default eye's apex
    np.testing.assert_allclose(r, np.eye(3), atol=1e-6)


AXES = np.eye(3)


@pytest.mark.parametrize("scale", [1.0, 0.1, -1.0])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_ee_delta_pose_translation(env, axis, scale):
    _reset(env, "pd_ee_delta_pose")
    action = np.zeros(6)
    action[axis] = scale
    dp, dr = _step_and_measure(env, action)
    _assert_tracks(dp, scale * STEP_M * AXES[axis], "translation")
    assert np.linalg.norm(dr) < 1e-4 * STEP_RAD  # orientation kept


@pytest.mark.parametrize("scale", [1.0, 0.1, -1.0])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_ee_delta_pose_rotation_about_the_tip(env, axis, scale):
    _reset(env, "pd_ee_delta_pose")
    action = np.zeros(6)
    action[3 + axis] = scale
    dp, dr = _step_and_measure(env, action)
    _assert_tracks(dr, scale * STEP_RAD * AXES[axis], "rotation")  # +1 turns positively about the world axis
    assert np.linalg.norm(dp) < 1e-7  # about the tip: the tip stays


def test_ee_delta_pose_rotation_is_clipped_by_norm(env):
    _reset(env, "pd_ee_delta_pose")
    dp, dr = _step_and_measure(env, [0, 0, 0, 3.0, 4.0, 0])
    _assert_tracks(dr, STEP_RAD * np.array([0.6, 0.8, 0.0]), "clipped rotation")


@pytest.mark.parametrize("scale", [1.0, 0.1])
def test_ee_delta_pos_moves_and_holds_orientation(env, scale):
    _reset(env, "pd_ee_delta_pos")
    assert env.agent.single_action_space.shape == (3,)
    command = np.array([1.0, -1.0, 0.5]) * scale
    for _ in range(5):  # orientation must not drift over several steps either
        dp, dr = _step_and_measure(env, command)
        _assert_tracks(dp, command * STEP_M, "translation")
        assert np.linalg.norm(dr) < 1e-4 * STEP_RAD


@pytest.mark.parametrize("scale", [1.0, 0.1, -1.0])
@pytest.mark.parametrize("joint", range(6))
def test_joint_delta_pos(env, joint, scale):
    _reset(env, "pd_joint_delta_pos")
    action = np.zeros(6)
    action[joint] = scale
    q0 = torch.tensor([Q0], dtype=torch.float64)
    dq = torch.zeros(1, 6, dtype=torch.float64)
    dq[0, joint] = scale * (STEP_M if joint < 3 else STEP_RAD)
    p_exp, r_exp = tool_pose_from_joints(q0 + dq)
    r0 = tool_pose_from_joints(q0)[1]
    dr_exp = matrix_to_axis_angle(r_exp @ r0.transpose(1, 2))[0].numpy()
    dp, dr = _step_and_measure(env, action)
    _assert_tracks(dp if joint < 3 else dr, (p_exp[0] - q0[0, :3]).numpy() if joint < 3 else dr_exp, "joint step")
    measured_dq = env.agent.robot.get_qpos()[0].double() - q0[0]
    assert abs(measured_dq[joint] - dq[0, joint]) <= TOL * abs(dq[0, joint])


def test_joint_pos_absolute(env):
    _reset(env, "pd_joint_pos")
    target = np.array(Q0) + np.array([STEP_M, -STEP_M, STEP_M / 2, STEP_RAD, -STEP_RAD, STEP_RAD / 2])
    env.step(torch.tensor(target, dtype=torch.float32)[None])
    dq = env.agent.robot.get_qpos()[0].double().numpy() - np.array(Q0)
    _assert_tracks(dq, target - np.array(Q0), "absolute joint target")


def _affine(rot=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.hstack([np.asarray(rot, dtype=np.float64), np.asarray(t, dtype=np.float64)[:, None]]).ravel()


def _rotvec_matrix(rotvec) -> np.ndarray:
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix

    return axis_angle_to_matrix(torch.tensor(rotvec, dtype=torch.float64)).numpy()


def test_affine_identity_holds_still(env):
    _reset(env, "affine")
    assert env.agent.single_action_space.shape == (12,)
    for _ in range(3):
        dp, dr = _step_and_measure(env, _affine())
        assert np.linalg.norm(dp) < 1e-7 and np.linalg.norm(dr) < 1e-6


def test_affine_translation(env):
    _reset(env, "affine")
    dp, dr = _step_and_measure(env, _affine(t=(0.5, -0.5, 0.5)))
    _assert_tracks(dp, np.array([0.1e-3, -0.1e-3, 0.1e-3]), "affine translation")  # 0.5 -> 0.1 mm
    assert np.linalg.norm(dr) < 1e-6


def test_affine_translation_is_clipped(env):
    _reset(env, "affine")
    dp, _ = _step_and_measure(env, _affine(t=(3.0, -2.0, 0.0)))
    _assert_tracks(dp, np.array([STEP_M, -STEP_M, 0.0]), "clipped affine translation")


@pytest.mark.parametrize("rotvec_deg", [(1.0, 0, 0), (0, -1.0, 0), (0, 0, 1.5), (0.6, 0.6, -0.6)])
def test_affine_small_rotation_turns_about_the_tip(env, rotvec_deg):
    _reset(env, "affine")
    rotvec = np.radians(rotvec_deg)
    dp, dr = _step_and_measure(env, _affine(rot=_rotvec_matrix(rotvec)))
    _assert_tracks(dr, rotvec, "affine rotation")
    assert np.linalg.norm(dp) < 1e-7


def test_affine_rotation_is_clipped_to_the_step_limit(env):
    _reset(env, "affine")
    rotvec = np.radians([0.0, 6.0, 8.0])  # 10 deg -> 2 deg about the same axis
    dp, dr = _step_and_measure(env, _affine(rot=_rotvec_matrix(rotvec)))
    _assert_tracks(dr, rotvec / np.linalg.norm(rotvec) * STEP_RAD, "clipped affine rotation")
    assert np.linalg.norm(dp) < 1e-7


def test_affine_non_rotation_is_projected(env):
    _reset(env, "affine")
    rotvec = np.radians([0.0, 0.0, 1.0])
    # Scaled and with a symmetric stretch: the polar factor is still the 1 deg rotation.
    stretch = np.array([[1.2, 0.1, 0.0], [0.1, 0.9, 0.0], [0.0, 0.0, 1.1]])
    dp, dr = _step_and_measure(env, _affine(rot=_rotvec_matrix(rotvec) @ stretch))
    _assert_tracks(dr, rotvec, "projected rotation")
    # A reflection (det -1) still gives a proper rotation: the tool must not flip.
    _reset(env, "affine")
    dp, dr = _step_and_measure(env, _affine(rot=np.diag([1.0, 1.0, -1.0])))
    assert np.linalg.norm(dr) <= STEP_RAD * (1 + TOL) and np.linalg.norm(dp) < 1e-6


def test_affine_and_ee_reject_nan(env):
    _reset(env, "affine")
    with pytest.raises(ValueError):
        env.step(torch.full((1, 12), float("nan")))


@pytest.mark.parametrize("mode", ["pd_ee_delta_pose", "pd_ee_delta_pos", "affine"])
def test_workspace_box_clips_the_tip(env, mode):
    start = (WORKSPACE_HIGH_M[0] - 0.3e-3, WORKSPACE_LOW_M[1] + 0.3e-3, WORKSPACE_LOW_M[2] + 0.3e-3, 0.7, 0.4, 0.2)
    _reset(env, mode, qpos=start)
    push = {"pd_ee_delta_pose": [1, -1, -1, 0, 0, 0], "pd_ee_delta_pos": [1, -1, -1]}.get(mode, _affine(t=(1, -1, -1)))
    for _ in range(6):  # 1.2 mm of commands against a box 0.3 mm away
        env.step(torch.tensor(push, dtype=torch.float32)[None])
        target = env.agent.controller.controllers["arm"]._target_qpos[0]
        assert target[0] <= WORKSPACE_HIGH_M[0] and target[1] >= WORKSPACE_LOW_M[1] and target[2] >= WORKSPACE_LOW_M[2]
    p, _ = _tcp(env)
    np.testing.assert_allclose(p, [WORKSPACE_HIGH_M[0], WORKSPACE_LOW_M[1], WORKSPACE_LOW_M[2]], atol=1e-6)


def test_pitch_is_clipped_away_from_gimbal_lock(env):
    _reset(env, "pd_ee_delta_pose", qpos=(0, 0, 0.02, 0.0, 1.38, 0.0))
    for _ in range(5):
        env.step(torch.tensor([0, 0, 0, 0, 1.0, 0], dtype=torch.float32)[None])
    assert env.agent.robot.get_qpos()[0, 4] <= 1.4 + 1e-5


@pytest.mark.parametrize("target_mode", ["pd_ee_delta_pose", "pd_ee_delta_pos", "pd_joint_delta_pos"])
def test_replay_conversion_from_joint_pos(env, target_mode):
    """ManiSkill's replay conversion from pd_joint_pos reproduces the motion (rotations included where the
    target mode has them): this needs the ``arm`` key, the isinstance checks and the rotation-sign fix."""
    from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

    _reset(env, "pd_joint_pos")
    target_env = gym.make(TEST_ENV_ID, render_backend="none", obs_mode="state", control_mode=target_mode)
    try:
        target_env.reset(seed=0, options=dict(qpos=list(Q0)))
        per_step = np.array([0.1e-3, -0.1e-3, 0.05e-3, math.radians(1.0), math.radians(-0.5), math.radians(0.8)])
        if target_mode == "pd_ee_delta_pos":
            per_step[3:] = 0  # that mode holds the orientation
        actions = np.array([np.array(Q0) + per_step * (i + 1) for i in range(8)], dtype=np.float32)
        from_pd_joint_pos(target_mode, actions, env, target_env)
        p_ref, r_ref = _tcp(env)
        p, r = _tcp(target_env.unwrapped)
        assert np.linalg.norm(p_ref - np.array(Q0[:3])) > 0.5e-3  # it did move
        assert np.linalg.norm(p - p_ref) < 0.01e-3
        angle_err = np.linalg.norm(matrix_to_axis_angle(torch.from_numpy(r @ r_ref.T)).numpy())
        assert angle_err < math.radians(0.1)
    finally:
        target_env.close()
