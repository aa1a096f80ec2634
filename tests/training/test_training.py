"""Training pipeline smoke tests: train a tiny budget, save, reload, evaluate, interrupt and resume, sweep, plot.

These check plumbing, not learning quality (a few thousand agent-steps teach nothing): files written, step
counters continued, the evaluation adapter reproducing SB3's own predictions exactly, the command lines
(``python -m training.train`` / ``evaluate`` / ``sweep`` / ``plot`` on tiny budgets, CleanRL style), signals,
damaged run folders, and old ``config.json`` layouts.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecNormalize

from cnet_env.envs.vec_env import ConsensusVecEnv, VecObsTransform, feature_map
from cnet_env.experiments import references
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, config_kwargs
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from training import evaluate as training_evaluate
from training import plot, sweep
from training.checkpoints import latest_checkpoint
from training.evaluate import evaluate_loaded
from training.sb3_run import SB3BatchedPolicy, load_run, sb3_score
from training.train import (
    RunFolderError,
    TqdmProgress,
    TrainConfig,
    TrainingMonitor,
    main,
    parse_config,
    planned_timesteps,
    read_run_config,
    run_command,
    train,
)

REPO = Path(__file__).resolve().parents[2]

# 4 copies × 2 agents × 64 steps = 512 agent-steps per rollout
ROLLOUT = 4 * 2 * 64

TINY_FLAGS = ["--n-agents", "2", "--tau", "0.03", "--max-cycles", "100", "--n-copies", "4", "--n-steps", "64",
              "--batch-size", "256", "--n-epochs", "1", "--net-arch", "16", "16", "--torch-threads", "1",
              "--comm-cost", "0.01", "--algo", "sb3_ppo"]


def strict_json(text: str):
    """json.loads that rejects NaN/Infinity (which the standard library accepts by default)."""

    def reject(constant: str):
        raise ValueError(f"non-JSON constant {constant} in the output")

    return json.loads(text, parse_constant=reject)


def tiny_config(tmp_path: Path, **overrides) -> TrainConfig:
    base = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100, n_copies=4, n_steps=64, batch_size=256,
                n_epochs=1, net_arch=(16, 16), total_timesteps=4 * ROLLOUT, checkpoint_every=2 * ROLLOUT,
                progress_bar=False, eval_after=False, output_dir=str(tmp_path / "run"), comm_cost=0.01,
                # one frame: the adapter test below rebuilds the single-frame chain
                torch_threads=1, frame_stack=1, algo="sb3_ppo")
    return TrainConfig.from_flat(**{**base, **overrides})


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """One tiny finished run (with its final evaluation), shared by the read-only tests."""
    cfg = tiny_config(tmp_path_factory.mktemp("trained"), eval_after=True, eval_copies=4, eval_rel_stderr=0.5)
    summary = train(cfg)
    assert summary["exit_status"] == 0
    return Path(cfg.output_dir)


def test_train_save_reload_evaluate(trained_run):
    run_dir = trained_run
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["num_timesteps"] == 4 * ROLLOUT
    for name in ("config.json", "summary.json", "final/model.zip", "final/vecnormalize.json", "final/progress.json",
                 "final/evaluation.json", "checkpoints/latest.json"):
        assert (run_dir / name).exists(), name
    assert list((run_dir / "tb").glob("run_*/events.out.tfevents.*"))
    assert 0.0 < summary["env_share_of_learn"] < 1.0
    assert summary["rollout_s"] + summary["update_s"] <= summary["wall_s_this_session"] * 1.01
    evaluation = strict_json((run_dir / "final" / "evaluation.json").read_text())
    assert evaluation["num_timesteps"] == 4 * ROLLOUT and np.isfinite(evaluation["normalized_cost"])

    run = load_run(run_dir, "final")
    assert run.model.num_timesteps == 4 * ROLLOUT and run.env_config.comm_cost == 0.01

    # the BatchedPolicy adapter reproduces SB3's own deterministic prediction through VecNormalize, exactly
    env = ConsensusVecEnv(8, **config_kwargs(run.env_config))
    assert run.train_config.features == "bounded"  # the default: the chain below is the training chain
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
    assert summary["interrupted"] and summary["signal"] == "SIGINT" and summary["exit_status"] == 130
    # the signal came at the end of rollout 3, before its update; the stop takes effect at the first step of
    # rollout 4, whose steps were never learned from: the checkpoint holds exactly the 3 trained rollouts
    assert summary["num_timesteps"] == 3 * ROLLOUT
    monkeypatch.setattr(TrainingMonitor, "_on_rollout_end", original)
    run_dir = Path(cfg.output_dir)
    saved = load_run(run_dir, "latest")
    assert saved.model.num_timesteps == 3 * ROLLOUT

    with pytest.raises(RunFolderError, match="already holds a run"):
        train(cfg)  # not without resume
    with pytest.raises(SystemExit) as excinfo:
        main(["--output-dir", str(run_dir), "--resume", "--learning-rate", "0.1", "--no-progress-bar"])
    assert excinfo.value.code == 2

    resumed = run_command(["--output-dir", str(run_dir), "--resume", "--total-timesteps", str(5 * ROLLOUT),
                           "--no-progress-bar"])
    assert resumed["num_timesteps"] == 5 * ROLLOUT and resumed["exit_status"] == 0  # continued, not restarted
    final = load_run(run_dir, "final")
    assert final.model.num_timesteps == 5 * ROLLOUT
    progress = json.loads((run_dir / "final" / "progress.json").read_text())
    assert progress["num_timesteps"] == 5 * ROLLOUT and progress["wall_s"] > 0
    # the resumed session logged into the same TensorBoard run
    assert len(list((run_dir / "tb").glob("run_*"))) == 1


def test_resume_mismatch_names_the_field(tmp_path, capsys):
    cfg = tiny_config(tmp_path, total_timesteps=ROLLOUT, checkpoint_every=0)
    train(cfg)
    with pytest.raises(SystemExit) as excinfo:
        main(["--output-dir", cfg.output_dir, "--resume", "--learning-rate", "0.1", "--tau", "0.05"])
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert "learning_rate" in err and "tau" in err and "config.json" in err


def test_resume_with_nothing_left_says_so_and_does_not_evaluate(tmp_path, capsys, monkeypatch):
    cfg = tiny_config(tmp_path, total_timesteps=2 * ROLLOUT, checkpoint_every=ROLLOUT, eval_after=True,
                      eval_copies=4, eval_rel_stderr=0.5)
    train(cfg)
    run_dir = Path(cfg.output_dir)
    before = load_run(run_dir, "latest")
    params_before = [p.detach().clone() for p in before.model.policy.parameters()]
    evaluation_mtime = (run_dir / "final" / "evaluation.json").stat().st_mtime_ns
    calls = []
    real = training_evaluate.evaluate_run
    monkeypatch.setattr(training_evaluate, "evaluate_run", lambda *a, **k: calls.append(1) or real(*a, **k))
    capsys.readouterr()

    # resuming with the same budget trains nothing: it says so, leaves weights and statistics as saved and
    # does not evaluate again (the saved config has eval_after=True)
    summary = run_command(["--output-dir", str(run_dir), "--resume"])
    assert summary["num_timesteps"] == 2 * ROLLOUT and summary["nothing_to_train"] and "evaluation" not in summary
    assert "nothing to train" in capsys.readouterr().err
    assert calls == [] and (run_dir / "final" / "evaluation.json").stat().st_mtime_ns == evaluation_mtime
    after = load_run(run_dir, "final")
    for p, q in zip(params_before, after.model.policy.parameters(), strict=True):
        np.testing.assert_array_equal(p.numpy(), q.detach().numpy())
    np.testing.assert_array_equal(before.vec_normalize.obs_rms.mean, after.vec_normalize.obs_rms.mean)

    summary = run_command(["--output-dir", str(run_dir), "--resume", "--no-eval-after"])
    assert calls == [] and "evaluation" not in summary
    # ... unless asked explicitly
    summary = run_command(["--output-dir", str(run_dir), "--resume", "--eval-after", "--no-progress-bar"])
    assert calls == [1] and "evaluation" in summary


def test_cli_parsing_and_docs(capsys):
    cfg = parse_config(["--n-agents", "3", "--mac", "tdma", "--slot", "0.2", "--comm-cost", "0.5",
                        "--net-arch", "32", "16", "--no-norm-reward", "--algo", "a2c", "--reward-scale", "none"])
    assert (cfg.env.n_agents, cfg.env.mac, cfg.env.slot, cfg.env.comm_cost, cfg.net_arch) == (3, "tdma", 0.2, 0.5,
                                                                                              (32, 16))
    assert cfg.norm_reward is False and cfg.algo == "a2c" and cfg.reward_scale is None
    # the command of the issue, flat flags
    cfg = parse_config("--n-agents 2 --mac aloha --total-timesteps 8000000 --torch-threads 1 --output-dir R".split())
    assert (cfg.env.n_agents, cfg.env.mac, cfg.total_timesteps, cfg.torch_threads, cfg.output_dir) == (
        2, "aloha", 8_000_000, 1, "R")
    # the system's defaults are its declared values: a slot left at None follows a changed tau
    assert parse_config(["--tau", "0.2"]).env.slot == pytest.approx(0.2)
    for argv, message in ((["--algo", "dqn"], "algo"), (["--tau", "0.015", "--dt", "0.01"], "tau"),
                          (["--no-such-flag", "1"], "no-such-flag")):
        with pytest.raises(SystemExit) as excinfo:
            parse_config(argv)
        assert excinfo.value.code == 2
        assert message in capsys.readouterr().err

    with pytest.raises(SystemExit) as excinfo:
        parse_config(["--help"])
    assert excinfo.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert help_text.startswith("usage: python -m training.train")
    # every field of TrainConfig and of the system (but the hidden ones and the derived ones) is a documented flag
    names = [f.name for f in dataclasses.fields(TrainConfig) if f.name != "env"]
    names += [f.name for f in dataclasses.fields(ConsensusConfig) if f.init and f.name not in HIDDEN_CONFIG_FIELDS]
    for name in names:
        assert re.search(f"--{name.replace('_', '-')}[ ,]", help_text), name
    assert "Number of agents N" in help_text and "Copies R of the system" in help_text
    for hidden in ("--render-mode", "--mac-params", "--tau-steps", "--slot-steps"):
        assert hidden not in help_text


def test_config_json_round_trip_and_old_layout(trained_run, tmp_path):
    cfg = read_run_config(trained_run)
    assert TrainConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    # a run folder of the flat layout of earlier versions (the system's fields beside the run's) still loads
    old = tmp_path / "old_run"
    old.mkdir()
    for name in ("final", "checkpoints"):
        os.symlink(trained_run / name, old / name)
    flat = {k: v for k, v in cfg.to_json().items() if k != "env"}
    flat.update({k: v for k, v in cfg.to_json()["env"].items() if k != "backoff"})
    env_old = {**config_kwargs(cfg.env), "tau_steps": 3, "slot_steps": 3}
    (old / "config.json").write_text(json.dumps({"train": flat, "env": env_old}))
    run = load_run(old, "final")
    assert run.train_config == cfg and run.env_config == cfg.env
    # a config older than the features field: the network saw raw observations
    del flat["features"]
    (old / "config.json").write_text(json.dumps({"train": flat, "env": env_old}))
    assert load_run(old, "final").train_config.features == "raw"


def test_a2c_trains(tmp_path):
    summary = train(tiny_config(tmp_path, algo="a2c", n_steps=8, total_timesteps=4 * 64, checkpoint_every=0))
    assert summary["num_timesteps"] == 4 * 64


def test_progress_bar_total_is_what_runs(tmp_path, monkeypatch):
    """SB3 runs whole rollouts: a budget of 2.5 rollouts runs 3, and the bar's total says 3, not 2.5."""
    assert planned_timesteps(0, 2 * ROLLOUT + ROLLOUT // 2, ROLLOUT) == 3 * ROLLOUT
    assert planned_timesteps(ROLLOUT, ROLLOUT, ROLLOUT) == ROLLOUT
    seen = {}
    original = TqdmProgress._on_training_end

    def record(self):
        seen.update(n=self.bar.steps, total=self.bar.total)
        original(self)

    monkeypatch.setattr(TqdmProgress, "_on_training_end", record)
    summary = train(tiny_config(tmp_path, total_timesteps=2 * ROLLOUT + ROLLOUT // 2, checkpoint_every=0,
                                progress_bar=True))
    assert summary["num_timesteps"] == 3 * ROLLOUT
    assert seen == {"n": 3 * ROLLOUT, "total": 3 * ROLLOUT}


# ---------------------------------------------------------------------------------------------------------------
# the run folder: refusals, damaged files, leftovers
# ---------------------------------------------------------------------------------------------------------------
def test_folder_with_a_finished_run_but_no_checkpoints_is_refused(tmp_path, capsys):
    run_dir = tmp_path / "run"
    (run_dir / "final").mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")
    (run_dir / "summary.json").write_text("{}")
    (run_dir / "notes.txt").write_text("mine")
    argv = [*TINY_FLAGS, "--total-timesteps", str(ROLLOUT), "--output-dir", str(run_dir), "--no-progress-bar",
            "--no-eval-after"]
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert str(run_dir) in err and "--overwrite" in err and "--resume" in err
    assert (run_dir / "summary.json").read_text() == "{}"  # untouched

    assert main([*argv, "--overwrite"]) == 0
    assert json.loads((run_dir / "summary.json").read_text())["num_timesteps"] == ROLLOUT
    assert (run_dir / "notes.txt").read_text() == "mine"  # only the run's own files were replaced


@pytest.fixture()
def checkpointed_run(tmp_path) -> Path:
    cfg = tiny_config(tmp_path, total_timesteps=2 * ROLLOUT, checkpoint_every=ROLLOUT, keep_checkpoints=3)
    train(cfg)
    run_dir = Path(cfg.output_dir)
    assert [p.name for p in sorted((run_dir / "checkpoints").glob("step_*"))] == [
        f"step_{ROLLOUT:012d}", f"step_{2 * ROLLOUT:012d}"]
    return run_dir


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("damaged", ["checkpoints/step_{last}/vecnormalize.json",
                                     "checkpoints/step_{last}/progress.json", "checkpoints/latest.json", "config.json"])
def test_damaged_file_is_named(checkpointed_run, damaged, capsys):
    path = checkpointed_run / damaged.format(last=f"{2 * ROLLOUT:012d}")
    _truncate(path)
    argv = ["--output-dir", str(checkpointed_run), "--resume", "--total-timesteps", str(3 * ROLLOUT),
            "--no-progress-bar"]
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert str(path) in err and "damaged" in err and "Traceback" not in err
    with pytest.raises(DamagedFileError) as info:
        if damaged == "config.json":
            read_run_config(checkpointed_run)
        else:
            train(dataclasses.replace(read_run_config(checkpointed_run), resume=True,
                                      total_timesteps=3 * ROLLOUT))
    assert info.value.path == path


def test_damaged_model_is_named(checkpointed_run, capsys):
    path = checkpointed_run / "final" / "model.zip"
    _truncate(path)
    with pytest.raises(SystemExit) as excinfo:
        training_evaluate.main([str(checkpointed_run), "--n-copies", "2", "--no-progress"])
    assert excinfo.value.code == 2
    assert str(path) in capsys.readouterr().err


def test_latest_pointing_at_a_missing_folder_falls_back(checkpointed_run, capsys):
    newest = checkpointed_run / "checkpoints" / f"step_{2 * ROLLOUT:012d}"
    import shutil

    shutil.rmtree(newest)
    capsys.readouterr()
    found = latest_checkpoint(checkpointed_run)
    assert found == checkpointed_run / "checkpoints" / f"step_{ROLLOUT:012d}"
    assert "missing or incomplete" in capsys.readouterr().err
    summary = run_command(["--output-dir", str(checkpointed_run), "--resume", "--total-timesteps",
                           str(2 * ROLLOUT), "--no-progress-bar"])
    assert summary["num_timesteps"] == 2 * ROLLOUT and summary["trained_timesteps"] == ROLLOUT


def test_half_written_snapshots_are_removed_at_start(checkpointed_run, capsys):
    partial = [checkpointed_run / "checkpoints" / f".tmp-step_{3 * ROLLOUT:012d}-abc123",
               checkpointed_run / "checkpoints" / f"step_{3 * ROLLOUT:012d}.k2j4h5",  # earlier versions' name
               checkpointed_run / ".tmp-final-xyz"]
    for folder in partial:
        folder.mkdir()
        (folder / "model.zip").write_bytes(b"PK")
    stale_file = checkpointed_run / "checkpoints" / ".latest.json.x1.tmp"
    stale_file.write_text("{")
    summary = run_command(["--output-dir", str(checkpointed_run), "--resume", "--total-timesteps",
                           str(3 * ROLLOUT), "--no-progress-bar"])
    assert summary["num_timesteps"] == 3 * ROLLOUT
    assert not any(p.exists() for p in [*partial, stale_file])
    assert "half-written" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------------
# signals (real processes)
# ---------------------------------------------------------------------------------------------------------------
# SIGTERM takes the path SIGINT takes, another number: slow
@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130),
                                                pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow)])
def test_signal_saves_a_checkpoint_and_exits_128_plus_signal(tmp_path, signum, status):
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "training.train", *TINY_FLAGS, "--total-timesteps", str(10**9),
               "--checkpoint-every", str(ROLLOUT), "--output-dir", str(run_dir), "--no-progress-bar"]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "checkpoints" / "latest.json").exists():  # training is under way
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "training did not start"
            time.sleep(0.05)
        process.send_signal(signum)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == status, err[-2000:]
    assert f"interrupted by {signal.Signals(signum).name}" in err and "Traceback" not in err
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None
    steps = json.loads((checkpoint / "progress.json").read_text())["num_timesteps"]
    assert steps > 0 and steps % ROLLOUT == 0
    assert not (run_dir / "summary.json").exists()  # an interrupted run is not a finished one


# ---------------------------------------------------------------------------------------------------------------
# evaluate, sweep, plot command lines
# ---------------------------------------------------------------------------------------------------------------
def test_evaluate_cli_max_steps_json_without_nan_and_warning(trained_run, tmp_path, capsys):
    out = tmp_path / "eval.json"
    record = training_evaluate.main([str(trained_run), "--n-copies", "4", "--max-steps", "1500",
                                     "--rel-stderr", "1e-6", "--json", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert record["steps"] == 1500  # the cap, exactly
    assert "warning" in captured.err and "target" in captured.err
    written = strict_json(out.read_text())
    assert written["steps"] == 1500 and written["max_steps"] == 1500
    # the tiny policy (initial transmit probability 1 %, deterministic) never transmits: no packet, no loss rate
    assert written["load"] == 0
    assert written["loss_rate"] is None and written["collision_rate"] is None

    training_evaluate.main([str(trained_run), "--n-copies", "4", "--max-steps", "1000", "--json", "-",
                            "--no-progress"])
    assert strict_json(capsys.readouterr().out)["steps"] == 1000


@pytest.mark.slow  # end to end: two trainings, their evaluations and the references, then the plot
def test_sweep_and_plot(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    argv = ["--comm-costs", "0.05", "0", "--compare", "--sweep-eval-copies", "2", "--sweep-rel-stderr", "0.5",
            "--sweep-max-steps", "4000", "--output-dir", str(out), "--n-copies", "4", "--n-steps", "64",
            "--batch-size", "256", "--n-epochs", "1", "--net-arch", "16", "--total-timesteps", str(ROLLOUT), "--tau",
            "0.01", "--max-cycles", "100", "--no-progress-bar", "--torch-threads", "1", "--init-transmit-prob", "0.2",
            "--algo", "sb3_ppo"]
    scored = []
    real_run_point = references.run_point

    @functools.wraps(real_run_point)
    def spy(point, **kwargs):
        scored.append(point.policy_name)
        return real_run_point(point, **kwargs)

    monkeypatch.setattr(references, "run_point", spy)
    result = sweep.run_command(argv)
    assert result["exit_status"] == 0
    assert len(result["records"]) == 4  # 2 λ × (deterministic, sampled)
    assert {r["comm_cost"] for r in result["records"]} == {0.05, 0.0}
    for name in ("sweep.json", "sweep.csv", "comparison.json", "comparison.csv"):
        assert (out / name).exists(), name
    rows = strict_json((out / "comparison.json").read_text())
    with_load = [r for r in rows if r["load"] > 0]
    assert with_load, "the sampled policies send"
    assert all(np.isfinite(r["et_cost"]) and r["tt_tdma_theory"] > 1 for r in with_load)
    assert all("et_cost" not in r for r in rows if r["load"] == 0)
    # every baseline number came from cnet_env.experiments.sweeps.run_point (in cnet_env.experiments.references): ET and
    # TT once per row, ET-CS at least once per searched window and once more for the chosen one, the centralised
    # scheduler
    below_one = [r for r in with_load if r["load"] < 1]
    assert scored.count("et") == len(with_load) and scored.count("tt") == len(below_one)
    windows = len({round(w * 0.01 / 0.01) for w in references.ET_CS_WINDOWS_TAU})  # τ = dt = 0.01 here
    assert scored.count("et_cs") >= (windows + 1) * len(with_load)
    assert scored.count("centralized") >= len(below_one)
    assert all(r["et_cs_backoff"] in {w * 0.01 for w in range(5)} for r in with_load)
    # a finished sweep is not retrained
    mtime = (out / "lambda_0.05" / "final" / "model.zip").stat().st_mtime
    sweep.train_one(read_run_config(out / "lambda_0.05"), 0.05, out)
    assert (out / "lambda_0.05" / "final" / "model.zip").stat().st_mtime == mtime

    # the plot scores its baselines with EvalOptions.score: references.run_point, spied above
    scored.clear()
    png = plot.main(["--sweep", str(out), "--loads", "0.3", "0.6", "--n-copies", "2", "--rel-stderr", "0.5",
                     "--max-steps", "4000", "--no-progress"])
    assert sorted(scored) == ["et", "et", "et_cs", "et_cs", "tt", "tt"]
    assert png.exists() and png.stat().st_size > 10_000
    points = strict_json(png.with_suffix(".json").read_text())
    assert {p["policy"] for p in points} >= {"TT/TDMA", "ET/ALOHA", "ET-CS/ALOHA",
                                             "learned PPO, bounded features, deterministic"}
    assert {(p["parameter"], p["value"]) for p in points if p["policy"].startswith("learned")} == {
        ("comm_cost", 0.05), ("comm_cost", 0.0)}  # a sweep of prices λ, labelled by λ
    cache = png.with_name("baselines.json").stat().st_mtime
    scored.clear()
    plot.main(["--sweep", str(out), "--loads", "0.3", "0.6", "--n-copies", "2", "--rel-stderr", "0.5",
               "--max-steps", "4000", "--no-progress"])
    assert png.with_name("baselines.json").stat().st_mtime == cache and scored == []  # reused


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_cli_smoke_as_subprocesses(tmp_path):
    """``python -m training.train`` then ``python -m training.evaluate`` on a tiny budget, as a user runs them."""
    run_dir = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "training.train", *TINY_FLAGS, "--total-timesteps", str(ROLLOUT),
                           "--output-dir", str(run_dir), "--eval-copies", "4", "--eval-rel-stderr", "0.5",
                           "--eval-max-steps", "2000", "--no-progress-bar"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    strict_json((run_dir / "summary.json").read_text())
    done = subprocess.run([sys.executable, "-m", "training.evaluate", str(run_dir), "--n-copies", "4",
                           "--max-steps", "2000", "--json", "-"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    record = strict_json(done.stdout)
    assert record["steps"] <= 2000 and math.isfinite(record["normalized_cost"])


def test_the_learner_runs_on_one_torch_thread_unless_told():
    """The networks are small: one thread is the default (2 trained 17-20x slower on a shared 2-core machine,
    training.hyperparameters.RunSettings.torch_threads); --torch-threads still overrides it, in the sweep too."""
    assert parse_config([]).torch_threads == 1
    assert parse_config(["--torch-threads", "2"]).torch_threads == 2
    assert sweep.SweepArgs().train.torch_threads == 1
