"""The scripted reference surgeon: a successful incision in the target sector in every sector and stage, and each
bad-technique variant raising the env's flag or failure it is named for.

Every episode is a full run through ``env.step`` until the env ends it (``terminated | truncated``), judged by
the env's own ``info`` (``success``, ``in_target_sector``, ``fail``, ``technique_<flag>``). A 20-seeds-per-sector
sweep is ``python -m mani_skill_cataract.surgeons.reference``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import mani_skill_cataract  # noqa: F401
from mani_skill_cataract.anatomy import Tissue
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, SectorLayout
from mani_skill_cataract.surgeons import BAD_INCISIONS, ReferenceSurgeon, SurgeonParams, incision_checks, run_episode
from mani_skill_cataract.surgeons.reference import CONTROL_MODE, ENV_ID, incision_azimuth

STATE_ONLY = dict(obs_mode="state", render_backend="none", control_mode=CONTROL_MODE)


@pytest.fixture
def env_for(make_env):
    """``env_for(stage, **kwargs)``: the conftest's per-module env, state only, in the surgeon's control mode."""
    return lambda stage="high_poly", **kwargs: make_env(stage=stage, **STATE_ONLY, **kwargs)


def _assert_good(env, result):
    info = result["info"]
    checks = incision_checks(env, result)
    failed = [name for name, ok in checks.items() if not bool(ok.all())]
    measures = {
        k: [round(float(x), 3) for x in info[k]]
        for k in (
            "wound_phi_deg",
            "entry_inside_limbus_mm",
            "external_width_mm",
            "internal_width_mm",
            "tunnel_length_mm",
            "chamber_depth_mm",
            "perforations",
        )
    }
    flags = [k for k, v in info.items() if k.startswith("technique_") and bool(v.any())]
    assert not failed, f"criteria failed: {failed}; flags {flags}; fail {info['fail'].tolist()}; {measures}"
    # The env itself ended the episode, with success (not the time limit).
    assert bool(result["terminated"].all()) and not bool(result["truncated"].any())
    assert 0 < int(result["steps"].max()) < result["max_steps"]


# One seed per (stage, sector); the env draws the target (here: the one sector it is given) and the surgeon
# aims at it, reading it from the reset info.
CASES = [(stage, s) for stage in ("low_poly", "high_poly") for s in range(6)]


@pytest.mark.parametrize("stage,sector", CASES, ids=[f"{st}-{SECTOR_NAMES[s]}" for st, s in CASES])
def test_reference_incision_succeeds_in_the_target_sector(env_for, stage, sector):
    env = env_for(stage, target_sector=sector)
    seed = 1000 + 10 * sector + (stage == "high_poly")
    result = run_episode(env, seed, SurgeonParams(seed=seed))
    _assert_good(env, result)
    assert int(result["info"]["sector"][0]) == sector
    u = env.unwrapped
    if stage == "low_poly":
        # Lenient stage: success (and the episode's end) comes when the wound opens, the blade still in it.
        assert float(u.edge_to_eye_distance()[0]) < 0
        assert not bool(result["surgeon_done"][0])
    else:
        # Success needs the blade withdrawn and no technique flag raised.
        assert float(u.edge_to_eye_distance()[0]) > 0
        assert not any(bool(v[0]) for k, v in result["info"].items() if k.startswith("technique_"))


@pytest.mark.parametrize("width_mm", [2.2, 2.4])
def test_other_blades(env_for, width_mm):
    env = env_for("high_poly", blade_width_mm=width_mm, target_sector="left_2")
    result = run_episode(env, 7, SurgeonParams(seed=7))
    _assert_good(env, result)
    # The planner adapts the blade angle to the eye and the blade; the wound is this blade's width.
    assert 10 < math.degrees(float(result["plan"].blade_angle[0])) < 40
    assert abs(float(result["info"]["internal_width_mm"][0]) - width_mm) < 0.2


def test_params_sector_by_index_or_name_in_a_layout():
    # An explicit sector overrides the env's target; names and indices agree; the jitter stays in the sector.
    assert SurgeonParams.for_sector("left_1") == SurgeonParams.for_sector(3) == SurgeonParams(sector="Left 1")
    paper = SectorLayout.paper()
    for s in range(6):
        phi = incision_azimuth(
            SurgeonParams.for_sector(s, layout=paper),
            paper,
            torch.zeros(64, dtype=torch.int64),
            np.random.default_rng(s),
        )
        assert bool((paper.sector_of(phi) == s).all())
    with pytest.raises(ValueError):
        SurgeonParams.for_sector(6)


def test_the_surgeon_needs_the_delta_pose_control_mode():
    env = gym.make(ENV_ID, stage="low_poly", obs_mode="state", render_backend="none")  # pd_ee_delta_pos by default
    try:
        with pytest.raises(ValueError, match="pd_ee_delta_pose"):
            ReferenceSurgeon(env)
    finally:
        env.close()


def test_an_env_reset_alone_is_planned_again(env_for):
    """One CPU env reset mid-incision through a partial reset: the surgeon plans again and starts over."""
    env = env_for("high_poly", target_sector=1)
    env.reset(seed=0)
    surgeon = ReferenceSurgeon(env)
    env.step(surgeon.act())
    while surgeon.phase_names() == ["approach"]:
        env.step(surgeon.act())
    plans = []
    surgeon.reset = lambda *a, _reset=surgeon.reset, **k: plans.append(_reset(*a, **k)) or plans[-1]
    env.step(surgeon.act())
    assert not plans  # a step on: no new plan
    env.unwrapped.reset(options=dict(env_idx=torch.tensor([0])))
    action = surgeon.act()
    assert len(plans) == 1 and torch.isfinite(action).all() and surgeon.phase_names() == ["approach"]


def test_of_many_envs_those_reset_alone_are_planned_again_and_the_others_go_on(env_for):
    """Parallel envs auto-reset on their own (GPU); here the surgeon's bookkeeping on three rows: which envs began
    a new episode since the last act, and a replan of those rows that keeps the others' plan and phase."""
    env = env_for("high_poly")
    env.reset(seed=0)
    surgeon = ReferenceSurgeon(env)
    plan = surgeon.reset()
    surgeon._elapsed = torch.tensor([5, 0, 7])
    # After a step: env 0 one further; env 1 reset after an episode of one step; env 2 reset mid-episode.
    assert surgeon._restarted(torch.tensor([6, 0, 0])).tolist() == [False, True, True]
    assert surgeon._restarted(torch.tensor([5, 0, 7])).tolist() == [False, False, False]  # no step since: none
    rows3 = lambda x, shift=0.0: torch.stack([x[0] + shift] * 3) if x.is_floating_point() else torch.stack([x[0]] * 3)  # noqa: E731
    old = type(plan)(**{k: rows3(v) for k, v in vars(plan).items()})
    new = type(plan)(**{k: rows3(v, 1.0) for k, v in vars(plan).items()})

    def fake_reset(seed=None, info=None):
        surgeon.plan, surgeon.phase = new, torch.zeros(3, dtype=torch.int64)
        return new

    surgeon.plan, surgeon.phase, surgeon.reset = old, torch.tensor([2, 3, 2]), fake_reset
    surgeon._replan(torch.tensor([False, True, True]))
    assert surgeon.phase.tolist() == [2, 0, 0]  # the reset ones approach anew; env 0 goes on inserting
    assert torch.equal(surgeon.plan.entry[0], old.entry[0]) and torch.equal(surgeon.plan.entry[1:], new.entry[1:])
    assert torch.equal(surgeon.plan.rot[0], old.rot[0]) and torch.equal(surgeon.plan.path_clear, old.path_clear)


def _bad(env_for, name, stage="high_poly"):
    env = env_for(stage, target_sector=1)
    result = run_episode(env, 5, SurgeonParams(seed=5, **BAD_INCISIONS[name]))
    info = {k: (v[0].cpu() if torch.is_tensor(v) and v.dim() else v) for k, v in result["info"].items()}
    assert not bool(info["success"]), f"{name} succeeded"
    return info


def test_too_posterior_cuts_limbus(env_for):
    info = _bad(env_for, "too_posterior")
    # The limbus is cut (entry_too_posterior); where the edges reach sclera or vessels, that is a failure too.
    wrong = [Tissue.SCLERA, Tissue.VEIN, Tissue.ARTERY]
    assert bool(info["technique_entry_too_posterior"]) or bool(info["fail"])
    if int(info["tissue_cut"][wrong].sum() + info["tissue_torn"][wrong].sum()) > 0:
        assert bool(info["fail"])


def test_too_posterior_fails_in_the_low_poly_stage(env_for):
    info = _bad(env_for, "too_posterior", "low_poly")
    assert bool(info["fail"])  # there the limbus is wrong tissue
    assert not any(bool(v) for k, v in info.items() if k.startswith("technique_"))  # lenient: no flags


def test_too_central_enters_the_optical_zone(env_for):
    info = _bad(env_for, "too_central")
    assert bool(info["technique_entry_too_central"])
    assert float(info["entry_inside_limbus_mm"]) > 1.5


def test_too_flat_gives_a_short_tunnel_at_a_shallow_angle(env_for):
    info = _bad(env_for, "too_flat")
    assert bool(info["technique_tunnel_too_short"]) and bool(info["technique_blade_angle"])


def test_too_deep_goes_far_into_the_chamber(env_for):
    info = _bad(env_for, "too_deep")
    assert bool(info["technique_chamber_too_deep"]) and bool(info["fail"])
    assert float(info["chamber_depth_mm"]) > 1.5


def test_tilted_withdrawal_widens_the_external_wound(env_for):
    info = _bad(env_for, "tilted_withdrawal")
    assert bool(info["technique_wound_too_wide"])
    assert float(info["external_width_mm"]) > 2.75 + 0.3


def test_blunt_push_tears_and_cuts_nothing(env_for):
    info = _bad(env_for, "blunt_push")
    assert bool(info["technique_blunt_tear"]) and bool(info["fail"])  # a gross tear: the episode fails
    assert int(info["tissue_torn"].sum()) > 0 and int(info["tissue_cut"].sum()) == 0
    assert float(info["tissue_torn_area_mm2"]) > 0.5


def test_twisting_the_blade_in_the_tunnel_tears_and_does_not_succeed(env_for):
    info = _bad(env_for, "twisted_in_tunnel")
    assert int(info["tissue_torn"].sum()) > 0


# ------------------------------------------------------------------------------------------------- a real hand
def test_a_trembling_hand_completes_the_high_poly_incision(env_for):
    """40 um and 0.4 deg of tremor per axis while the edge is in the eye, a hand's: the tissue deforms around the
    trembling blade instead of tearing (`benchmarks/robustness.py` measures the rate over many seeds)."""
    env = env_for("high_poly", target_sector=1)
    outcomes = []
    for seed in range(4):
        params = SurgeonParams(seed=seed, tremor_m=40e-6, tremor_rad=math.radians(0.4))
        info = run_episode(env, seed, params)["info"]
        outcomes.append((bool(info["success"]), float(info["tissue_torn_area_mm2"])))
    assert sum(ok for ok, _ in outcomes) >= 3, outcomes
    assert all(area < 0.5 for _, area in outcomes), outcomes  # no gross tear


def test_the_surgeon_follows_its_plan_through_noise_in_every_phase(env_for):
    """Closed loop: a tremor in the approach and descent too only slows it (it used to wait for an exact arrival)."""
    env = env_for("high_poly", target_sector=4)
    params = SurgeonParams(seed=1, tremor_m=10e-6, tremor_rad=math.radians(0.1), tremor_everywhere=True)
    _assert_good(env, run_episode(env, 1, params))


@pytest.mark.parametrize("voxel_mm", [0.1, 0.05, 0.02])
def test_the_same_hand_gives_the_same_outcome_at_every_voxel_size(env_for, voxel_mm):
    """One trembling hand (the same seeded tremor) and one blunt push, on tissue of three resolutions."""
    env = env_for("high_poly", target_sector=1, voxel_size_m=voxel_mm * 1e-3)
    steady = SurgeonParams(seed=1, tremor_m=40e-6, tremor_rad=math.radians(0.4))
    info = run_episode(env, 1, steady)["info"]
    assert bool(info["success"]) and float(info["tissue_torn_area_mm2"]) < 0.25
    push = run_episode(env, 0, SurgeonParams(seed=0, **BAD_INCISIONS["blunt_push"]))["info"]
    assert bool(push["fail"]) and float(push["tissue_torn_area_mm2"]) > 0.5 and int(push["tissue_cut"].sum()) == 0
