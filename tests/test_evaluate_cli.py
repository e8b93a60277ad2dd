"""python -m mani_skill_cataract.evaluate: checkpoints of both baselines -> every table and figure; bad input."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from mani_skill_cataract.evaluate.__main__ import main as evaluate
from mani_skill_cataract.evaluate.tables import FILES

BASELINES = Path(__file__).resolve().parents[1] / "baselines"
sys.path.insert(0, str(BASELINES))
import gail  # noqa: E402  (imports baselines/ppo.py as ppo)

TINY = ["--num-envs", "1", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "1"]
TINY += ["--max-episode-steps", "16", "--total-timesteps", "32", "--eval-freq", "32"]
TINY += ["--num-eval-episodes", "1", "--final-eval-episodes", "1"]


@pytest.fixture(scope="module")
def runs(surgeon_set, tmp_path_factory):
    """A PPO run and two GAIL agents adapted to right_2, all tiny, in high poly."""
    folder = tmp_path_factory.mktemp("eval_runs")
    common = TINY + ["--runs-dir", str(folder)]
    ppo_run = gail.ppo.main(common + ["--env-id", "CataractIncisionHighPoly-v1"]).run_dir
    adapted = [
        gail.main(common + ["--demos", str(surgeon_set), "--agent", agent, "--seed", str(seed)]).run_dir
        for agent, seed in (("NonAdapt", 1), ("PurelyAdapt", 1))
    ]
    return ppo_run, adapted


def test_the_report_has_every_table_and_figure(runs, tmp_path, capsys):
    ppo_run, adapted = runs
    out = tmp_path / "eval"
    evaluate([str(ppo_run), *map(str, adapted)], episodes=1, surgeons=["right_2", "left_2"], out=out)
    for name in (*FILES, "quality.md", "reasons.md", "adssr.png", "learning.png", "episodes.json"):
        assert (out / name).stat().st_size > 0, name
    assert {p.name for p in out.glob("wounds_*.png")} == {"wounds_right_2.png", "wounds_left_2.png"}
    saved = json.loads((out / "episodes.json").read_text())
    assert set(saved["results"]) == {"PPO", "NonAdapt", "PurelyAdapt"} and saved["stage"] == "high_poly"
    assert set(saved["results"]["PPO"]) == {"right_2", "left_2"}  # a generic agent, measured against each surgeon
    assert set(saved["results"]["NonAdapt"]) == {"right_2"}
    records = saved["results"]["NonAdapt"]["right_2"]["1"]
    assert len(records) == 6 and {"sector", "flags", "success", "tunnel_length_mm"} <= set(records[0])
    table = (out / "adssr.md").read_text()
    assert "Right 2 (Middle)" in table and "PurelyAdapt" in table and "±" in table
    assert "tunnel_length_mm" in (out / "quality.md").read_text()
    # The same report from the saved episodes, without envs.
    again = tmp_path / "again"
    evaluate(from_episodes=out / "episodes.json", out=again)
    assert (again / "adssr.md").read_text() == table
    assert "wrote" in capsys.readouterr().out


def test_bad_evaluations_are_refused(runs, tmp_path):
    ppo_run, _ = runs
    with pytest.raises(SystemExit, match="no checkpoint"):
        evaluate([str(tmp_path / "nothing")], out=tmp_path / "e")
    with pytest.raises(SystemExit, match="--surgeons: .*'dr_who'"):
        evaluate([str(ppo_run)], surgeons=["dr_who"], out=tmp_path / "e")
    with pytest.raises(SystemExit, match="--episodes 0 is not accepted"):
        evaluate([str(ppo_run)], episodes=0, out=tmp_path / "e")
    with pytest.raises(SystemExit, match="give run folders or checkpoints"):
        evaluate([], out=tmp_path / "e")
    with pytest.raises(SystemExit, match="--baselines .*: no ppo.py there"):
        evaluate([str(ppo_run)], baselines=tmp_path, out=tmp_path / "e")
    with pytest.raises(SystemExit, match="a second PPO run for right_2 with seed 1"):
        evaluate([str(ppo_run), str(ppo_run)], episodes=1, surgeons=["right_2"], out=tmp_path / "e")
    assert not (tmp_path / "e").exists()  # nothing written before the input was checked
