"""Tests of :mod:`training.rllib` (RLlib PPO, new API stack): skipped where ray[rllib] is not installed.

* the adapter :class:`~training.rllib_env.CnetParallelPettingZooEnv` fixes what RLlib's ``ParallelPettingZooEnv``
  trips on: agent order, ``render()``, seeding (42, colliding ``seed + i``);
* :class:`~training.rllib_env.BatchedConsensusEnv` is the batched core: copy ``c`` under given actions is copy ``c``
  of a :class:`~cnet_env.sim.core.ConsensusCore` seeded alike; rewards per copy; all copies truncate together;
* the shared observation filter's batched update equals RLlib's one-at-a-time ``RunningStat.push``;
* the evaluation policy computes the logits RLlib's ``forward_inference`` computes, on the observations the
  connector feeds the module;
* ``python -m training.rllib --n-agents 3 --mac aloha --iterations 1 --output-dir R`` exits 0 and leaves a
  checkpoint; ``--resume`` continues it; ``python -m training.rllib_evaluate R --json -`` scores it with the
  package's evaluation, and re-scoring with the final evaluation's seed gives its numbers again.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="ray[rllib] is not installed (the optional [ray] extra)")

import cnet_env  # noqa: E402
from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from cnet_env.sim.core import OBS_DIM, ConsensusCore  # noqa: E402
from training import evaluate as training_evaluate  # noqa: E402
from training import rllib_config, rllib_env, rllib_scorer  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
TINY = ["--n-copies", "2", "--n-steps", "16", "--minibatch-size", "64", "--num-epochs", "1", "--net-arch", "16",
        "--eval-copies", "4", "--eval-rel-stderr", "0.5", "--eval-max-steps", "2000", "--no-progress-bar",
        "--torch-threads", "1", "--init-transmit-prob", "0.2", "--max-cycles", "100"]


# ------------------------------------------------------------------------------------------- the adapter
def test_adapter_keeps_pettingzoo_agent_order_and_renders_in_its_mode():
    env = rllib_env.CnetParallelPettingZooEnv(cnet_env.parallel_env(n_agents=5, render_mode="ansi"), seed=0)
    assert env.agents == env.possible_agents == [f"agent_{i}" for i in range(5)]
    obs, infos = env.reset()
    assert list(obs) == env.agents
    env.step(dict.fromkeys(env.agents, 0))
    assert isinstance(env.render(), str)  # RLlib's wrapper calls render(None) on the env


def _episode(env, steps: int = 30, seed: int | None = None) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(1)
    out = [np.stack(list(obs.values()))]
    for _ in range(steps):
        actions = {a: int(rng.random() < 0.1) for a in env.agents}
        obs, *_ = env.step(actions)
        out.append(np.stack(list(obs.values())))
    return np.array(out)


def test_adapter_seeds_from_the_run_not_from_rllibs_42():
    make = lambda **kw: rllib_env.CnetParallelPettingZooEnv(cnet_env.parallel_env(n_agents=3), **kw)  # noqa: E731
    # the same run seed, runner and env index: the same episodes, also after RLlib's reset(seed=42)
    a, b = make(seed=5, vector_index=0), make(seed=5, vector_index=0)
    np.testing.assert_array_equal(_episode(a, seed=42), _episode(b, seed=42))
    np.testing.assert_array_equal(_episode(a), _episode(b))  # the next episodes of the sequence
    # RLlib seeds the envs of a runner seed, seed + 1, ... and runner w with seed + w: colliding integers, but
    # (runner, env index) keeps the streams apart
    runner1_env1, runner2_env0 = make(seed=5, worker_index=1, vector_index=1), make(seed=5, worker_index=2,
                                                                                     vector_index=0)
    assert not np.array_equal(_episode(runner1_env1, seed=7), _episode(runner2_env0, seed=7))
    # without a run seed, reset(seed=42) does not make two runs identical
    assert not np.array_equal(_episode(make(seed=None, vector_index=0), seed=42),
                              _episode(make(seed=None, vector_index=0), seed=42))


def test_rllibs_own_wrapper_orders_agents_from_a_set():
    """What the adapter is for (if RLlib fixes it, the adapter's reason goes: this test says so)."""
    import inspect

    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    source = inspect.getsource(ParallelPettingZooEnv.__init__)
    assert "set(self.par_env.agents)" in source


# ------------------------------------------------------------------------------------------- batched env
def test_batched_env_is_the_batched_core():
    config = ConsensusConfig(n_agents=3, mac="aloha", max_cycles=20)
    env = rllib_env.BatchedConsensusEnv(config, 4, seed=3, vector_index=0, reward_scale=2.0)
    obs, _ = env.reset(seed=11)
    assert len(obs) == 12 and list(obs)[:4] == ["c0_agent_0", "c0_agent_1", "c0_agent_2", "c1_agent_0"]
    core = ConsensusCore(config, n_copies=4)
    core_obs = core.reset(seed=rllib_env.EpisodeSeeding(3, 0, 0).next(11))
    np.testing.assert_array_equal(np.stack(list(obs.values())).reshape(4, 3, OBS_DIM), core_obs)
    rng = np.random.default_rng(0)
    for step in range(20):
        actions = rng.random((4, 3)) < 0.2
        obs, rewards, terminateds, truncateds, infos = env.step(
            {a: int(v) for a, v in zip(env.possible_agents, actions.ravel(), strict=True)})
        result = core.step(actions)
        np.testing.assert_array_equal(np.stack(list(obs.values())).reshape(4, 3, OBS_DIM), core.observe())
        np.testing.assert_allclose(np.array(list(rewards.values())).reshape(4, 3),
                                   np.repeat(2.0 * result.reward[:, None], 3, axis=1))
        assert not terminateds["__all__"]
        assert truncateds["__all__"] == (step == 19) and all(truncateds[a] == (step == 19) for a in env.agents)
    with pytest.raises(KeyError, match="every agent acts"):
        env.reset()
        env.step({"c0_agent_0": 1})


# ------------------------------------------------------------------------------------------- observations
def test_batched_update_equals_one_push_per_row():
    from ray.rllib.utils.filter import RunningStat

    rng = np.random.default_rng(2)
    one_by_one, batched = RunningStat((OBS_DIM,)), RunningStat((OBS_DIM,))
    for size in (1, 7, 30):
        x = rng.normal(3.0, 2.0, (size, OBS_DIM))
        for row in x:
            one_by_one.push(row)
        rllib_env.push_batch(batched, x)
    for name in ("mean_array", "sum_sq_diff_array", "mean_delta_array", "sum_sq_diff_delta_array"):
        np.testing.assert_allclose(getattr(batched, name), getattr(one_by_one, name), rtol=1e-12, atol=1e-12)
    assert batched.num_pushes == one_by_one.num_pushes == 38
    assert batched.num_pushes_delta == one_by_one.num_pushes_delta


# ------------------------------------------------------------------------------------------- command line
def _rllib(*argv: str, module: str = "training.rllib", timeout: int = 400) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def rllib_run(tmp_path_factory) -> Path:
    """The issue's command on a small budget: one iteration of N = 3 agents on pure ALOHA."""
    run = tmp_path_factory.mktemp("rllib") / "R"
    done = _rllib("--n-agents", "3", "--mac", "aloha", "--iterations", "1", "--output-dir", str(run), *TINY)
    assert done.returncode == 0, done.stderr[-3000:]
    return run


def test_one_iteration_saves_a_checkpoint_and_an_evaluation(rllib_run):
    latest = rllib_config.latest_checkpoint(rllib_run)
    assert latest is not None and latest.name == "iter_000001"
    assert (latest / "rllib_checkpoint.json").exists()
    assert (latest / "learner_group" / "learner" / "rl_module" / rllib_config.MODULE_ID).is_dir()
    meta = json.loads((latest / "cnet.json").read_text())
    assert meta["iteration"] == 1 and meta["agent_steps"] > 0
    assert meta["obs_filter"]["count"] > 0 and len(meta["obs_filter"]["mean"]) == OBS_DIM
    evaluation = json.loads((rllib_run / "final" / "evaluation.json").read_text())
    assert evaluation["trainer"] == "rllib" and math.isfinite(evaluation["normalized_cost"])
    assert evaluation["config"]["n_agents"] == 3 and evaluation["config"]["mac"] == "aloha"
    progress = [json.loads(line) for line in (rllib_run / "progress.jsonl").read_text().splitlines()]
    assert len(progress) == 1 and progress[0]["load"] > 0  # the initial policy sends (20 % per step)


def test_evaluation_is_the_packages_and_reproducible(rllib_run):
    saved = json.loads((rllib_run / "final" / "evaluation.json").read_text())
    again = training_evaluate.evaluate_run(rllib_run, "final", n_copies=4, rel_stderr=0.5, seed=1, max_steps=2000)
    for key in ("normalized_cost", "stderr", "load", "steps", "n_copies"):
        assert again[key] == saved[key], key
    done = _rllib(str(rllib_run), "--n-copies", "4", "--max-steps", "1500", "--json", "-", "--stochastic",
                  module="training.rllib_evaluate")
    assert done.returncode == 0, done.stderr[-3000:]
    record = json.loads(done.stdout)
    assert record["steps"] <= 1500 and math.isfinite(record["normalized_cost"]) and record["load"] > 0


def test_policy_logits_are_rllibs_forward_inference(rllib_run):
    import torch

    policy, cfg, meta = rllib_scorer.load_policy(rllib_run)
    obs = ConsensusCore(cfg.env, n_copies=5).reset(seed=0)
    for _ in range(3):
        obs = np.abs(obs) + np.random.default_rng(0).random(obs.shape).astype(np.float32)
    ours = policy.logits(obs).reshape(-1, 2)
    x = rllib_config.normalise(policy.transform(obs).reshape(-1, OBS_DIM), np.asarray(meta["obs_filter"]["mean"]),
                        np.asarray(meta["obs_filter"]["std"]))
    with torch.inference_mode():
        theirs = policy.module.forward_inference({"obs": torch.as_tensor(x)})["action_dist_inputs"].numpy()
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)


def test_resume_continues_and_a_second_run_is_refused(rllib_run):
    done = _rllib("--output-dir", str(rllib_run), "--iterations", "2", "--resume", "--no-eval-after",
                  "--no-progress-bar")
    assert done.returncode == 0, done.stderr[-3000:]
    progress = [json.loads(line) for line in (rllib_run / "progress.jsonl").read_text().splitlines()]
    assert [p["iteration"] for p in progress] == [1, 2]
    assert progress[1]["agent_steps"] == 2 * progress[0]["agent_steps"]
    assert rllib_config.latest_checkpoint(rllib_run).name == "iter_000002"
    assert json.loads((rllib_run / "final" / "cnet.json").read_text())["iteration"] == 2
    refused = _rllib("--output-dir", str(rllib_run), "--iterations", "1", "--no-progress-bar", timeout=120)
    assert refused.returncode == 2 and "already holds a run" in refused.stderr and "Traceback" not in refused.stderr
    changed = _rllib("--output-dir", str(rllib_run), "--iterations", "3", "--resume", "--n-agents", "4",
                     timeout=120)
    assert changed.returncode == 2 and "n_agents" in changed.stderr
