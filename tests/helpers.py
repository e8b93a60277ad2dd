"""Helpers the test modules share (a test module imports none of the others)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import torch

BASELINES = Path(__file__).resolve().parents[1] / "baselines"

TILT = 0.44  # rad: the blade's plane about 25 deg from the iris plane
INTO = np.array([-math.cos(TILT), 0.0, -math.sin(TILT), 0.0, 0.0, 0.0], dtype=np.float32)  # along the blade


def start_at_temporal_limbus(env) -> None:
    """Tip 0.3 mm outside the limbus, over the cornea's edge, blade pointing at the axis and tilted."""
    u = env.unwrapped
    g = u.eye.geometry
    x = float(g.r_l[0]) + 0.3e-3
    z = float(g.z_ca[0] + torch.sqrt(g.R_a**2 - (g.r_l[0] - 0.5e-3) ** 2)) + 0.3e-3
    u.agent.robot.set_qpos(torch.tensor([[x, 0.0, z, math.pi, TILT, 0.0]]))


def load_baseline(name: str):
    """``baselines/<name>.py`` as the module ``name`` (the baselines are scripts, not a package)."""
    if name in sys.modules:  # gail.py and study.py import ppo themselves: one copy of each
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BASELINES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve the module's annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def assert_finite_losses(result) -> None:
    """Every PPO iteration of a run (baselines/ppo.py's ``RunResult``) logged finite losses."""
    assert result.losses
    for row in result.losses:
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl"):
            assert math.isfinite(row[key]), (key, row)


def assert_round_trip(result) -> None:
    """The saved policy loads back with the very weights and statistics the run ended with (on any device)."""
    loaded = load_baseline("ppo").load_agent(result.run_dir / "final.pt")
    trained = result.agent.state_dict()
    assert loaded.state_dict().keys() == trained.keys()
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, trained[key].cpu()), key
    assert float(loaded.state_norm.count) > 1  # the state statistics were updated and saved
