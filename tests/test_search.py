"""``training.train --algo search``: the run folder, resume by replay, the loaders, export (tiny budgets)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cma")
pytest.importorskip("stable_baselines3")

from cnet_env.evaluation import evaluate  # noqa: E402
from cnet_env.experiments.cli import DamagedFileError  # noqa: E402
from cnet_env.policies.shaped import ShapedThreshold  # noqa: E402
from training import models  # noqa: E402
from training.evaluate import evaluate_run, load_trained  # noqa: E402
from training.train import train  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

TINY = dict(n_agents=2, mac="aloha", target_load=0.5, population=4, copies_per_candidate=4, search_warmup_steps=50,
            search_measure_steps=300, eval_copies=16, eval_rel_stderr=0.05, eval_max_steps=5000, eval_after=False,
            progress_bar=False, seed=7)


def _run(folder: Path, **changes) -> dict:
    cfg = TrainConfig.from_flat(**{**TINY, "output_dir": str(folder), **changes})
    assert cfg.algo is None and cfg.method == "search"  # the default at a load budget
    return train(cfg)


@pytest.fixture(scope="module")
def resumed_pair(tmp_path_factory):
    """The same search run straight through 3 generations, and as 2 generations resumed to 3."""
    root = tmp_path_factory.mktemp("search")
    straight = _run(root / "straight", generations=3)
    _run(root / "split", generations=2)
    resumed = _run(root / "split", generations=3, resume=True)
    return root, straight, resumed


def test_a_search_run_folder_is_a_trained_trigger(resumed_pair):
    """config.json, the checkpoint, final/{trigger,progress,decision}.json; training.evaluate reads it (the rule,
    the generations, the agent-steps) and scores it with the evaluation every trigger gets."""
    root, straight, _ = resumed_pair
    run_dir = root / "straight"
    for name in ("config.json", "checkpoints/search.json", "final/trigger.json", "final/progress.json",
                 "final/decision.json", "summary.json"):
        assert (run_dir / name).is_file(), name
    assert straight["generations"] == 3 and straight["exit_status"] == 0
    run = load_trained(run_dir)
    assert run.trainer == "search" and run.iteration == 3 and run.num_timesteps == straight["num_timesteps"] > 0
    policy = run.policy(run.env_config, True)
    assert isinstance(policy, ShapedThreshold)
    record = evaluate_run(run_dir, n_copies=16, rel_stderr=0.05, max_steps=3000, seed=1)
    assert record["trainer"] == "search" and record["load"] > 0 and record["normalized_cost"] > 0
    # the record is evaluate()'s grid answer for the same rule and seed
    direct = evaluate(policy, run.env_config, n_copies=16, target_rel_stderr=0.05, max_steps=3000, seed=1)
    assert record["normalized_cost"] == direct.normalized_cost and direct.discretization_error == 0


def test_resume_replays_the_search_exactly(resumed_pair):
    """Two generations, then --resume to three: the same generations (candidates, fitness) and the same calibrated
    rule as three straight, since CMA-ES is rebuilt by replaying its recorded ask/tell."""
    root, straight, resumed = resumed_pair
    a = json.loads((root / "straight" / "checkpoints" / "search.json").read_text())
    b = json.loads((root / "split" / "checkpoints" / "search.json").read_text())
    assert [g["candidates"] for g in a["generations"]] == [g["candidates"] for g in b["generations"]]
    assert [g["fitness"] for g in a["generations"]] == [g["fitness"] for g in b["generations"]]
    assert (root / "straight" / "final" / "trigger.json").read_text() == \
        (root / "split" / "final" / "trigger.json").read_text()
    assert resumed["generations"] == 3 and straight["decision"] == resumed["decision"]


def test_a_tampered_checkpoint_is_refused(resumed_pair, tmp_path):
    """A recorded candidate that the replay does not reproduce names the file instead of searching on."""
    root, _, _ = resumed_pair
    folder = tmp_path / "copy"
    import shutil

    shutil.copytree(root / "split", folder)
    path = folder / "checkpoints" / "search.json"
    state = json.loads(path.read_text())
    state["generations"][1]["candidates"][2][0] += 0.5
    path.write_text(json.dumps(state))
    with pytest.raises(DamagedFileError, match="search.json"):
        _run(folder, generations=4, resume=True)


def test_a_search_exports_and_loads_as_a_shipped_trigger(resumed_pair, tmp_path):
    root, _, _ = resumed_pair
    target = models.export_run(root / "straight", "search_test", models_dir=tmp_path / "models")
    assert (target / "final" / "trigger.json").is_file() and not (target / "final" / "model.zip").exists()
    sums = (tmp_path / "models" / models.MANIFEST_FILE).read_text()
    assert "search_test/final/trigger.json" in sums
    rule = json.loads((target / "final" / "trigger.json").read_text())
    again = ShapedThreshold.from_json(rule)
    np.testing.assert_array_equal(again.vector(), load_trained(target).policy(None, True).vector())


def test_search_needs_a_load_budget():
    with pytest.raises(ValueError, match="target_load"):
        TrainConfig.from_flat(n_agents=2, algo="search")
    assert TrainConfig.from_flat(n_agents=2).method == "ppo"
    with pytest.raises(ValueError, match="population"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, population=1)
    with pytest.raises(ValueError, match="search_warmup_steps"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_warmup_steps=9)  # no room for the calibration
    with pytest.raises(ValueError, match="search_shards"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, population=4, search_shards=5)
    with pytest.raises(ValueError, match="search_backend"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_backend="slurm")
    with pytest.raises(ValueError, match="search_ray_address"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_ray_address="auto")
    with pytest.raises(ValueError, match="search_workers"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=0)
    assert TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=3).shards == 3  # one slice per worker
    assert TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=3, search_shards=2).shards == 2


def test_a_search_on_two_worker_processes_is_the_search_in_one_given_the_slices(tmp_path):
    """--search-workers 2 --search-shards 2 and --search-workers 1 --search-shards 2 write the same checkpoint and rule: where the
    slices run does not change the search."""
    one = _run(tmp_path / "one", generations=2, search_shards=2, search_workers=1)
    two = _run(tmp_path / "two", generations=2, search_shards=2, search_workers=2)
    assert one["exit_status"] == two["exit_status"] == 0
    states = [json.loads((tmp_path / name / "checkpoints" / "search.json").read_text()) for name in ("one", "two")]
    for a, b in zip(*(s["generations"] for s in states), strict=True):
        assert a["candidates"] == b["candidates"] and a["fitness"] == b["fitness"]
    rules = [json.loads((tmp_path / name / "final" / "trigger.json").read_text()) for name in ("one", "two")]
    assert rules[0] == rules[1]


def test_a_sweep_keeps_a_finished_search_and_resumes_a_short_one(resumed_pair, tmp_path):
    """training.sweep over load budgets: a finished search with its generations is not run again, one with fewer
    generations than asked is resumed to them (not refused as an occupied folder)."""
    import shutil

    from training.sweep import run_name, train_one

    root, _, _ = resumed_pair
    sweep_dir = tmp_path / "sweep"
    folder = sweep_dir / run_name(0.5, "target_load")
    shutil.copytree(root / "straight", folder)
    state = folder / "checkpoints" / "search.json"
    before = state.read_bytes()
    base = TrainConfig.from_flat(**{k: v for k, v in TINY.items() if k != "target_load"}, generations=3)
    assert train_one(base, 0.5, sweep_dir, "target_load") == folder
    assert state.read_bytes() == before  # kept as it was
    train_one(dataclasses.replace(base, generations=4), 0.5, sweep_dir, "target_load")
    assert len(json.loads(state.read_text())["generations"]) == 4
