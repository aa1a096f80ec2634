"""The TorchRL face (:mod:`cnet_env.envs.torchrl_env`): specs, the core's trajectory, seeding and refused input.

Needs the ``[torchrl]`` extra; skipped where torchrl is not installed (the main CI venv may lack it).

The env runs the very computation of :class:`~cnet_env.sim.core.ConsensusCore` and only converts its arrays, so
its trajectory is compared with the core's for equality (0 ulps), stricter than the few ulps the standards
allow.
"""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.envs.utils import check_env_specs  # noqa: E402

import cnet_env  # noqa: E402
from cnet_env.envs.pettingzoo_env import AGENT_FLAG_KEYS  # noqa: E402
from cnet_env.envs.torchrl_env import GROUP, ConsensusTorchRLEnv  # noqa: E402
from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from cnet_env.sim.core import COUNTER_KEYS, ConsensusCore, StepResult  # noqa: E402
from cnet_env.sim.streams import EpisodeSeeds  # noqa: E402

SYSTEMS: dict[str, dict[str, Any]] = {
    "aloha": {"mac": "aloha", "n_agents": 4},
    "tdma": {"mac": "tdma", "n_agents": 3},
    "csma": {"mac": "csma", "n_agents": 4},
    "ring": {"mac": "aloha", "n_agents": 5, "graph": "ring"},
}


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_check_env_specs(name: str) -> None:
    # max_cycles=2 < the check's 3-step rollout: the truncation and the automatic reset are checked too
    env = ConsensusTorchRLEnv(6, max_cycles=2, **SYSTEMS[name])
    check_env_specs(env, seed=1, break_when_any_done="both")


@pytest.mark.parametrize("options", [{"state": True}, {"categorical_actions": False, "dtype": torch.float64},
                                     {"n_copies": 1}], ids=["state", "onehot-float64", "one-copy"])
def test_check_env_specs_options(options: dict[str, Any]) -> None:
    env = ConsensusTorchRLEnv(**{"n_copies": 3, **options}, max_cycles=2, mac="slotted_aloha")
    check_env_specs(env, seed=2, break_when_any_done="both")


def transmit(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    # dense enough (30 %) that every counter and flag moves within a few steps
    return (rng.random(shape) < 0.3).astype(np.int64)


def assert_step_equal(td: Any, result: StepResult, obs: np.ndarray, dtype: torch.dtype) -> None:
    group = td[GROUP]
    n = obs.shape[1]
    assert torch.equal(group["observation"], torch.from_numpy(obs))
    expected_reward = torch.from_numpy(result.reward).to(dtype)[:, None, None].expand(-1, n, 1)
    assert torch.equal(group["reward"], expected_reward)
    assert torch.equal(group["info", "cost"], torch.from_numpy(result.cost).to(dtype)[:, None].expand(-1, n))
    for key in COUNTER_KEYS:
        expected = torch.from_numpy(getattr(result, key).copy())[:, None].expand(-1, n)
        assert torch.equal(group["info", key], expected), key
    for key in AGENT_FLAG_KEYS:
        assert torch.equal(group["info", key], torch.from_numpy(getattr(result, key).copy())), key


@pytest.mark.parametrize("name", ["aloha", "csma", "ring"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_trajectory_is_the_cores(name: str, dtype: torch.dtype) -> None:
    """Same seed, same actions: the env's observations, rewards, counters, flags and states are the core's,
    over two episodes (the second from the seed's sequence after the automatic reset at the horizon)."""
    n_copies, horizon, seed = 5, 6, 123
    config = ConsensusConfig(max_cycles=horizon, **SYSTEMS[name])
    env = ConsensusTorchRLEnv(n_copies, dtype=dtype, max_cycles=horizon, **SYSTEMS[name])
    core = ConsensusCore(config, n_copies)
    seeds = EpisodeSeeds()
    env.set_seed(seed)
    td = env.reset()
    obs = core.reset(seed=seeds.next(seed))
    assert torch.equal(td[GROUP, "observation"], torch.from_numpy(obs))
    rng = np.random.default_rng(7)
    for step in range(2 * horizon):
        actions = transmit(rng, (n_copies, config.n_agents))
        td[GROUP, "action"] = torch.from_numpy(actions)
        stepped, td = env.step_and_maybe_reset(td)
        result = core.step(actions)
        assert_step_equal(stepped["next"], result, core.observe(), dtype)
        done = (step + 1) % horizon == 0
        assert stepped["next", "truncated"].eq(done).all() and stepped["next", GROUP, "done"].eq(done).all()
        assert not stepped["next", "terminated"].any() and not stepped["next", GROUP, "terminated"].any()
        if done:  # the env has reset itself (step_and_maybe_reset): the next episode of the seed's sequence
            obs = core.reset(seed=seeds.next(None))
            assert torch.equal(td[GROUP, "observation"], torch.from_numpy(obs))
            assert not td["done"].any() and td[GROUP, "info", "starts"].eq(0).all()
        np.testing.assert_array_equal(env.core.x, core.x)
        np.testing.assert_array_equal(env.core.e, core.e)


def test_copy_zero_is_the_parallel_env() -> None:
    seed, steps = 11, 30
    env = ConsensusTorchRLEnv(3, mac="csma", n_agents=3)
    td = env.reset(seed=seed)  # the keyword form of set_seed
    parallel = cnet_env.parallel_env(mac="csma", n_agents=3)
    obs, _ = parallel.reset(seed=seed)
    rng = np.random.default_rng(3)
    for _ in range(steps):
        np.testing.assert_array_equal(td[GROUP, "observation"][0].numpy(), np.stack([obs[a] for a in parallel.agents]))
        actions = transmit(rng, (3, 3))
        td[GROUP, "action"] = torch.from_numpy(actions)
        stepped, td = env.step_and_maybe_reset(td)
        obs, rewards, *_ = parallel.step({a: int(actions[0, i]) for i, a in enumerate(parallel.agents)})
        assert stepped["next", GROUP, "reward"][0, 0, 0].item() == np.float32(rewards["agent_0"])


def test_seeding() -> None:
    env = ConsensusTorchRLEnv(4, max_cycles=5)

    def first_episode(seed: int | None) -> torch.Tensor:
        if seed is not None:
            env.set_seed(seed)
        quiet = torch.zeros(4, 3, dtype=torch.int64)  # fixed actions: rollout's default draws them from torch's RNG
        rollout = env.rollout(5, break_when_any_done=False, policy=lambda td: td.set((GROUP, "action"), quiet))
        return rollout["next", GROUP, "observation"]

    same = first_episode(5)
    assert torch.equal(same, first_episode(5))
    assert not torch.equal(same, first_episode(None))  # the next episode of seed 5's sequence
    assert not torch.equal(same, first_episode(6))
    assert env.set_seed(5) != 5  # TorchRL's contract: the seed for a next env, derived from this one


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torchrl.collectors warns of its own deprecated classes
def test_collector_batches() -> None:
    from torchrl.collectors import Collector

    env = ConsensusTorchRLEnv(4, n_agents=3, max_cycles=3)
    collector = Collector(env, None, frames_per_batch=4 * 6, total_frames=4 * 6)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == torch.Size([4, 6])
    truncated = batch["next", "truncated"].squeeze(-1)
    assert truncated[:, [2, 5]].all() and truncated.sum() == 8
    assert (batch["collector", "traj_ids"][:, :3] != batch["collector", "traj_ids"][:, 3:]).all()


def test_step_proc_data_skip_changes_nothing() -> None:
    # the override returns _step's output unchanged; the base method (run_type_checks=True) must agree with it
    outputs = []
    for checks in (False, True):
        env = ConsensusTorchRLEnv(3, mac="tdma")
        env.run_type_checks = checks
        env.set_seed(9)
        outputs.append(env.rollout(4, break_when_any_done=False, policy=lambda td: td.set(
            (GROUP, "action"), torch.ones(3, 3, dtype=torch.int64))))
    fast, checked = outputs
    assert set(fast.keys(True, True)) == set(checked.keys(True, True))
    assert (fast == checked).all()


def test_device_and_dtype() -> None:
    env = ConsensusTorchRLEnv(2, device="cpu", dtype=torch.float64, state=True)
    td = env.rand_step(env.reset())
    assert td.device == torch.device("cpu")
    assert td["next", GROUP, "reward"].dtype == torch.float64 and td["next", "state"].dtype == torch.float64
    assert td["next", GROUP, "observation"].dtype == torch.float32
    assert td["next", GROUP, "info", "starts"].dtype == torch.int64
    assert td["next", "state"].shape == (2, 3 + 3 * cnet_env.OBS_DIM)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_device_gives_the_cpu_trajectory() -> None:
    tds = []
    for device in ("cpu", "cuda"):
        env = ConsensusTorchRLEnv(3, device=device)
        env.set_seed(4)
        tds.append(env.rollout(5, break_when_any_done=False).to("cpu"))
    assert (tds[0] == tds[1]).all()


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"n_copies": 0}, ValueError, "n_copies must be >= 1"),
    ({"n_copies": 2.5}, TypeError, "n_copies must be an int"),
    ({"dtype": torch.int32}, ValueError, "dtype must be torch.float32 or torch.float64"),
    ({"device": "no-such-device"}, ValueError, "device must be a torch device"),
    ({"categorical_actions": 1}, TypeError, "categorical_actions must be a bool"),
    ({"state": "yes"}, TypeError, "state must be a bool"),
    ({"render_mode": "human"}, ValueError, "render_mode must be None"),
    ({"mac": "carrier-pigeon"}, ValueError, "mac must be one of"),
    ({"no_such_option": 1}, TypeError, "unexpected keyword argument"),
])
def test_bad_arguments_are_refused(kwargs: dict[str, Any], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        ConsensusTorchRLEnv(**kwargs)


def test_bad_calls_are_refused() -> None:
    env = ConsensusTorchRLEnv(2, n_agents=3)
    td = env.reset()
    with pytest.raises(ValueError, match=r"must have shape \(2, 3\)"):
        env.step(td.clone().set((GROUP, "action"), torch.zeros(2, 3, 1, dtype=torch.int64)))
    with pytest.raises(ValueError, match="must be 0 .silent. or 1 .transmit."):
        env.step(td.clone().set((GROUP, "action"), torch.full((2, 3), 2)))
    with pytest.raises(ValueError, match="seed must be a non-negative int"):
        env.set_seed(-1)
    with pytest.raises(TypeError, match="seed must be None, a non-negative int"):
        env.reset(seed="1")
    with pytest.raises(TypeError, match="unexpected keyword arguments"):
        env.reset(options={})
    partial = td.clone().set("_reset", torch.tensor([[True], [False]]))
    with pytest.raises(ValueError, match="resets all 2 copies together"):
        env.reset(partial)
    onehot = ConsensusTorchRLEnv(2, n_agents=3, categorical_actions=False)
    td = onehot.reset()
    with pytest.raises(ValueError, match="one-hot vectors"):
        onehot.step(td.set((GROUP, "action"), torch.ones(2, 3, 2, dtype=torch.int64)))


def test_import_cnet_env_does_not_import_torchrl() -> None:
    code = "import sys, cnet_env; assert not {'torch', 'torchrl', 'tensordict'} & set(sys.modules), sys.modules.keys()"
    subprocess.run([sys.executable, "-c", code], check=True)
