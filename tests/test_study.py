"""baselines/study.py: the whole study at a tiny budget writes its report, goes on after an interruption, reports
from checkpoints without training, and refuses bad input before anything runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "baselines"))
import study  # noqa: E402


def tiny(out: Path, demos_dir: Path, **overrides) -> "study.Args":
    return study.Args(
        **dict(
            out=out,
            demos_dir=demos_dir,
            pretrain_sets=("right_2",),
            surgeons=("right_2",),
            agents=("NonAdapt", "PurelyAdapt"),
            pretrain_steps=32,
            adapt_steps=32,
            eval_episodes=1,
            num_envs=1,
            num_steps=32,
            max_episode_steps=16,
            bc_steps=20,
        )
        | overrides
    )


def test_a_tiny_study_reports_resumes_and_reports_from_checkpoints(surgeon_set, tmp_path):
    demos_dir = Path(surgeon_set).parent  # the recorded right_2-high_poly.h5
    out = tmp_path / "study"
    readme = study.study(tiny(out, demos_dir))
    report = out / "report"
    for name in ("adssr.md", "adssr.csv", "adssr.json", "scr.md", "scr.csv", "scr.json", "reasons.md"):
        assert (report / name).is_file(), name
    assert (report / "adssr.png").is_file() and (report / "wounds_right_2.png").is_file()
    text = readme.read_text()
    assert "Surgery Completion Rate" in text and "surgeons right_2" in text and "![adssr.png](adssr.png)" in text
    results = json.loads((report / "episodes.json").read_text())["results"]
    assert set(results) == {"Conditioned", "NonAdapt", "PurelyAdapt"}
    # the conditioned agent is told the surgeon's sector: its episodes all have that target
    assert {r["target_sector"] for r in results["Conditioned"]["right_2"]["1"]} == {1}
    assert len(results["NonAdapt"]["right_2"]["1"]) == 6  # one per target sector
    # the pre-training started half its episodes along the cloned surgeon's recorded incisions
    pretrain_args = json.loads((out / "pretrain" / "seed_1" / "final_eval.json").read_text())["args"]
    assert pretrain_args["demo_starts"] == [str(demos_dir / "right_2-high_poly.h5")]

    # An interruption: the last adaptation lost its final checkpoint but kept an earlier one.
    kept = out / "adapt" / "right_2" / "NonAdapt" / "seed_1" / "final.pt"
    interrupted = out / "adapt" / "right_2" / "PurelyAdapt" / "seed_1"
    assert sorted(p.name for p in interrupted.glob("ckpt_*.pt")) == ["ckpt_32.pt"]
    (interrupted / "final.pt").unlink()
    before = kept.stat().st_mtime_ns
    study.study(tiny(out, demos_dir))
    assert kept.stat().st_mtime_ns == before  # done runs are not trained again
    assert (interrupted / "final.pt").is_file()
    resumed = json.loads((interrupted / "final_eval.json").read_text())
    assert resumed["global_step"] == 32  # resumed at its checkpoint's step, not from scratch

    bundled = tmp_path / "bundled"
    study.study(tiny(out, demos_dir, bundle=bundled))  # nothing left to train: evaluates, then bundles
    small = bundled / "adapt" / "right_2" / "PurelyAdapt" / "seed_1" / "final.pt"
    assert small.stat().st_size < 0.5 * (interrupted / "final.pt").stat().st_size  # no optimizer, no discriminator
    # Adapting from a given pre-trained agent: no pre-training of its own, the agent evaluated as Conditioned.
    given = tmp_path / "given"
    study.study(tiny(given, demos_dir, agents=("NonAdapt",), pretrained=(out / "pretrain" / "seed_1",)))
    assert not (given / "pretrain").exists()
    adapted = json.loads((given / "adapt" / "right_2" / "NonAdapt" / "seed_1" / "final_eval.json").read_text())
    assert adapted["args"]["checkpoint"] == str(out / "pretrain" / "seed_1" / "final.pt")
    assert "given (--pretrained" in (given / "report" / "README.md").read_text()
    conditioned = json.loads((given / "report" / "episodes.json").read_text())["results"]["Conditioned"]
    assert conditioned == json.loads((report / "episodes.json").read_text())["results"]["Conditioned"]
    untold = tmp_path / "untold.pt"  # a pre-trained agent not told the target cannot pick one
    saved = torch.load(out / "pretrain" / "seed_1" / "final.pt", weights_only=True)
    saved["args"]["observe_target"] = False
    torch.save(saved, untold)
    with pytest.raises(ValueError, match=r"observe_target False\); give a CataractIncisionHighPoly-v1 run told"):
        study.study(tiny(tmp_path / "untold", demos_dir, pretrained=(untold,)))
    again = tmp_path / "from_checkpoints"
    study.study(tiny(again, tmp_path / "nowhere", from_checkpoints=bundled))
    assert (again / "report" / "README.md").is_file() and not (again / "demos").exists()
    records = json.loads((again / "report" / "episodes.json").read_text())["results"]
    assert records == json.loads((report / "episodes.json").read_text())["results"]  # the same agents, same seeds


@pytest.mark.parametrize(
    "overrides, error, match",
    [
        (dict(surgeons=("novice",)), ValueError, "--surgeons 'novice': one-sector surgeons only"),
        (dict(agents=("Adaptive",)), ValueError, r"--agents \['Adaptive'\] are not accepted; give some of NonAdapt"),
        (dict(pretrain_sets=("nobody",)), ValueError, r"--pretrain-sets \['nobody'\]: give some of"),
        (dict(adapt_steps=0), ValueError, "--adapt-steps 0 is not accepted: give at least 1"),
        (dict(seeds=()), ValueError, "--seeds is empty"),
        (dict(pretrained=(Path("a"), Path("b"))), ValueError, r"--pretrained: 2 agent\(s\) for seeds \(1,\): give one"),
        (dict(pretrained=(Path("nowhere"),)), SystemExit, "nowhere: no checkpoint"),
    ],
)
def test_bad_studies_are_refused_before_anything_runs(tmp_path, overrides, error, match):
    with pytest.raises(error, match=match):
        study.study(tiny(tmp_path / "study", tmp_path, **overrides))
    assert not (tmp_path / "study").exists()


def test_missing_demonstrations_or_checkpoints_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="right_2-high_poly.h5: no recorded set of surgeon 'right_2'"):
        study.study(tiny(tmp_path / "study", tmp_path))
    with pytest.raises(FileNotFoundError, match="--from-checkpoints .*: no final.pt in .*pretrain/seed_1"):
        study.study(tiny(tmp_path / "again", tmp_path, from_checkpoints=tmp_path / "study"))


def test_the_bundled_agents_fit_todays_task():
    # checkpoints/study (python baselines/study.py --bundle checkpoints/study): every agent of the laptop budget,
    # loadable, of the env's current state size; a change to the observation must remake them.
    import gymnasium as gym

    from mani_skill_cataract.evaluate.__main__ import describe

    root = Path(__file__).resolve().parents[1] / "checkpoints" / "study"
    ppo = study.ppo
    runs = [root / "pretrain" / "seed_1"] + [
        root / "adapt" / s / a / "seed_1" for s in study.LAPTOP.surgeons for a in study.AGENTS
    ]
    env = gym.make(ppo.qualified(study.ENV_ID), **ppo.env_kwargs(ppo.Args(observe_target=True)))
    state_dim = env.reset(seed=0)[0].shape[-1]
    env.close()
    for run in runs:
        name, own, seed, stage, _ = describe(ppo, run / "final.pt", list(study.LAPTOP.surgeons))
        assert stage == "high_poly" and seed == 1
        assert name == ("Conditioned" if "pretrain" in run.parts else run.parts[-2])
        agent = ppo.load_agent(run / "final.pt")
        assert agent.config["state_dim"] == state_dim and agent.config["action_dim"] == 6
