"""``training.plane --against``: each run beside the searched rule of its point (N, channel, L), both evaluated with
one seed, the unpaired z and the paired difference, the walls from the summaries; the goal line counts the points."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest

pytest.importorskip("torchrl")
pytest.importorskip("tensordict")
pytest.importorskip("cma")

from training.plane import against_goal, against_rows, main, searched_rule_dir  # noqa: E402
from training.train import train  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

# a tiny --algo ppo run (3 rollouts, no calibration, no final check) and evaluations of 4 copies × 500 steps
EVALUATION = (4, 0.5, 500)


@pytest.fixture(scope="module")
def run_and_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("against")
    cfg = TrainConfig.from_flat(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100, algo="ppo",
                                ppo_copies=8, ppo_steps=16, ppo_epochs=2, ppo_minibatch=256,
                                total_timesteps=3 * 8 * 16 * 2, target_load=0.5, ppo_price=1.0, progress_bar=False,
                                eval_after=False, calibrate_decision=False, ppo_backoff_check=False, torch_threads=1,
                                output_dir=str(root / "sweep" / "load_0.5"))
    train(cfg)
    run = Path(cfg.output_dir)
    # the "searched rule" of the point is the run itself, copied where --against looks for it
    models = root / "models"
    shutil.copytree(run, searched_rule_dir(models, {"n_agents": 2, "mac": "aloha"}, 0.5))
    return run, models


def test_a_run_against_itself_is_level_paired_and_unpaired(run_and_models):
    run, models = run_and_models
    (row,) = against_rows([run.parent], models, seed=3, paired=True, evaluation=EVALUATION)  # a sweep folder
    assert (row["n_agents"], row["target_load"], row["run_dir"]) == (2, 0.5, str(run))
    # the same rule with the same seed: the same evaluation, to the bit
    assert row["rl_cost"] == row["searched_cost"] and row["rl_stderr"] == row["searched_stderr"] > 0
    assert row["z"] == 0.0 and row["paired_difference"] == 0.0
    assert row["rl_train_wall_s"] == row["search_wall_s"] > 0
    assert "within 1 combined standard error of the searched rule or below at 1/1 points" in against_goal([row])
    # the goal: 8 points within 1 combined standard error or below, none above by more than 3, no longer walls
    assert "goal not met" in against_goal([row] * 7) and "goal met" in against_goal([row] * 8)
    assert "goal not met" in against_goal([row] * 11 + [{**row, "z": 3.5}])
    assert "goal not met" in against_goal([row] * 11 + [{**row, "rl_train_wall_s": row["search_wall_s"] + 1}])


def test_the_command_writes_the_table_and_reuses_its_cache(run_and_models, tmp_path: Path, capsys, monkeypatch):
    import training.plane as plane

    run, models = run_and_models
    out = tmp_path / "plane.csv"
    argv = [str(run), "--against", str(models), "--seed", "3", "--no-paired", "--cache-dir", str(tmp_path / "c"),
            "--csv", str(out), "--eval-copies", "4", "--eval-rel-stderr", "0.5", "--eval-max-steps", "500"]
    rows = main(argv)
    with open(out) as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == 1 and float(table[0]["z"]) == rows[0]["z"] == 0.0 and "z_paired" not in table[0]
    printed = capsys.readouterr().out
    assert "| 2 | 0.5 |" in printed and "goal not met" in printed  # 1 point: fewer than the 8 the goal asks
    # a second run reads the saved row: nothing is evaluated again
    monkeypatch.setattr(plane, "compare_against", lambda task: pytest.fail("evaluated again"))
    assert main(argv) == rows


def test_a_point_without_a_searched_rule_is_a_one_line_error(run_and_models, tmp_path: Path, capsys):
    run, _ = run_and_models
    with pytest.raises(SystemExit) as stop:
        main([str(run), "--against", str(tmp_path)])
    assert stop.value.code != 0 and "no searched rule at its point" in capsys.readouterr().err


def test_an_unfinished_run_is_left_out_by_name(run_and_models, tmp_path: Path, capsys):
    run, models = run_and_models
    sweep = tmp_path / "sweep"
    shutil.copytree(run, sweep / "load_0.5")
    (sweep / "load_0.6").mkdir()
    shutil.copy(run / "config.json", sweep / "load_0.6" / "config.json")  # started, not finished: no summary.json
    rows = against_rows([sweep], models, seed=3, paired=False, evaluation=EVALUATION)
    assert [r["run_dir"] for r in rows] == [str(sweep / "load_0.5")]
    assert f"{sweep / 'load_0.6'}: left out, not finished" in capsys.readouterr().err
