"""Every face on general graphs: PettingZoo's and Gymnasium's API checkers, the package's determinism checks, the
SB3 VecEnv and the command-line flags.

``parallel_env(graph="ring", n_agents=8, mac="aloha")`` is the case the issue names; the other graphs and
channels make sure that hidden terminals, local sensing, the reuse schedule and per-reception coins all pass
through the checkers. The determinism helpers and the strict warning filter are the suite's
own (``tests/conftest.py``).
"""

from __future__ import annotations

import functools
import types
from dataclasses import dataclass
from typing import Annotated, Any

import gymnasium
import numpy as np
import pytest
from conftest import (
    action_sequence,
    assert_same,
    assert_same_copies,
    rewards_of,
    run_copies,
    run_parallel,
    strict_warnings,
)
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test

import cnet_env
from cnet_env import ENV_ID, ConsensusConfig

# (graph, channel) cases: τ = 3 steps so that packets overlap under random actions
from cnet_env.experiments import cli

CASES: dict[str, dict[str, Any]] = {
    "ring8_aloha": {"graph": "ring", "n_agents": 8, "mac": "aloha", "tau": 0.03, "dt": 0.01},
    "grid_csma": {"graph": "grid", "n_agents": 9, "mac": "csma", "tau": 0.03, "dt": 0.01, "backoff": 0.02},
    "star_bernoulli": {"graph": "star", "n_agents": 5, "mac": "bernoulli", "tau": 0.03, "dt": 0.01,
                       "loss_prob": 0.3},
    "geometric_tdma_reuse": {"graph": "random_geometric", "n_agents": 10, "radius": 0.5, "graph_seed": 1,
                             "mac": "tdma", "tdma_reuse": True, "tau": 0.03, "dt": 0.01, "slot": 0.05},
    "line_slotted_mixing": {"graph": "line", "n_agents": 4, "mac": "slotted_aloha", "tau": 0.03, "dt": 0.01,
                            "mixing": 0.5, "cost_graph": "communication"},
    "explicit_ideal": {"graph": "edges:0-1,1-2,2-3,3-0,0-2", "n_agents": 4, "mac": "ideal", "tau": 0.03,
                       "dt": 0.01},
}
N_STEPS = 400


def test_the_named_case_is_a_graph() -> None:
    env = cnet_env.parallel_env(**CASES["ring8_aloha"])
    assert env.core.topology.name == "graph" and len(env.possible_agents) == 8


@pytest.mark.parametrize("case", sorted(CASES))
def test_parallel_api(case: str) -> None:
    with strict_warnings():
        parallel_api_test(cnet_env.parallel_env(**CASES[case]), num_cycles=250)


@pytest.mark.parametrize("case", ["ring8_aloha", "grid_csma", "geometric_tdma_reuse"])
def test_aec_api_max_cycles_and_render(case: str, capsys: pytest.CaptureFixture[str]) -> None:
    with strict_warnings():
        api_test(cnet_env.env(**CASES[case]), num_cycles=200)
        max_cycles_test(types.SimpleNamespace(parallel_env=functools.partial(cnet_env.parallel_env, **CASES[case]),
                                              env=functools.partial(cnet_env.env, **CASES[case])))
        render_test(functools.partial(cnet_env.env, **CASES[case]))
    assert capsys.readouterr().out


@pytest.mark.parametrize("case", ["ring8_aloha", "star_bernoulli", "line_slotted_mixing"])
def test_gymnasium_check_env(case: str) -> None:
    with strict_warnings():
        gymnasium_check_env(gymnasium.make(ENV_ID, **CASES[case]).unwrapped)


@pytest.mark.parametrize("case", sorted(CASES))
def test_parallel_env_episode_is_reproducible(case: str) -> None:
    """The package's determinism checks (tests/sim/test_determinism.py) on a graph: same seed and actions, the same
    episode bit for bit; another seed, other rewards at every step; reset(seed) then unseeded resets repeat."""
    config = CASES[case]
    n = config["n_agents"]
    actions = action_sequence(N_STEPS, n, seed=1)
    first = run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **config), actions, seed=42)
    assert len(first) == N_STEPS + 1
    assert_same(first, run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **config), actions, seed=42))
    totals = {key: sum(entry[4]["agent_0"][key] for entry in first[1:])
              for key in ("starts", "missed_receptions", "receptions")}
    assert totals["starts"] > 15 and totals["receptions"] > 0
    assert (totals["missed_receptions"] > 0) == (config["mac"] not in ("ideal", "tdma"))
    other = run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **config), actions, seed=43)
    assert not np.any(rewards_of(other) == rewards_of(first))
    env = cnet_env.parallel_env(max_cycles=150, **config)
    seeded = run_parallel(env, actions[:150], seed=9)
    after = run_parallel(env, actions[:150], seed=None)
    assert_same(seeded, run_parallel(env, actions[:150], seed=9))
    assert_same(after, run_parallel(env, actions[:150], seed=None))
    assert not np.any(rewards_of(after) == rewards_of(seeded))


@pytest.mark.parametrize("case", ["ring8_aloha", "star_bernoulli", "grid_csma"])
def test_copies_are_independent_and_observations_stay_in_their_space(case: str) -> None:
    """The package's check that copy i does not depend on the copies beside it (run_copies, assert_same_copies
    of tests/sim/test_determinism.py); observations stay in their space and are not aliased to internal buffers."""
    config = ConsensusConfig(**CASES[case])
    n = config.n_agents
    copy_actions = np.stack([action_sequence(300, n, seed=100 + i) for i in range(3)], axis=1)
    runs = {n_copies: run_copies(config, n_copies, copy_actions) for n_copies in (1, 3, 7)}
    assert_same_copies(runs[1], runs[3], 1)
    assert_same_copies(runs[3], runs[7], 3)
    env = cnet_env.parallel_env(**CASES[case])
    obs, _ = env.reset(seed=0)
    space = env.observation_space("agent_0")
    for step_actions in copy_actions[:100, 0]:
        before = {a: o.copy() for a, o in obs.items()}
        obs, *_ = env.step({a: int(v) for a, v in zip(env.possible_agents, step_actions, strict=True)})
        assert all(o in space for o in obs.values())
        assert all(not np.shares_memory(before[a], o) for a, o in obs.items())
    assert env.state() in env.state_space


def test_vec_env_on_a_graph() -> None:
    pytest.importorskip("stable_baselines3", reason="stable-baselines3 (the train extra) is not installed")
    from cnet_env.envs.vec_env import ConsensusVecEnv

    vec = ConsensusVecEnv(n_copies=3, **CASES["grid_csma"], max_cycles=50)
    vec.seed(0)
    obs = vec.reset()
    assert obs.shape == (27, 9)
    for _ in range(60):
        obs, rewards, dones, infos = vec.step(np.random.default_rng(0).integers(0, 2, 27))
        assert obs.shape == (27, 9) and np.isfinite(rewards).all()
        assert {"receptions", "missed_receptions"} <= set(infos[0])
    stats = vec.pop_stats()  # rates per reception on a graph: collisions are counted per reception there
    assert 0 < stats["collision_rate"] <= stats["reception_loss_rate"] <= 1


@dataclass
class Options:
    """Options of a test command."""

    system: Annotated[ConsensusConfig, cli.Flat] = ConsensusConfig()


def test_graph_flags_on_the_command_line() -> None:
    argv = ["--n-agents", "16", "--graph", "grid", "--graph-shape", "2", "8", "--mac", "tdma", "--tdma-reuse",
            "--mixing", "0.5", "--cost-graph", "communication"]
    parsed = cli.parse(Options, argv, prog="t").system
    assert parsed == ConsensusConfig(n_agents=16, graph="grid", graph_shape=(2, 8), mac="tdma", tdma_reuse=True,
                                     mixing=0.5, cost_graph="communication")
    explicit = cli.parse(Options, ["--n-agents", "4", "--graph", "edges:0-1,1-2,2-3"], prog="t").system
    assert explicit.graph_edges == ((0, 1), (1, 2), (2, 3))
    # a config's constructor keywords rebuild it, explicit graphs included
    assert ConsensusConfig(**cli.config_kwargs(explicit)) == explicit
