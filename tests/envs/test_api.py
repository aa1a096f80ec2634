"""The PettingZoo and Gymnasium faces pass their libraries' own API checkers, on every channel.

PettingZoo's and Gymnasium's checkers report many problems only as warnings, so these tests turn every
``UserWarning`` into an error, except the two the environment causes on purpose: the noise entries of the
observation (``e_i``, ``e_i`` at step start) and the times since the last start/arrival are unbounded, so their
``Box`` bounds are ±inf and the checkers say "probably too low/high".
"""

from __future__ import annotations

import functools
import types

import gymnasium
import numpy as np
import pettingzoo
import pytest
from conftest import CHANNEL_CONFIGS, strict_warnings
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test

import cnet_env
from cnet_env import ENV_ID, MAC_NAMES, OBS_DIM


def test_channel_configs_cover_every_channel() -> None:
    assert set(CHANNEL_CONFIGS) == set(MAC_NAMES)


def channel_module(mac: str) -> types.SimpleNamespace:
    """A module-like object with ``parallel_env`` / ``env`` for one channel, as ``max_cycles_test`` expects."""
    return types.SimpleNamespace(
        parallel_env=functools.partial(cnet_env.parallel_env, **CHANNEL_CONFIGS[mac]),
        env=functools.partial(cnet_env.env, **CHANNEL_CONFIGS[mac]),
    )


# ---------------------------------------------------------------------------------------------- PettingZoo
@pytest.mark.parametrize("mac", MAC_NAMES)
@pytest.mark.parametrize("n_agents", [2, 4])
def test_parallel_api(mac: str, n_agents: int) -> None:
    env = cnet_env.parallel_env(n_agents=n_agents, **CHANNEL_CONFIGS[mac])
    with strict_warnings():
        parallel_api_test(env, num_cycles=250)


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_aec_api(mac: str) -> None:
    env = cnet_env.env(**CHANNEL_CONFIGS[mac])
    with strict_warnings():
        api_test(env, num_cycles=250)


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_max_cycles(mac: str) -> None:
    with strict_warnings():
        max_cycles_test(channel_module(mac))


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_render_api(mac: str, capsys: pytest.CaptureFixture[str]) -> None:
    with strict_warnings():
        render_test(functools.partial(cnet_env.env, **CHANNEL_CONFIGS[mac]))
    assert capsys.readouterr().out, "human rendering printed nothing"


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_parallel_and_aec_faces_agree(mac: str) -> None:
    """The AEC form is the parallel env stepped agent by agent: same seed and actions, same rewards and obs."""
    n_steps = 60
    rng = np.random.default_rng(7)
    actions = rng.random((n_steps, 3)) < 0.3
    par = cnet_env.parallel_env(n_agents=3, max_cycles=n_steps, **CHANNEL_CONFIGS[mac])
    aec = cnet_env.env(n_agents=3, max_cycles=n_steps, **CHANNEL_CONFIGS[mac])
    par.reset(seed=11)
    aec.reset(seed=11)
    for k in range(n_steps):
        obs, rewards, _, _, infos = par.step({f"agent_{i}": int(actions[k, i]) for i in range(3)})
        for i in range(3):
            assert aec.agent_selection == f"agent_{i}"
            aec.step(int(actions[k, i]))
        for agent in par.possible_agents:
            assert aec.rewards[agent] == rewards[agent]
            assert aec.infos[agent] == infos[agent]
            if aec.agents:
                np.testing.assert_array_equal(aec.observe(agent), obs[agent])
    assert not par.agents
    assert all(aec.truncations.values()) and not any(aec.terminations.values())


def test_parallel_env_spaces_and_infos() -> None:
    env = cnet_env.parallel_env(n_agents=4, mac="tdma", max_cycles=5)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    for agent in env.possible_agents:
        assert env.action_space(agent) == gymnasium.spaces.Discrete(2)
        assert env.observation_space(agent).shape == (OBS_DIM,)
        assert env.observation_space(agent).dtype == np.float32
    assert env.state_space.shape == (4 + 4 * OBS_DIM,)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == set(env.possible_agents)
    assert env.state() in env.state_space
    _, rewards, terminations, truncations, infos = env.step(dict.fromkeys(env.agents, 1))
    keys = {"cost", "attempts", "starts", "deliveries", "losses", "collisions", "refusals", "deferrals",
            "receptions", "missed_receptions"}
    keys |= {"started", "refused", "delivered", "lost"}
    for agent in env.possible_agents:
        assert set(infos[agent]) == keys
        assert rewards[agent] == rewards["agent_0"]  # a team reward
        assert terminations[agent] is False and truncations[agent] is False
    assert infos["agent_0"]["attempts"] == 4
    assert infos["agent_0"]["starts"] == 1 and infos["agent_0"]["started"] is True  # agent_0 owns slot 0
    assert infos["agent_1"]["refused"] is True and infos["agent_0"]["refusals"] == 3


@pytest.mark.skipif(
    not hasattr(pettingzoo, "parallel_registry"), reason="this PettingZoo (< 1.27) has no environment registry"
)
def test_pettingzoo_registry() -> None:
    """``pettingzoo.make`` (PettingZoo >= 1.27) builds both forms from the id registered on import."""
    assert ENV_ID in pettingzoo.parallel_registry and ENV_ID in pettingzoo.aec_registry
    par = pettingzoo.make("parallel", ENV_ID, n_agents=4, mac="tdma")
    assert isinstance(par, pettingzoo.ParallelEnv) and isinstance(par, cnet_env.ConsensusParallelEnv)
    assert par.config.n_agents == 4 and par.config.mac == "tdma"
    aec = pettingzoo.make("aec", ENV_ID, n_agents=2)
    assert isinstance(aec, pettingzoo.AECEnv) and aec.possible_agents == ["agent_0", "agent_1"]
    # max_cycles given to make reaches the env
    short = pettingzoo.make("parallel", ENV_ID, max_cycles=5)
    short.reset(seed=0)
    for k in range(5):
        _, _, _, truncations, _ = short.step(dict.fromkeys(short.agents, 0))
        assert all(truncations.values()) == (k == 4)
    with strict_warnings():
        parallel_api_test(pettingzoo.make("parallel", ENV_ID, mac="slotted_aloha"), num_cycles=200)


# ---------------------------------------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("mac", MAC_NAMES)
def test_gymnasium_check_env(mac: str) -> None:
    env = gymnasium.make(ENV_ID, **CHANNEL_CONFIGS[mac])
    with strict_warnings():
        gymnasium_check_env(env.unwrapped)


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_sb3_check_env(mac: str) -> None:
    # imported here: stable_baselines3 imports torch, which would slow down collecting every test
    pytest.importorskip("stable_baselines3", reason="stable-baselines3 (the train extra) is not installed")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gymnasium.make(ENV_ID, **CHANNEL_CONFIGS[mac])
    with strict_warnings():
        sb3_check_env(env.unwrapped, warn=True)


@pytest.mark.parametrize("n_agents", [2, 3, 5])
def test_gymnasium_make(n_agents: int) -> None:
    env = gymnasium.make(ENV_ID, n_agents=n_agents, mac="aloha", max_cycles=7)
    assert env.action_space == gymnasium.spaces.MultiBinary(n_agents)
    assert env.observation_space.shape == (n_agents + n_agents * OBS_DIM,)
    obs, reset_info = env.reset(seed=3)
    assert obs in env.observation_space
    # the reset info has the keys of a step's info, with nothing counted yet
    assert reset_info["cost"] == 0.0 and all(reset_info[key] == 0 for key in cnet_env.sim.core.COUNTER_KEYS)
    assert all(reset_info[key].shape == (n_agents,) and not reset_info[key].any() for key in ("started", "lost"))
    for k in range(7):
        action = np.zeros(n_agents, dtype=np.int8)
        action[k % n_agents] = 1
        obs, reward, terminated, truncated, info = env.step(action)
        assert obs in env.observation_space
        assert isinstance(reward, float) and reward < 0  # comm_cost = 0: the reward is minus a positive cost
        assert terminated is False and truncated == (k == 6)
        assert info["attempts"] == 1 and info["cost"] == pytest.approx(-reward, rel=1e-12)
        assert info["started"].shape == (n_agents,)
        assert info.keys() == reset_info.keys()
    env.close()
