"""The task's semantics: sectors, technique rules, success and failure, the reward modes, surgeon targets."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import mani_skill_cataract  # noqa: F401
from mani_skill_cataract.anatomy import Tissue
from mani_skill_cataract.envs.cataract_incision import DEFAULT_REWARD
from mani_skill_cataract.incision.sectors import (
    NO_SECTOR,
    SECTOR_NAMES,
    SectorLayout,
    check_sector,
    check_sectors,
    half_of_sector,
)
from mani_skill_cataract.incision.technique import TECHNIQUE_FLAGS, WIDTH_ALLOWANCE_VOXELS, TechniqueRules


# ------------------------------------------------------------------------------------------------ sectors
def _sector(layout: SectorLayout, deg: float) -> int:
    return int(layout.sector_of(torch.tensor([math.radians(deg)], dtype=torch.float64))[0])


@pytest.mark.parametrize(
    "deg, expected",
    [
        (30.001, 0),
        (89.999, 0),
        (-29.999, 1),
        (29.999, 1),
        (-89.999, 2),
        (-30.001, 2),
        (90.001, 3),
        (149.999, 3),
        (150.001, 4),
        (209.999, 4),
        (-150.001, 4),
        (210.001, 5),
        (-90.001, 5),
        (269.999, 5),
        (390.0 + 0.001, 0),
    ],
)
def test_symmetric_sectors_follow_the_brief(deg, expected):
    assert _sector(SectorLayout(), deg) == expected


def test_paper_layout_gives_the_right_half_three_quarters_of_the_clock():
    paper = SectorLayout.named("paper")
    phi = torch.linspace(-math.pi, math.pi, 36001, dtype=torch.float64)[:-1]
    half = paper.half_of(phi)
    assert float((half == 1).double().mean()) == pytest.approx(0.25, abs=1e-3)
    sector = paper.sector_of(phi)
    for s in range(6):  # three equal sectors per half
        expected = 0.25 if s < 3 else 0.25 / 3
        assert float((sector == s).double().mean()) == pytest.approx(expected, abs=1e-3)
    assert _sector(paper, 0.0) == 1 and _sector(paper, 180.0) == 4 and _sector(paper, 100.0) == 0


def test_sector_centres_lie_in_their_sectors_and_nan_has_no_sector():
    for layout in (SectorLayout(), SectorLayout.paper(), SectorLayout(math.radians(-80), math.radians(100))):
        for s in range(6):
            assert _sector(layout, math.degrees(layout.sector_center_rad(s))) == s
    nan = SectorLayout().sector_of(torch.tensor([float("nan")]))
    assert int(nan[0]) == NO_SECTOR and int(half_of_sector(nan)[0]) == NO_SECTOR


def test_sector_names_and_bad_sectors():
    assert check_sector("Left 2") == 4 and check_sector("r3") == 2 and check_sector(np.int64(5)) == 5
    assert check_sectors(None) == tuple(range(6)) and check_sectors(["right_1", 0, "left_3"]) == (0, 5)
    for bad in (6, -1, 2.5, True, "up"):
        with pytest.raises(ValueError, match="right_1"):
            check_sector(bad)
    with pytest.raises(ValueError, match="at least one"):
        check_sectors([])
    with pytest.raises(ValueError, match="symmetric"):
        SectorLayout.named("asymmetric")
    with pytest.raises(ValueError, match="span"):
        SectorLayout(1.0, 1.0)


# ------------------------------------------------------------------------------------------------ technique rules
def _measurements(**changes):
    """A clean incision's measurements (one env), with some changed."""
    m = dict(
        entry_inside_limbus_m=torch.tensor([0.5e-3]),
        limbus_cut=torch.tensor([0]),
        opened=torch.tensor([True]),
        withdrawn=torch.tensor([True]),
        tunnel_length_m=torch.tensor([1.9e-3]),
        external_width_m=torch.tensor([2.8e-3]),
        internal_width_m=torch.tensor([2.5e-3]),
        blade_width_m=2.75e-3,
        voxel_size_m=0.05e-3,
        blade_angle_deg=torch.tensor([25.0]),
        tip_in_cornea=torch.tensor([True]),
        perforations=torch.tensor([1]),
        chamber_depth_m=torch.tensor([0.5e-3]),
        torn_area_m2=torch.tensor([0.2e-6]),
    )
    m.update({k: v if k in ("blade_width_m", "voxel_size_m") else torch.tensor([v]) for k, v in changes.items()})
    return m


@pytest.mark.parametrize(
    "change, flag",
    [
        (dict(entry_inside_limbus_m=-0.1e-3), "entry_too_posterior"),
        (dict(limbus_cut=3), "entry_too_posterior"),
        (dict(entry_inside_limbus_m=1.6e-3), "entry_too_central"),
        (dict(tunnel_length_m=1.2e-3), "tunnel_too_short"),
        (dict(tunnel_length_m=2.7e-3), "tunnel_too_long"),
        (dict(external_width_m=2.75e-3 + 0.3e-3 + WIDTH_ALLOWANCE_VOXELS * 0.05e-3 + 0.01e-3), "wound_too_wide"),
        (dict(internal_width_m=3.2e-3), "wound_too_wide"),
        (dict(blade_angle_deg=5.0, perforations=0), "blade_angle"),
        (dict(blade_angle_deg=50.0, perforations=0), "blade_angle"),
        (dict(chamber_depth_m=1.6e-3), "chamber_too_deep"),
        (dict(perforations=2), "multiple_perforations"),
        (dict(torn_area_m2=0.3e-6), "blunt_tear"),
    ],
)
def test_each_rule_raises_its_flag_only(change, flag):
    rules = TechniqueRules()
    assert not rules.violations(**_measurements()).any()
    raised = rules.violations(**_measurements(**change))[0]
    assert [f for f, v in zip(TECHNIQUE_FLAGS, raised.tolist()) if v] == [flag]


def test_rules_wait_for_their_moment():
    rules = TechniqueRules()
    # The tunnel is judged only once the chamber is entered; the angle only in the cornea before perforating.
    assert not rules.violations(**_measurements(opened=False, tunnel_length_m=0.3e-3)).any()
    assert not rules.violations(**_measurements(withdrawn=False, perforations=3)).any()
    assert not rules.violations(**_measurements(blade_angle_deg=5.0, perforations=1)).any()
    assert not rules.violations(**_measurements(blade_angle_deg=5.0, perforations=0, tip_in_cornea=False)).any()
    nan = float("nan")
    assert not rules.violations(
        **_measurements(entry_inside_limbus_m=nan, tunnel_length_m=nan, external_width_m=nan)
    ).any()


def test_bad_rules_are_refused_with_the_accepted_values():
    with pytest.raises(ValueError, match="accepted keys"):
        TechniqueRules.from_kwargs(dict(tunnel_mm=(1, 2)))
    with pytest.raises(ValueError, match="low < high"):
        TechniqueRules(tunnel_length_mm=(2.5, 1.5))
    with pytest.raises(ValueError, match="pair"):
        TechniqueRules(blade_angle_deg=10)
    with pytest.raises(ValueError, match=">= 0"):
        TechniqueRules(max_wound_excess_mm=-1)
    with pytest.raises(ValueError, match="technique flags"):
        TechniqueRules(terminal_flags=("iris_touch",))
    assert TechniqueRules.from_kwargs(TechniqueRules().to_dict()) == TechniqueRules()


# ------------------------------------------------------------------------------------------------ the env
def make(stage="low_poly", **kwargs):
    kwargs.setdefault("obs_mode", "state")
    kwargs.setdefault("render_backend", "none")
    kwargs.setdefault("reward_mode", "dense")
    return gym.make("CataractIncision-v1", stage=stage, control_mode="pd_ee_delta_pose", **kwargs)


def place_before_entry(env, *, phi_deg=0.0, inside_mm=0.4, tilt_up_deg=5.0, seed=0) -> np.ndarray:
    """Reset, put the tip 1 mm before an entry ``inside_mm`` inside the limbus at clock angle ``phi_deg``, the blade
    pointing at the axis, tip tilted up; returns the blade's axis (world)."""
    env.reset(seed=seed)
    u = env.unwrapped
    phi, a = math.radians(phi_deg), math.radians(tilt_up_deg)
    r = float(u.eye.limbus_radius_m[0]) - inside_mm * 1e-3
    z = float(u.eye.cornea_anterior_z_m(torch.tensor([r], dtype=torch.float64))[0])
    d = np.array([-math.cos(phi) * math.cos(a), -math.sin(phi) * math.cos(a), math.sin(a)])
    start = np.array([r * math.cos(phi), r * math.sin(phi), z]) - 1e-3 * d
    u.agent.robot.set_qpos(torch.tensor([[*start, phi + math.pi, -a, 0.0]], dtype=torch.float32))
    u.agent.controller.reset()
    return d


def straight_cut(env, *, phi_deg=0.0, inside_mm=0.4, tilt_up_deg=5.0, depth_mm=3.5, withdraw=True, seed=0):
    """Reset, put the tip 1 mm before an entry ``inside_mm`` inside the limbus at clock angle ``phi_deg`` (blade
    pointing at the axis, tip tilted up), then push straight along the blade ``depth_mm`` and back out.

    Returns the list of (reward, terminated, info) per step, stopping at termination.
    """
    u = env.unwrapped
    d = place_before_entry(env, phi_deg=phi_deg, inside_mm=inside_mm, tilt_up_deg=tilt_up_deg, seed=seed)
    action = np.zeros(6, dtype=np.float32)
    action[:3] = d / np.abs(d).max()
    n = int(math.ceil((1.0 + depth_mm) * 1e-3 / (np.linalg.norm(action[:3]) * u.agent.MAX_STEP_TRANSLATION_M)))
    out = []
    for a_ in [action] * n + ([-action] * (n + 3) if withdraw else []):
        _, reward, terminated, _, info = env.step(a_)
        out.append((float(reward[0]), bool(terminated[0]), info))
        if terminated[0]:
            break
    return out


def test_low_poly_success_is_any_complete_corneal_incision():
    env = make("low_poly", target_sector="right_2")
    steps = straight_cut(env)
    reward, terminated, info = steps[-1]
    assert terminated and bool(info["success"][0]) and not bool(info["fail"][0])
    assert reward == pytest.approx(DEFAULT_REWARD["reward_success"])
    assert bool(info["incision_opened"][0]) and float(info["internal_width_mm"][0]) >= 0.8 * 2.75
    assert int(info["sector"][0]) == SECTOR_NAMES.index("right_2") and int(info["half"][0]) == 0
    assert bool(info["in_target_sector"][0]) and int(info["stage"][0]) == 0
    cut_steps = [r for r, _, i in steps[:-1] if int(i["tissue_cut_step"][0, int(Tissue.CORNEA_STROMA)]) > 0]
    assert cut_steps and all(r == pytest.approx(DEFAULT_REWARD["reward_correct"]) for r in cut_steps)
    # Before touching the eye the shaping rewards approaching the cornea's centre and charges for time.
    first_reward, _, first_info = steps[0]
    assert int(first_info["tissue_cut_step"].sum()) == 0 and -0.01 < first_reward < 0.1 * 0.35
    env.close()


def test_wrong_tissue_fails_and_ends_the_episode():
    env = make("low_poly")  # the limbus is wrong tissue in the lenient stage
    reward, terminated, info = straight_cut(env, inside_mm=-0.3)[-1]
    assert terminated and bool(info["fail"][0]) and not bool(info["success"][0])
    assert reward == pytest.approx(DEFAULT_REWARD["reward_fail"]) and int(info["tissue_cut"][0, int(Tissue.LIMBUS)]) > 0
    env.close()


def test_an_info_kept_does_not_change_as_the_env_steps_on():
    """Every step's info holds its own values, even where the env updates its state in place (on the CPU
    evaluate() works on NumPy views of that state)."""
    env = make("high_poly")
    snapshots, step = [], env.step

    def recording_step(action):
        out = step(action)
        snapshots.append({k: v.clone() for k, v in out[4].items()})
        return out

    env.step = recording_step
    steps = straight_cut(env, tilt_up_deg=5.0)  # counts, flags, the openings and the depth all change on the way
    assert len({int(info["tissue_cut"].sum()) for _, _, info in steps}) > 10
    for (_, _, info), snapshot in zip(steps, snapshots, strict=True):
        assert info.keys() == snapshot.keys()
        for key, value in info.items():
            assert torch.equal(value, snapshot[key]), key
    env.close()


def test_high_poly_rules_deny_success_and_punish_once():
    env = make("high_poly", reward_technique_penalty=3.0)
    steps = straight_cut(env, tilt_up_deg=5.0)  # too flat: a short tunnel, the blade angle out of band
    _, _, info = steps[-1]
    assert bool(info["technique_tunnel_too_short"][0]) and bool(info["technique_blade_angle"][0])
    assert not bool(info["success"][0]) and not bool(info["fail"][0])
    assert bool(info["incision_opened"][0]) and int(info["stage"][0]) == 1
    # Each flag is punished once, on the step that raises it: the other steps carry only the small terms.
    previous = torch.zeros(len(TECHNIQUE_FLAGS), dtype=torch.bool)
    for reward, _, inf in steps:
        now = torch.tensor([bool(inf[f"technique_{f}"][0]) for f in TECHNIQUE_FLAGS])
        assert not (previous & ~now).any()  # flags stay raised
        new = int((now & ~previous).sum())
        assert -0.05 - 3.0 * new <= reward <= DEFAULT_REWARD["reward_correct"] - 3.0 * new + 1e-6
        previous = now
    assert previous.sum() == 2
    env.close()


def test_a_tear_is_flagged_past_a_clinical_size_and_fails_only_when_gross():
    rules = TechniqueRules()
    blunt = TECHNIQUE_FLAGS.index("blunt_tear")
    area = torch.tensor([0.0, 0.2e-6, 0.3e-6, 0.6e-6])  # m^2: none, scattered (a trembling hand), a notch, gross
    clean = {k: v.expand(4) if torch.is_tensor(v) else v for k, v in _measurements().items()}
    flagged = rules.violations(**{**clean, "torn_area_m2": area})[:, blunt]
    assert not rules.violations(**clean).any()
    assert flagged.tolist() == [False, False, True, True]
    assert rules.gross_tear(area).tolist() == [False, False, False, True]
    assert "blunt_tear" not in rules.terminal_flags
    with pytest.raises(ValueError, match=r"gross_tear_area_mm2=-1 is not accepted; give a finite number >= 0"):
        TechniqueRules(gross_tear_area_mm2=-1)
    with pytest.raises(
        ValueError, match=r"gross_tear_area_mm2=0.1 is not accepted; give at least blunt_tear_area_mm2=0.25"
    ):
        TechniqueRules(gross_tear_area_mm2=0.1)


def test_terminal_flag_fails_the_episode():
    env = make("high_poly", technique_rules=dict(max_chamber_depth_mm=0.3))
    steps = straight_cut(env, tilt_up_deg=5.0, withdraw=False)
    _, terminated, info = steps[-1]
    assert terminated and bool(info["fail"][0]) and bool(info["technique_chamber_too_deep"][0])
    assert float(info["chamber_depth_mm"][0]) > 0.3
    env.close()


def test_normalized_dense_and_sparse_rewards():
    dense = [r for r, _, _ in straight_cut(make("high_poly"), tilt_up_deg=5.0)]
    env = make("high_poly", reward_mode="normalized_dense")
    normalized = [r for r, _, _ in straight_cut(env, tilt_up_deg=5.0)]
    scale = env.unwrapped.reward_scale
    assert scale == max(20.0, 20.0 + 2.0 * len(TECHNIQUE_FLAGS))
    np.testing.assert_allclose(np.array(normalized) * scale, dense, rtol=1e-5, atol=1e-6)
    assert all(-1.0 <= r <= 1.0 for r in normalized)
    sparse = [r for r, _, _ in straight_cut(make("low_poly", reward_mode="sparse"))]
    assert sparse[-1] == 1.0 and set(sparse[:-1]) == {0.0}


def _distance_to_go_mm(env) -> float:
    u = env.unwrapped
    return 1e3 * float(u._distance_to_go_m()[0])


def test_technique_reward_is_a_difference_of_potentials():
    """technique_dense: away from success and failure each step's reward is the time penalty plus the guide's
    potential difference, so an episode's shaping telescopes to the potential's start minus its end."""
    env = make("low_poly", reward_mode="technique_dense")
    env.reset(seed=4)
    env.action_space.seed(4)
    p = env.unwrapped.reward_params
    start = phi = _distance_to_go_mm(env)
    rewards = []
    for _ in range(30):  # random moves in the air: no success, no failure
        _, reward, terminated, _, info = env.step(env.action_space.sample())
        assert not terminated and not bool(info["fail"][0])
        now = _distance_to_go_mm(env)
        assert float(reward[0]) == pytest.approx(-p.time_penalty + p.guide_per_mm * (phi - now), abs=1e-5)
        rewards.append(float(reward[0]))
        phi = now
    assert sum(rewards) == pytest.approx(-30 * p.time_penalty + p.guide_per_mm * (start - phi), abs=1e-4)
    normalized = make("low_poly", reward_mode="normalized_technique_dense")
    normalized.reset(seed=4)
    normalized.action_space.seed(4)
    scale = normalized.unwrapped.reward_scale
    np.testing.assert_allclose(
        [float(normalized.step(normalized.action_space.sample())[1][0]) * scale for _ in range(30)], rewards, atol=1e-5
    )


def test_technique_reward_pays_the_textbook_path_and_not_the_paper_shaping():
    """Pushing along the blade from outside an entry inside the limbus brings the guide's distance to go down step
    by step, to success; the paper's cornea-cutting bonus is not paid in this mode."""
    env = make("low_poly", target_sector="right_2", reward_mode="technique_dense")
    steps = straight_cut(env)
    assert steps[-1][1] and bool(steps[-1][2]["success"][0])
    p = env.unwrapped.reward_params
    shaping = [r for r, _, _ in steps[:-1]]
    assert all(r > 0 for r in shaping)  # every step along the blade's axis is progress
    assert not any(r == pytest.approx(p.correct) for r in shaping)
    # On the guide's line (1 mm before its entry, the blade along it), a sideways push across the blade costs.
    axis = place_before_entry(env, inside_mm=0.75)
    before = _distance_to_go_mm(env)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    action = np.zeros(6, dtype=np.float32)
    action[:3] = side / np.abs(side).max()
    _, reward, _, _, _ = env.step(action)
    assert _distance_to_go_mm(env) > before + 0.1 and float(reward[0]) < -p.time_penalty


def test_technique_reward_guides_the_surgeon_to_zero_in_high_poly():
    """The reference surgeon's clean incision ends with the guide's distance to go at zero (the blade out of an
    opened wound), having collected positive shaping on the way."""
    from mani_skill_cataract.surgeons import ReferenceSurgeon

    env = make("high_poly", reward_mode="technique_dense")
    _, info = env.reset(seed=1)
    surgeon = ReferenceSurgeon(env)
    surgeon.reset(1, info)
    start, rewards = _distance_to_go_mm(env), []
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(surgeon.act())
        rewards.append(float(reward[0]))
        if terminated or truncated:
            break
    assert bool(info["success"][0])
    assert _distance_to_go_mm(env) == pytest.approx(0.0, abs=1e-6) and start > 5.0
    assert sum(rewards[:-1]) > 0


def test_the_opened_wound_is_observed_from_the_step_it_opens():
    """The incision's one bit of progress that the blade's pose does not show (at the deepest point the same pose
    goes on in or comes out) is in the state observation, and stays set while the blade withdraws."""
    from mani_skill_cataract.surgeons import ReferenceSurgeon

    env = make("high_poly", obs_mode="state_dict")
    obs, info = env.reset(seed=2)
    surgeon = ReferenceSurgeon(env)
    surgeon.reset(2, info)
    seen = []
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(surgeon.act())
        seen.append(float(obs["extra"]["incision_opened"][0, 0]))
        assert seen[-1] == float(info["incision_opened"][0])
        if terminated or truncated:
            break
    assert bool(info["success"][0]) and seen[0] == 0.0 and seen[-1] == 1.0
    first = seen.index(1.0)
    assert all(v == 1.0 for v in seen[first:]) and len(seen) - first > 5  # latched through the withdrawal


def test_target_sector_is_drawn_seeded_kept_in_state_and_observable():
    env = make("low_poly", target_sector=["right_1", "left_3"], observe_target=True)
    drawn = {}
    for seed in range(12):
        _, info = env.reset(seed=seed)
        drawn[seed] = int(info["target_sector"][0])
    assert set(drawn.values()) == {0, 5}
    _, info = env.reset(seed=3)
    assert int(info["target_sector"][0]) == drawn[3]  # seeded
    obs = env.unwrapped.get_obs()
    np.testing.assert_array_equal(env.unwrapped._get_obs_extra({})["target_sector"][0].numpy(), np.eye(6)[drawn[3]])
    assert obs.shape[-1] == make("low_poly").unwrapped.get_obs().shape[-1] + 6
    np.testing.assert_array_equal(obs[0, -6:].numpy(), np.eye(6)[drawn[3]])  # a flat state ends in the one-hot
    state = env.unwrapped.get_state()
    other = next(s for s, t in drawn.items() if t != drawn[3])
    env.reset(seed=other)
    env.unwrapped.set_state(state)
    assert int(env.unwrapped.evaluate()["target_sector"][0]) == drawn[3]
    fixed = make("low_poly", target_sector="Left 2")
    assert {int(fixed.reset(seed=s)[1]["target_sector"][0]) for s in range(4)} == {4}


def test_wound_measures_and_flags_survive_a_state_restore():
    env = make("high_poly")
    steps = straight_cut(env, tilt_up_deg=5.0, withdraw=False)
    saved, info = env.unwrapped.get_state_dict(), steps[-1][2]
    env.reset(seed=1)
    env.unwrapped.set_state_dict(saved)
    restored = env.unwrapped.evaluate()
    for key in (
        "tunnel_length_mm",
        "external_width_mm",
        "internal_width_mm",
        "chamber_depth_mm",
        "perforations",
        "incision_opened",
        "sector",
        *[f"technique_{f}" for f in TECHNIQUE_FLAGS],
    ):
        torch.testing.assert_close(restored[key], info[key], equal_nan=True, msg=key)


def test_bad_task_arguments_are_refused():
    with pytest.raises(ValueError, match="finite number"):
        make(reward_success=float("nan"))
    with pytest.raises(ValueError, match="right_1"):
        make(target_sector="north")
    with pytest.raises(ValueError, match="symmetric"):
        make(sector_layout="tilted")
    with pytest.raises(ValueError, match="accepted keys"):
        make(technique_rules=dict(tunnel=2))
    with pytest.raises(ValueError, match="CataractScene-v1"):
        make(voxel_size_m=None)
