"""The batched PPO's final check over backoff windows (training.ppo_run.final_check): the trained rule is scored at
every window of the search's final check (training.search.window_check, the same routine) and the deployed rule
has the window of least fitness, with the log Δ calibrated there."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torchrl")
pytest.importorskip("tensordict")
pytest.importorskip("cma")

from cnet_env.experiments.references import ET_CS_WINDOWS_TAU  # noqa: E402
from cnet_env.policies.shaped import ShapedThreshold  # noqa: E402
from training.search import _fitness, population_scores  # noqa: E402
from training.train import train  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

SYSTEM = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100)
ROLLOUT = 8 * 16 * 2
# the check's core: 4 × 2 copies, 200 + 300 steps per window (small: what is tested is which rule is deployed)
CHECK = dict(copies_per_candidate=2, search_warmup_steps=200, search_measure_steps=300)


def tiny(tmp_path: Path, **overrides) -> TrainConfig:
    base = dict(**SYSTEM, algo="ppo", ppo_copies=8, ppo_steps=16, ppo_epochs=2, ppo_minibatch=256,
                total_timesteps=2 * ROLLOUT, target_load=0.5, ppo_price=1.0, progress_bar=False, eval_after=False,
                calibrate_decision=False, torch_threads=1, output_dir=str(tmp_path / "run"), **CHECK)
    return TrainConfig.from_flat(**{**base, **overrides})


def test_the_deployed_rule_has_the_window_of_least_fitness(tmp_path: Path):
    cfg = tiny(tmp_path, ppo_backoff=0.04)
    summary = train(cfg)
    run = Path(cfg.output_dir)
    checks = summary["final_check"]
    # the search's windows (τ = 3 steps: 0, 1, 2, 3, 6, 12 steps) and the training's own
    windows = sorted({round(w * 3) * 0.01 for w in ET_CS_WINDOWS_TAU} | {0.04})
    assert [c["backoff"] for c in checks] == pytest.approx(windows, abs=1e-12)
    best = min(checks, key=lambda c: c["fitness"])
    rule = json.loads((run / "final" / "trigger.json").read_text())
    assert rule["backoff"] == best["backoff"] == summary["backoff"]
    assert rule["log_delta"] == best["log_delta"]  # not calibrated again (calibrate_decision False)
    # each record is the search's scoring of the trained rule (its shape, its log Δ before the check as the first
    # guess) at that window, with the check's seed: recomputed here
    trained = ShapedThreshold.from_json(rule).vector()[None, :]
    trained[0, 0] = summary["trained_log_delta"]
    for record in (checks[0], best):
        scores = population_scores(cfg.env, trained, record["backoff"], copies=4 * 2, warmup_steps=200,
                                   measure_steps=300, seed=np.random.SeedSequence([cfg.seed, 4]),
                                   knots_tau=tuple(rule["knots_tau"]), target_load=0.5)
        fitness = _fitness(scores.cost, scores.load, 0.5, -summary["load_price"], cfg.search_penalty)
        assert (scores.cost[0], scores.log_delta[0], fitness[0]) == (record["cost"], record["log_delta"],
                                                                     record["fitness"])


def test_without_the_check_the_training_window_is_deployed(tmp_path: Path):
    cfg = tiny(tmp_path, ppo_backoff=0.04, ppo_backoff_check=False)
    summary = train(cfg)
    rule = json.loads((Path(cfg.output_dir) / "final" / "trigger.json").read_text())
    assert "final_check" not in summary and rule["backoff"] == summary["backoff"] == 0.04
