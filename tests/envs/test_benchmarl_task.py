"""The BenchMARL task (cnet_env.envs.benchmarl_task), its trainer (training.benchmarl) and the scorer of its runs
(training.benchmarl_scorer).

Skipped without BenchMARL (the [benchmarl] extra: its own pins, docs/torchrl.md; the fifth venv of .ci/run runs
this file). The training runs are tiny (a few hundred frames): they check the plumbing (the task's specs, its
transforms, the dual step, the saved actor, the evaluation) exactly, not what the policy learns.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("benchmarl")

from tensordict import TensorDict  # noqa: E402
from torchrl.envs import Compose, TransformedEnv  # noqa: E402

from cnet_env.envs.benchmarl_features import policy_features, reward_scale  # noqa: E402
from cnet_env.envs.benchmarl_task import (  # noqa: E402
    CnetTask,
    CnetTaskClass,
    LoadPrice,
    PolicyFeatures,
    batch_load,
    consensus_task,
    set_transmit_prob,
)
from cnet_env.envs.torchrl_env import GROUP, ConsensusTorchRLEnv  # noqa: E402
from cnet_env.experiments.cli import UsageError  # noqa: E402
from cnet_env.experiments.files import DamagedFileError  # noqa: E402
from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from training import benchmarl as trainer  # noqa: E402
from training.benchmarl_scorer import (  # noqa: E402
    POLICY_FILE,
    BenchmarlBatchedPolicy,
    LoadedBenchmarlRun,
    load_benchmarl_run,
    save_layers,
)
from training.evaluate import main as evaluate_main  # noqa: E402
from training.run_kinds import load_trained  # noqa: E402

SYSTEM = {"n_agents": 3, "mac": "aloha", "tau": 0.1, "dt": 0.01, "max_cycles": 40}
#: a tiny run: 2 iterations of 8 copies × 20 steps
TINY = ["--n-agents", "3", "--max-cycles", "40", "--frames", "320", "--n-copies", "8", "--frames-per-batch", "160",
        "--minibatch-iters", "2", "--minibatch-size", "80", "--num-cells", "16", "16"]


def random_actions(td: TensorDict, rng: np.random.Generator, p: float = 0.2) -> TensorDict:
    shape = td[GROUP, "observation"].shape[:-1]
    td[GROUP, "action"] = torch.from_numpy((rng.random(shape) < p).astype(np.int64))
    return td


def test_task_describes_the_env() -> None:
    task = CnetTask.CONSENSUS.get_task(config=dict(SYSTEM))
    assert isinstance(task, CnetTaskClass) and task == consensus_task(dict(SYSTEM))
    env = task.get_env_fun(num_envs=5, continuous_actions=False, seed=3, device="cpu")()
    assert isinstance(env, ConsensusTorchRLEnv) and env.batch_size == torch.Size([5]) and env.n_agents == 3
    assert task.supports_discrete_actions() and not task.supports_continuous_actions()
    assert task.max_steps(env) == 40 and not task.has_render(env)
    assert task.group_map(env) == {GROUP: ["agent_0", "agent_1", "agent_2"]}
    assert set(task.observation_spec(env)[GROUP].keys()) == {"observation"}
    assert set(task.info_spec(env)[GROUP].keys()) == {"info"}
    assert task.state_spec(env) is None and task.action_mask_spec(env) is None
    action = task.action_spec(env)[GROUP, "action"]
    assert action.shape == torch.Size([3]) and action.space.n == 2
    with pytest.raises(ValueError, match="discrete actions"):
        task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")
    # the seed is the env's: the first episode is that of set_seed(3)
    reference = ConsensusTorchRLEnv(5, **SYSTEM)
    reference.set_seed(3)
    assert torch.equal(env.reset()[GROUP, "observation"], reference.reset()[GROUP, "observation"])


@pytest.mark.parametrize("config, match", [
    ({"target_load": 1.5}, "target_load"),
    ({"target_load": 0.5, "comm_cost": 0.1}, "not both"),
    ({"load_price_lr": 0.0}, "load_price_lr"),
    ({"n_agents": 1}, "n_agents"),
])
def test_bad_task_configs_are_refused(config: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        consensus_task({**SYSTEM, **config})
    with pytest.raises(TypeError, match="unexpected keyword argument 'speed'"):
        consensus_task({**SYSTEM, "speed": 2})


def test_transforms_are_the_features_and_the_scaled_reward() -> None:
    """The transformed env's observation is policy_features of the raw one (bit for bit) and its reward the raw
    reward times reward_scale (float32 multiplication, as RewardScaling computes it), over a reset and steps."""
    task = consensus_task(dict(SYSTEM))
    config = ConsensusConfig.from_kwargs(**SYSTEM)
    raw = task.get_env_fun(num_envs=4, continuous_actions=False, seed=7, device="cpu")()
    env = TransformedEnv(task.get_env_fun(num_envs=4, continuous_actions=False, seed=7, device="cpu")(),
                         Compose(*task.get_env_transforms(raw)))
    assert isinstance(env.transform[0], PolicyFeatures)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    td, td_raw = env.reset(), raw.reset()
    for _ in range(30):
        np.testing.assert_array_equal(td[GROUP, "observation"].numpy(),
                                      policy_features(td_raw[GROUP, "observation"].numpy(), config))
        td, td_raw = env.step(random_actions(td, rng_a)), raw.step(random_actions(td_raw, rng_b))
        scale = torch.tensor(reward_scale(config), dtype=torch.float32)
        assert torch.equal(td["next", GROUP, "reward"], td_raw["next", GROUP, "reward"] * scale)
        td, td_raw = td["next"], td_raw["next"]


def test_load_price_charges_starts_and_follows_the_load() -> None:
    task = consensus_task({**SYSTEM, "target_load": 0.3, "load_price_lr": 50.0, "load_price_init": 2.0})
    config = task.system
    env = TransformedEnv(task.get_env_fun(num_envs=6, continuous_actions=False, seed=0, device="cpu")(),
                         Compose(*task.get_env_transforms(task.get_env_fun(1, False, 0, "cpu")())))
    price = env.transform[-1]
    assert isinstance(price, LoadPrice) and price.price == 2.0 and price.target_load == 0.3
    raw = task.get_env_fun(num_envs=6, continuous_actions=False, seed=0, device="cpu")()
    td, td_raw = env.reset(), raw.reset()
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    charged = 0
    for _ in range(20):
        td, td_raw = env.step(random_actions(td, rng_a, 0.3)), raw.step(random_actions(td_raw, rng_b, 0.3))
        starts = td_raw["next", GROUP, "info", "starts"].unsqueeze(-1).float()
        scale = torch.tensor(reward_scale(config), dtype=torch.float32)
        expected = td_raw["next", GROUP, "reward"] * scale - (2.0 * config.tau / config.dt) * starts
        assert torch.equal(td["next", GROUP, "reward"], expected)
        charged += int(starts.sum())
        td, td_raw = td["next"], td_raw["next"]
    assert charged > 0  # the check above saw charges
    # the dual step: μ + lr·(load − target)·agent-steps/10⁶, never below 0
    assert price.dual_step(0.5, 10_000) == pytest.approx(2.0 + 50.0 * 0.2 * 0.01, rel=1e-15)
    assert price.dual_step(float("nan"), 10_000) == pytest.approx(2.1, rel=1e-15)
    assert price.dual_step(0.0, 10_000_000) == 0.0


def test_batch_load_counts_starts_per_unit_time() -> None:
    env = ConsensusTorchRLEnv(4, **SYSTEM)
    env.set_seed(2)
    rng = np.random.default_rng(5)
    batch = env.rollout(25, policy=lambda td: random_actions(td, rng, 0.1), break_when_any_done=False)
    starts = sum(int(s) for s in batch["next", GROUP, "info", "starts"][..., 0].flatten())
    assert starts > 0
    config = env.config
    assert batch_load(batch, config) == starts / (4 * 25 * config.dt) * config.tau


def tiny_run(tmp_path: Path, *extra: str) -> Path:
    run_dir = tmp_path / "run"
    summary = trainer.main([*TINY, "--output-dir", str(run_dir), *extra])
    assert summary["frames"] == 320 and summary["agent_steps"] == 960 and summary["iterations"] == 2
    return run_dir


@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_a_run_is_scored_by_training_evaluate(tmp_path: Path, algorithm: str, capsys: pytest.CaptureFixture[str]
                                              ) -> None:
    run_dir = tiny_run(tmp_path, "--algorithm", algorithm, "--target-load", "0.4")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["benchmarl"]["algorithm"] == algorithm and config["benchmarl"]["target_load"] == 0.4
    progress = json.loads((run_dir / "final" / "progress.json").read_text())
    # the dual step after each batch, from the batch's load (the callback's arithmetic)
    first, second = progress["history"]
    assert first["price_used"] == 0.0 and second["price_used"] == first["price"]
    for entry in (first, second):
        assert entry["price"] == max(0.0, entry["price_used"] + 20.0 * (entry["load"] - 0.4) * 480 / 1e6)
    run = load_trained(run_dir)
    assert isinstance(run, LoadedBenchmarlRun) and run.num_timesteps == 960 and run.iteration == 2
    assert run.target_load == 0.4 and run.env_config == ConsensusConfig.from_kwargs(**SYSTEM)
    capsys.readouterr()
    record = evaluate_main([str(run_dir), "--n-copies", "4", "--max-steps", "300", "--json", "-", "--seed", "3"])
    assert json.loads(capsys.readouterr().out) == record
    assert record["trainer"] == "benchmarl" and record["num_timesteps"] == 960 and record["n_copies"] == 4


def test_scorer_logits_are_the_actors(tmp_path: Path) -> None:
    """The scorer's network is BenchMARL's actor: the same logits on the same features, bit for bit, and its
    deterministic action the actor's (argmax)."""
    args = trainer.cli.parse(trainer.BenchmarlArgs, [*TINY, "--output-dir", str(tmp_path)], prog=trainer.PROG)
    system = trainer.check_args(args)
    experiment, _ = trainer.build_experiment(args, tmp_path, system)
    layers = trainer.actor_layers(experiment)
    assert [w.shape for w, _ in layers] == [(16, 9), (16, 16), (2, 16)]
    save_layers(tmp_path / POLICY_FILE, layers)
    (tmp_path / "progress.json").write_text(json.dumps({"agent_steps": 0, "iterations": 0}))
    (tmp_path / "config.json").write_text(json.dumps({"env": SYSTEM, "benchmarl": {
        "activation": trainer.activation_name(experiment)}}))
    run = load_benchmarl_run(tmp_path, str(tmp_path))
    env = ConsensusTorchRLEnv(8, **SYSTEM)
    env.set_seed(11)
    rng = np.random.default_rng(0)
    batch = env.rollout(30, policy=lambda td: random_actions(td, rng, 0.2), break_when_any_done=False)
    raw = batch[GROUP, "observation"]
    features = torch.from_numpy(policy_features(raw.numpy(), env.config))
    actor = experiment.policy
    with torch.no_grad():
        out = actor(TensorDict({GROUP: TensorDict({"observation": features}, batch_size=features.shape[:-1])},
                               batch_size=features.shape[:-2]))
    policy = run.policy(env.config, deterministic=True)
    assert isinstance(policy, BenchmarlBatchedPolicy)
    np.testing.assert_array_equal(policy.logits(raw.numpy()), out[GROUP, "logits"].numpy())
    np.testing.assert_array_equal(policy.act(raw.numpy()), out[GROUP, "logits"].argmax(-1).numpy() == 1)


def test_initial_transmit_prob_is_the_bias(tmp_path: Path) -> None:
    args = trainer.cli.parse(trainer.BenchmarlArgs, [*TINY, "--output-dir", str(tmp_path), "--init-transmit-prob",
                                                     "0.02"], prog=trainer.PROG)
    experiment, _ = trainer.build_experiment(args, tmp_path, trainer.check_args(args))
    bias = trainer.actor_layers(experiment)[-1][1]
    assert bias[0] == 0.0 and bias[1] == np.float32(math.log(0.02 / 0.98))
    with pytest.raises(ValueError, match="prob"):
        set_transmit_prob(experiment.policy[0].module[0], 1.0)


@pytest.mark.parametrize("argv, match", [
    (["--target-load", "1.5"], "target_load"),
    (["--frames", "0"], "--frames"),
    (["--frames-per-batch", "100"], "multiple of --n-copies"),
    (["--init-transmit-prob", "1"], "--init-transmit-prob"),
    (["--mac", "smoke"], "mac"),
])
def test_bad_options_are_one_line_errors(tmp_path: Path, argv: list[str], match: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(UsageError, match=match):
        trainer.main([*TINY, "--output-dir", str(tmp_path / "r"), *argv])
    assert "Traceback" not in capsys.readouterr().err
    assert not (tmp_path / "r" / "config.json").exists()


def test_damaged_policy_file_is_named(tmp_path: Path) -> None:
    (tmp_path / "final").mkdir()
    (tmp_path / "config.json").write_text(json.dumps({"env": SYSTEM, "benchmarl": {"activation": "torch.nn.Tanh"}}))
    (tmp_path / "final" / "progress.json").write_text(json.dumps({"agent_steps": 0, "iterations": 0}))
    save_layers(tmp_path / "final" / POLICY_FILE, [(np.zeros((4, 9), np.float32), np.zeros(4, np.float32))])
    with pytest.raises(DamagedFileError, match="2 logits"):
        load_benchmarl_run(tmp_path)
    (tmp_path / "final" / POLICY_FILE).write_bytes(b"not an npz")
    with pytest.raises(DamagedFileError, match="readable"):
        load_benchmarl_run(tmp_path)


def test_import_cnet_env_does_not_import_benchmarl() -> None:
    code = "import sys, cnet_env; assert not {'benchmarl', 'torchrl', 'torch'} & set(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True)
