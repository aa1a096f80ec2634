"""The batched PPO of ``training.train --algo ppo`` (training.batched_ppo, training.ppo_run): the relaxed rule's
rollout and its torch actor agree, a tiny run goes end to end, resumes, stops on SIGINT with 130, loads in
training.evaluate, and bad arguments are refused; SB3's PPO stays available as sb3_ppo."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torchrl")
pytest.importorskip("tensordict")
pytest.importorskip("cma")

import torch  # noqa: E402

from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from training.batched_ppo import ACTOR_KEYS, BatchedPPO, LearnerOptions  # noqa: E402
from training.train import main, train  # noqa: E402
from training.train_config import TrainConfig, read_run_config  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SYSTEM = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100)
OPTIONS = LearnerOptions(copies=8, steps=16, epochs=2, minibatch=256)
# copies × steps × agents of the tiny run's rollout
ROLLOUT = 8 * 16 * 2


def tiny(tmp_path: Path, **overrides) -> TrainConfig:
    base = dict(**SYSTEM, algo="ppo", ppo_copies=8, ppo_steps=16, ppo_epochs=2, ppo_minibatch=256,
                total_timesteps=3 * ROLLOUT, checkpoint_every=ROLLOUT, target_load=0.5, ppo_price=1.0,
                progress_bar=False, eval_after=False, eval_copies=4, eval_max_steps=500, torch_threads=1,
                ppo_backoff_check=False,
                output_dir=str(tmp_path / "run"))
    return TrainConfig.from_flat(**{**base, **overrides})


def test_the_torch_actor_gives_the_rollouts_probabilities():
    """The loss recomputes each decision's probability from the recorded inputs: it must be the one the rollout drew
    with (to float64 rounding), or PPO's ratio would not start at 1."""
    config = ConsensusConfig(**SYSTEM)
    learner = BatchedPPO(config, OPTIONS, 0.5, 3, 10, price=1.0)
    with torch.no_grad():
        learner.actor.vector[1:] = torch.linspace(-0.3, 0.3, learner.actor.vector.numel() - 1, dtype=torch.float64)
    learner.policy.set_vector(learner.vector())
    batch = learner.rollout()
    rows = {key: torch.from_numpy(np.ascontiguousarray(batch[key])) for key in ACTOR_KEYS}
    with torch.no_grad():
        prob = torch.sigmoid(learner.actor(**rows)).numpy()
    np.testing.assert_allclose(prob, batch["prob"], rtol=1e-12, atol=1e-15)
    assert batch["fired"].any() and not batch["fired"].all()


def test_the_relaxation_cools_to_the_deployed_rule():
    """As T → 0 the relaxed rule's firing probability is the deterministic rule's: 1 where |e| >= Δ, else the
    Brownian bridge's exit probability that ShapedThreshold draws against (the same series, to rounding)."""
    from cnet_env.policies import bridge_exit_prob_small_step
    from training.batched_ppo import relaxed_logit

    rng = np.random.default_rng(5)
    dt, size = 0.01, 4000
    vector = torch.tensor([np.log(0.8), 0.1, -0.2, 0.0, 0.3, -0.1], dtype=torch.float64)  # 3 knots
    e = rng.normal(scale=0.6, size=size)
    e_start = e - rng.normal(scale=np.sqrt(dt), size=size)
    index = rng.integers(0, 2, size=size)
    weight = rng.random(size)
    lost = (rng.random(size) < 0.3).astype(np.float64)
    tensors = [torch.from_numpy(x) for x in (e, e_start, np.zeros(size), index, weight, lost)]
    prob = torch.sigmoid(relaxed_logit(vector, 1e-9, dt, *tensors)).numpy()
    shape = vector[1:-2].numpy()
    delta = np.exp(vector[0].item() + shape[index] * (1 - weight) + shape[index + 1] * weight
                   + vector[-2].item() * lost)
    expected = bridge_exit_prob_small_step(e_start, e, delta, dt)  # 1 outside (−Δ, Δ)
    np.testing.assert_allclose(prob, expected, rtol=1e-9, atol=1e-12)
    assert (prob == 1).sum() > 100 and ((prob > 1e-6) & (prob < 1)).sum() > 10


def test_the_load_follows_the_budget():
    """log Δ follows the load error after every rollout: after 20 rollouts the relaxed rule's load is near the
    budget (a rollout's load, about 85 starts, has a standard error of about 0.055; the mean of the last 10 about
    0.02: the bound is 4 of those)."""
    config = ConsensusConfig(**SYSTEM)
    learner = BatchedPPO(config, LearnerOptions(copies=16, steps=32, epochs=1, minibatch=4096, price=1.0), 0.5, 0,
                         20)
    loads = [learner.iterate()["load"] for _ in range(20)]
    assert abs(np.mean(loads[-10:]) - 0.5) < 0.08


def test_a_tiny_run_end_to_end_loads_in_evaluate(tmp_path: Path):
    from training.evaluate import evaluate_run
    from training.ppo_run import LoadedPPORun, ppo_checkpoint
    from training.run_kinds import load_trained

    cfg = tiny(tmp_path, calibrate_decision=False)
    summary = train(cfg)
    run = Path(cfg.output_dir)
    assert summary["exit_status"] == 0 and summary["num_timesteps"] == 3 * ROLLOUT and summary["iterations"] == 3
    for name in ("config.json", "summary.json", "final/trigger.json", "final/progress.json"):
        assert (run / name).is_file(), name
    assert ppo_checkpoint(run) is not None
    assert read_run_config(run).method == "ppo"
    loaded = load_trained(run)
    assert isinstance(loaded, LoadedPPORun) and loaded.trainer == "ppo" and loaded.iteration == 3
    record = evaluate_run(run, n_copies=4, rel_stderr=0.5, max_steps=500, seed=1)
    assert record["trainer"] == "ppo" and record["features"] == "shaped_threshold" and record["load"] > 0
    # training.models exports it as a rule (plain JSON, no network) and loads it back as the same rule
    from cnet_env.policies.shaped import ShapedThreshold
    from training.models import export_run, load_trigger

    exported = export_run(run, "tiny_ppo", models_dir=tmp_path / "models")
    assert (exported / "final" / "trigger.json").is_file() and not (exported / "final" / "model.zip").exists()
    policy, config = load_trigger(exported)
    assert isinstance(policy, ShapedThreshold) and config == cfg.env
    assert policy.to_json() == json.loads((run / "final" / "trigger.json").read_text())


@pytest.mark.slow
def test_the_deployed_rule_is_calibrated_to_the_budget(tmp_path: Path):
    """With target_load the deterministic rule of final/ is calibrated by training.search.calibrate_rule: its load
    lies within the calibration's tolerance of the budget (as its own evaluations measured it), and the final
    evaluation finds the load there too (64 copies × 2000 steps: hundreds of starts, a standard error of about
    0.02; the bound is 0.08)."""
    cfg = tiny(tmp_path, eval_after=True, eval_copies=64, eval_max_steps=2000, eval_rel_stderr=0.2)
    summary = train(cfg)
    decision = json.loads((Path(cfg.output_dir) / "final" / "decision.json").read_text())
    assert decision["calibrated"] and abs(decision["load"] - 0.5) <= decision["tolerance"]
    assert abs(summary["evaluation"]["load"] - 0.5) < 0.08


def test_resume_continues_from_the_checkpoint(tmp_path: Path):
    cfg = tiny(tmp_path, total_timesteps=2 * ROLLOUT, calibrate_decision=False)
    train(cfg)
    run = Path(cfg.output_dir)
    saved = torch.load(run / "checkpoints" / "ppo" / "state.pt", weights_only=True)
    again = train(tiny(tmp_path, total_timesteps=2 * ROLLOUT, calibrate_decision=False, resume=True))
    assert again.get("nothing_to_train") and again["exit_status"] == 0
    summary = train(tiny(tmp_path, total_timesteps=4 * ROLLOUT, calibrate_decision=False, resume=True))
    assert summary["iterations"] == 4 and summary["trained_timesteps"] == 2 * ROLLOUT
    after = torch.load(run / "checkpoints" / "ppo" / "state.pt", weights_only=True)
    assert int(saved["iteration"]) == 2 and int(after["iteration"]) == 4
    assert float(after["price"]) == float(saved["price"])  # the price is the run's, kept
    with pytest.raises(Exception, match="ppo_copies"):  # a field that must not change
        train(tiny(tmp_path, total_timesteps=5 * ROLLOUT, ppo_copies=16, resume=True))


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_saves_a_checkpoint_and_exits_128_plus_its_number(signum, status, tmp_path: Path, monkeypatch):
    from training import batched_ppo

    real = batched_ppo.BatchedPPO.iterate
    calls = []

    def iterate_then_signal(self):
        out = real(self)
        calls.append(1)
        if len(calls) == 1:
            os.kill(os.getpid(), signum)  # recorded: the iteration in progress finishes
        return out

    monkeypatch.setattr(batched_ppo.BatchedPPO, "iterate", iterate_then_signal)
    cfg = tiny(tmp_path, total_timesteps=5 * ROLLOUT, calibrate_decision=False)
    summary = train(cfg)
    assert summary["exit_status"] == status and summary["interrupted"] and summary["num_timesteps"] == ROLLOUT
    run = Path(cfg.output_dir)
    assert json.loads((run / "checkpoints" / "ppo" / "progress.json").read_text())["iterations"] == 1
    assert not (run / "final").exists()
    monkeypatch.setattr(batched_ppo.BatchedPPO, "iterate", real)
    done = train(tiny(tmp_path, total_timesteps=5 * ROLLOUT, calibrate_decision=False, resume=True))
    assert done["exit_status"] == 0 and done["iterations"] == 5 and (run / "final" / "trigger.json").is_file()


@pytest.mark.parametrize("argv, message", [
    (["--ppo-temperature", "0"], "ppo_temperature"),
    (["--ppo-temperature", "0.1", "--ppo-final-temperature", "0.2"], "ppo_final_temperature"),
    (["--ppo-copies", "0"], "ppo_copies"),
    (["--ppo-backoff", "-1"], "ppo_backoff"),
    (["--ppo-price-updates", "-1"], "ppo_price_updates"),
    (["--total-timesteps", "0"], "total_timesteps"),
    (["--target-load", "1.5"], "target_load"),  # the rule family's range (carrier sense: one packet at a time)
])
def test_bad_arguments_are_refused_in_one_line(argv, message, tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--algo", "ppo", *argv, "--output-dir", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_sb3_ppo_stays_available_and_old_runs_read_as_it():
    """Configs saved before the batched learner (no ppo_* fields) trained SB3's PPO: they read as sb3_ppo, and the
    shipped SB3 run still loads as an SB3 network."""
    from training.run_kinds import load_trained

    assert TrainConfig.from_json({"algo": "ppo", "env": {"n_agents": 2}}).method == "sb3_ppo"
    assert TrainConfig.from_json({"algo": None, "env": {"n_agents": 2}}).method == "sb3_ppo"
    assert TrainConfig.from_json({"algo": None, "target_load": 0.5, "env": {"n_agents": 2}}).method == "search"
    new = TrainConfig.from_flat(n_agents=2)
    assert new.method == "ppo" and TrainConfig.from_json(new.to_json()).method == "ppo"
    assert TrainConfig.from_flat(n_agents=2, algo="sb3_ppo").timesteps == 2_000_000
    shipped = REPO / "models" / "ppo_n2_aloha_load0.6"
    assert read_run_config(shipped).method == "sb3_ppo"
    assert load_trained(shipped).trainer == "sb3"


def _fake_scores(cost: list[float], load: list[float], log_delta: list[float]):
    from training.search import Scores

    arrays = [np.asarray(v, dtype=np.float64) for v in (cost, load, [0.01] * len(cost), log_delta)]
    return Scores(*arrays, copy_cost=arrays[0][:, None], copy_load=arrays[1][:, None])


@pytest.mark.parametrize(("pair_cost", "pair_load", "price"), [
    ([2.0, 2.1], [0.62, 0.58], 2.5),    # J falls as the load rises: μ = −ΔJ/Δload
    ([1.50, 1.48], [0.82, 0.78], 0.0),  # J rises with the load (ALOHA at 0.8): a budget's price is never negative
])
def test_the_price_of_load_is_the_central_difference_at_the_calibrated_threshold(pair_cost, pair_load, price,
                                                                                 monkeypatch):
    import training.batched_ppo as ppo

    calls: list[dict] = []

    def scores(config, params, backoff, **kwargs):
        calls.append({"params": np.array(params), **kwargs})
        if kwargs.get("target_load") is not None:  # the calibration: it moves log Δ to 0.3
            return _fake_scores([1.0], [0.6], [0.3])
        return _fake_scores(pair_cost, pair_load, list(np.asarray(params)[:, 0]))

    monkeypatch.setattr(ppo, "population_scores", scores)
    vector = np.array([0.1, 0.2, 0.3])
    got = ppo.measured_price(ConsensusConfig(**SYSTEM), vector, 0.0, (0.0,), 0.6, seed=np.random.SeedSequence(0))
    assert got == pytest.approx(price, rel=1e-12, abs=1e-12)
    assert calls[0]["target_load"] == 0.6
    pair = calls[1]["params"]
    np.testing.assert_allclose(pair[:, 0], [0.25, 0.35], rtol=0, atol=1e-15)  # ∓0.05 around the calibrated log Δ
    np.testing.assert_array_equal(pair[:, 1:], [vector[1:], vector[1:]])  # the shape is the rule's own


def test_a_price_without_a_slope_is_refused(monkeypatch):
    import training.batched_ppo as ppo

    def scores(config, params, backoff, **kwargs):
        if kwargs.get("target_load") is not None:
            return _fake_scores([1.0], [0.0], [0.3])
        return _fake_scores([1.0, 1.0], [0.0, 0.0], [0.25, 0.35])  # a rule that never sends

    monkeypatch.setattr(ppo, "population_scores", scores)
    with pytest.raises(FloatingPointError, match="--ppo-price"):
        ppo.measured_price(ConsensusConfig(**SYSTEM), np.zeros(3), 0.0, (0.0,), 0.6, seed=np.random.SeedSequence(0))


def test_the_price_is_measured_again_on_the_rule_being_trained(monkeypatch):
    """With a measured price, μ is measured at the start and again, on the current rule, at the rollouts that split
    the budget evenly (2 updates of 6 rollouts: after rollouts 2 and 4); a given price is never measured."""
    import training.batched_ppo as ppo

    calls: list[tuple[np.ndarray, tuple]] = []

    def price(config, vector, backoff, knots, target_load, seed):
        calls.append((np.array(vector), tuple(seed.entropy) if isinstance(seed.entropy, list) else (seed.entropy,)))
        return float(len(calls))

    monkeypatch.setattr(ppo, "measured_price", price)
    config = ConsensusConfig(**SYSTEM)
    learner = BatchedPPO(config, dataclasses.replace(OPTIONS, price_updates=2), 0.5, 0, 6)
    assert learner.price == 1.0 and len(calls) == 1
    seen = []
    for _ in range(6):
        learner.iterate()
        seen.append(learner.price)
        if learner.iteration in (2, 4):
            np.testing.assert_array_equal(calls[-1][0], learner.vector())
    assert seen == [1.0, 2.0, 2.0, 3.0, 3.0, 3.0]
    assert len({entropy for _, entropy in calls}) == 3  # a seed of its own for each measurement

    fixed = BatchedPPO(config, dataclasses.replace(OPTIONS, price=0.7, price_updates=2), 0.5, 0, 6)
    for _ in range(6):
        fixed.iterate()
    assert fixed.price == 0.7 and len(calls) == 3
