"""The batched PPO's final check over backoff windows (training.ppo_run.final_check): the trained rule and its
flat start are scored at every window of the search's final check (training.search.window_check and
choose_finalist, the same routines); the deployed rule is the start unless the trained rule is better by
FINAL_CHECK_Z paired standard errors, at the window of least fitness, with the log Δ calibrated there."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("torchrl")
pytest.importorskip("tensordict")
pytest.importorskip("cma")

from cnet_env.experiments.references import ET_CS_WINDOWS_TAU  # noqa: E402
from cnet_env.policies.shaped import ShapedThreshold, knots_for_budget  # noqa: E402
from training.batched_ppo import start_vector  # noqa: E402
from training.ppo_run import final_check  # noqa: E402
from training.search import _fitness, population_scores  # noqa: E402
from training.train import train  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

SYSTEM = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100)
ROLLOUT = 8 * 16 * 2
# the check's core: 8 × 2 copies, 200 + 300 steps per window (small: what is tested is which rule is deployed)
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
    check = summary["final_check"]
    kept = check["kept"]
    checks = [c for c in check["records"] if c["which"] == kept]
    # the search's windows (τ = 3 steps: 0, 1, 2, 3, 6, 12 steps) and the training's own
    windows = sorted({round(w * 3) * 0.01 for w in ET_CS_WINDOWS_TAU} | {0.04})
    assert [c["backoff"] for c in checks] == pytest.approx(windows, abs=1e-12)
    assert [c["backoff"] for c in check["records"] if c["which"] != kept] == pytest.approx(windows, abs=1e-12)
    best = min(checks, key=lambda c: c["fitness"])
    rule = json.loads((run / "final" / "trigger.json").read_text())
    assert rule["backoff"] == best["backoff"] == summary["backoff"]
    assert rule["log_delta"] == best["log_delta"]  # not calibrated again (calibrate_decision False)
    # each record is the search's scoring of the pair [trained rule (its shape, its log Δ before the check as the
    # first guess), flat start] at that window, with the check's seed: recomputed here
    knots = tuple(rule["knots_tau"])
    pair = np.stack([summary["trained_vector"], start_vector(cfg.env, 0.5, knots)])
    assert pair[0, 0] == summary["trained_log_delta"]
    row = ("trained", "start").index(kept)
    np.testing.assert_array_equal(ShapedThreshold.from_json(rule).vector()[1:], pair[row, 1:])
    for record in (checks[0], best):
        scores = population_scores(cfg.env, pair, record["backoff"], copies=8 * 2, warmup_steps=200,
                                   measure_steps=300, seed=np.random.SeedSequence([cfg.seed, 4]),
                                   knots_tau=knots, target_load=0.5)
        fitness = _fitness(scores.cost, scores.load, 0.5, -summary["load_price"], cfg.search_penalty)
        assert (scores.cost[row], scores.log_delta[row], fitness[row]) == (record["cost"], record["log_delta"],
                                                                         record["fitness"])


def test_the_check_keeps_the_start_unless_the_trained_rule_is_clearly_better(tmp_path: Path):
    """The guard (training.search.choose_finalist, as the search's): a trained rule worse than the flat start (a
    threshold e^3 times higher after a lost packet) is not deployed, the start is, and with the roles swapped the
    better rule is kept, each at its own best window and calibrated log Δ (one seed: a deterministic outcome; the
    gap is some 7 paired standard errors on these 16 copies)."""
    cfg = tiny(tmp_path)
    knots = knots_for_budget(0.5)
    flat = start_vector(cfg.env, 0.5, knots)
    worse = flat.copy()
    worse[-2] = 3.0
    for trained, start, kept in ((worse, flat, "start"), (flat, worse, "trained")):
        learner = SimpleNamespace(vector=trained.copy, start=start, price=1.0, knots=knots)
        window, vector, check = final_check(cfg, learner)
        assert check["kept"] == kept
        pick = [r for r in check["records"] if r["which"] == kept]
        best = min(pick, key=lambda r: r["fitness"])
        assert window == best["backoff"] and vector[0] == best["log_delta"]
        np.testing.assert_array_equal(vector[1:], flat[1:])  # the flat rule's shape, whichever role it had
        other = [r for r in check["records"] if r["which"] != kept]
        assert min(r["fitness"] for r in other) - best["fitness"] > 2.0 * check["difference_stderr"]


def test_without_the_check_the_training_window_is_deployed(tmp_path: Path):
    cfg = tiny(tmp_path, ppo_backoff=0.04, ppo_backoff_check=False)
    summary = train(cfg)
    rule = json.loads((Path(cfg.output_dir) / "final" / "trigger.json").read_text())
    assert "final_check" not in summary and rule["backoff"] == summary["backoff"] == 0.04
