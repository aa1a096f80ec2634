"""Training pipeline smoke tests: train a tiny budget, save, reload, evaluate, interrupt and resume, sweep, plot.

These check plumbing, not learning quality (a few thousand agent-steps teach nothing): files written, step
counters continued, the evaluation adapter reproducing SB3's own predictions exactly, and the CLI parsing.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecNormalize

from cnet_env.vec_env import ConsensusVecEnv, VecObsTransform, feature_map
from training import plot, sweep
from training.evaluate import SB3BatchedPolicy, evaluate_loaded, load_run, sb3_score
from training.train import TrainConfig, TrainingMonitor, field_docs, main, parse_config, train

# 4 copies × 2 agents × 64 steps = 512 agent-steps per rollout
ROLLOUT = 4 * 2 * 64


def tiny_config(tmp_path: Path, **overrides) -> TrainConfig:
    base = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100, n_copies=4, n_steps=64, batch_size=256,
                n_epochs=1, net_arch=(16, 16), total_timesteps=4 * ROLLOUT, checkpoint_every=2 * ROLLOUT,
                progress_bar=False, eval_after=False, output_dir=str(tmp_path / "run"), comm_cost=0.01)
    return TrainConfig(**{**base, **overrides})


def test_train_save_reload_evaluate(tmp_path):
    cfg = tiny_config(tmp_path, eval_after=True, eval_copies=4, eval_rel_stderr=0.5)
    summary = train(cfg)
    run_dir = Path(cfg.output_dir)
    assert summary["num_timesteps"] == 4 * ROLLOUT
    for name in ("config.json", "summary.json", "final/model.zip", "final/vecnormalize.pkl", "final/progress.json",
                 "final/evaluation.json", "checkpoints/latest.json"):
        assert (run_dir / name).exists(), name
    assert list((run_dir / "tb").glob("run_*/events.out.tfevents.*"))
    assert 0.0 < summary["env_share_of_learn"] < 1.0
    assert summary["rollout_s"] + summary["update_s"] <= summary["wall_s_this_session"] * 1.01
    evaluation = json.loads((run_dir / "final" / "evaluation.json").read_text())
    assert evaluation["num_timesteps"] == 4 * ROLLOUT and np.isfinite(evaluation["normalized_cost"])

    run = load_run(run_dir, "final")
    assert run.model.num_timesteps == 4 * ROLLOUT and run.env_config.comm_cost == 0.01

    # the BatchedPolicy adapter reproduces SB3's own deterministic prediction through VecNormalize, exactly
    env = ConsensusVecEnv(8, **{k: v for k, v in dataclasses.asdict(run.env_config).items()
                                if k not in ("tau_steps", "slot_steps")})
    assert run.train_config["features"] == "bounded"  # the default: the chain below is the training chain
    featured = VecObsTransform(env, feature_map("bounded", run.env_config))
    normalize = VecNormalize(featured, training=False, norm_reward=False, clip_obs=run.vec_normalize.clip_obs)
    normalize.obs_rms = run.vec_normalize.obs_rms
    normalize.seed(3)
    obs = normalize.reset()
    adapter = SB3BatchedPolicy.from_run(run)
    rng = np.random.default_rng(0)
    for _ in range(30):
        raw = env.core.observe()  # what evaluate() hands a policy: unfolded, unnormalised, (R, N, OBS_DIM)
        ours = adapter.act(raw).ravel()
        theirs, _ = run.model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(ours, theirs.astype(bool))
        obs, _, _, _ = normalize.step((rng.random(env.num_envs) < 0.2).astype(np.int64))

    result = evaluate_loaded(run, n_copies=4, rel_stderr=0.5, seed=1, deterministic=False)
    assert np.isfinite(result.normalized_cost) and result.load >= 0
    mean_return, _ = sb3_score(run, n_copies=2)  # SB3's evaluate_policy on the VecEnv
    assert np.isfinite(mean_return) and mean_return < 0


def test_interrupt_and_resume(tmp_path, monkeypatch):
    cfg = tiny_config(tmp_path, checkpoint_every=0)
    rollouts = {"n": 0}
    original = TrainingMonitor._on_rollout_end

    def interrupt_after_three(self):
        original(self)
        rollouts["n"] += 1
        if rollouts["n"] == 3:
            os.kill(os.getpid(), signal.SIGINT)  # handled by train(): stop at the next step, checkpoint

    monkeypatch.setattr(TrainingMonitor, "_on_rollout_end", interrupt_after_three)
    handler_before = signal.getsignal(signal.SIGINT)
    summary = train(cfg)
    assert signal.getsignal(signal.SIGINT) is handler_before
    assert summary["interrupted"]
    # the signal came at the end of rollout 3, before its update; the stop takes effect at the first step of
    # rollout 4, whose steps were never learned from: the checkpoint holds exactly the 3 trained rollouts
    assert summary["num_timesteps"] == 3 * ROLLOUT
    monkeypatch.setattr(TrainingMonitor, "_on_rollout_end", original)
    run_dir = Path(cfg.output_dir)
    saved = load_run(run_dir, "latest")
    assert saved.model.num_timesteps == 3 * ROLLOUT

    with pytest.raises(FileExistsError):
        train(cfg)  # not without resume
    with pytest.raises(ValueError, match="learning_rate"):
        main(["--output-dir", str(run_dir), "--resume", "--learning-rate", "0.1", "--no-progress-bar"])

    resumed = main(["--output-dir", str(run_dir), "--resume", "--total-timesteps", str(5 * ROLLOUT)])
    assert resumed["num_timesteps"] == 5 * ROLLOUT  # continued from 3 rollouts, not restarted
    final = load_run(run_dir, "final")
    assert final.model.num_timesteps == 5 * ROLLOUT
    progress = json.loads((run_dir / "final" / "progress.json").read_text())
    assert progress["num_timesteps"] == 5 * ROLLOUT and progress["wall_s"] > 0
    # the resumed session logged into the same TensorBoard run
    assert len(list((run_dir / "tb").glob("run_*"))) == 1


def test_resume_restores_weights_and_normalisation(tmp_path):
    cfg = tiny_config(tmp_path, total_timesteps=2 * ROLLOUT, checkpoint_every=ROLLOUT)
    train(cfg)
    run_dir = Path(cfg.output_dir)
    before = load_run(run_dir, "latest")
    params_before = [p.detach().clone() for p in before.model.policy.parameters()]
    # resuming with the same budget trains nothing and must leave the weights and statistics as saved
    summary = main(["--output-dir", str(run_dir), "--resume", "--no-eval-after"])
    assert summary["num_timesteps"] == 2 * ROLLOUT
    after = load_run(run_dir, "final")
    for p, q in zip(params_before, after.model.policy.parameters()):
        np.testing.assert_array_equal(p.numpy(), q.detach().numpy())
    np.testing.assert_array_equal(before.vec_normalize.obs_rms.mean, after.vec_normalize.obs_rms.mean)


def test_cli_parsing_and_docs():
    docs = field_docs(TrainConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(TrainConfig)}  # every field is documented
    cfg, given = parse_config(["--n-agents", "3", "--mac", "tdma", "--slot", "0.2", "--comm-cost", "0.5",
                               "--net-arch", "32", "16", "--no-norm-reward", "--algo", "a2c", "--reward-scale", "none"])
    assert (cfg.n_agents, cfg.mac, cfg.slot, cfg.comm_cost, cfg.net_arch) == (3, "tdma", 0.2, 0.5, (32, 16))
    assert cfg.norm_reward is False and cfg.algo == "a2c" and cfg.reward_scale is None
    assert given == {"n_agents", "mac", "slot", "comm_cost", "net_arch", "norm_reward", "algo", "reward_scale"}
    with pytest.raises(ValueError, match="algo"):
        parse_config(["--algo", "dqn"])
    with pytest.raises(ValueError, match="tau"):
        parse_config(["--tau", "0.015", "--dt", "0.01"])  # not a whole number of steps
    with pytest.raises(SystemExit):
        parse_config(["--no-such-flag", "1"])


def test_a2c_trains(tmp_path):
    summary = train(tiny_config(tmp_path, algo="a2c", n_steps=8, total_timesteps=4 * 64, checkpoint_every=0))
    assert summary["num_timesteps"] == 4 * 64


def test_sweep_and_plot(tmp_path):
    out = tmp_path / "sweep"
    argv = ["--comm-costs", "0.05", "0", "--compare", "--sweep-eval-copies", "2", "--sweep-rel-stderr", "0.5",
            "--output-dir", str(out), "--n-copies", "4", "--n-steps", "64", "--batch-size", "256", "--n-epochs", "1",
            "--net-arch", "16", "--total-timesteps", str(ROLLOUT), "--tau", "0.01", "--max-cycles", "100",
            "--no-progress-bar"]
    result = sweep.main(argv)
    assert len(result["records"]) == 4  # 2 λ × (deterministic, sampled)
    assert {r["comm_cost"] for r in result["records"]} == {0.05, 0.0}
    for name in ("sweep.json", "sweep.csv", "comparison.json", "comparison.csv"):
        assert (out / name).exists(), name
    rows = json.loads((out / "comparison.json").read_text())
    with_load = [r for r in rows if r["load"] > 0]
    assert with_load, "the sampled policies send"
    assert all(np.isfinite(r["et_cost"]) and r["tt_tdma_theory"] > 1 for r in with_load)
    assert all("et_cost" not in r for r in rows if r["load"] == 0)
    # a finished sweep is not retrained
    mtime = (out / "lambda_0.05" / "final" / "model.zip").stat().st_mtime
    sweep.train_one(TrainConfig(**{**json.loads((out / "lambda_0.05" / "config.json").read_text())["train"]}),
                    0.05, out)
    assert (out / "lambda_0.05" / "final" / "model.zip").stat().st_mtime == mtime

    png = plot.main(["--sweep", str(out), "--loads", "0.3", "0.6", "--n-copies", "2", "--rel-stderr", "0.5"])
    assert png.exists() and png.stat().st_size > 10_000
    points = json.loads(png.with_suffix(".json").read_text())
    assert {p["policy"] for p in points} >= {"TT/TDMA", "ET/ALOHA", "ET-CS/ALOHA", "learned (bounded, det)"}
    cache = png.with_name("baselines.json").stat().st_mtime
    plot.main(["--sweep", str(out), "--loads", "0.3", "0.6", "--n-copies", "2", "--rel-stderr", "0.5"])
    assert png.with_name("baselines.json").stat().st_mtime == cache  # reused
