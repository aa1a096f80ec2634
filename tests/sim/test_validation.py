"""Bad input is refused with a ValueError/TypeError that names the parameter, on every face.

Each face (PettingZoo parallel and AEC, ``gymnasium.make``, :class:`ConsensusConfig` built directly or through
``from_kwargs``, :class:`ConsensusCore`) gets every out-of-domain value; the error must name the offending
parameter (the message is matched with ``pytest.raises(match=...)``). Bad actions, wrong agent names and calls
out of order are checked separately.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
import pytest

import cnet_env
from cnet_env import ENV_ID, MAC_NAMES, ConsensusConfig, ConsensusCore


def make_gym(**kwargs: Any) -> Any:
    return gymnasium.make(ENV_ID, **kwargs)


def make_core(**kwargs: Any) -> ConsensusCore:
    return ConsensusCore(ConsensusConfig(**kwargs), n_copies=2)


FACES: dict[str, Callable[..., Any]] = {
    "parallel_env": cnet_env.parallel_env,
    "aec_env": cnet_env.env,
    "gymnasium.make": make_gym,
    "ConsensusConfig": ConsensusConfig,
    "ConsensusConfig.from_kwargs": ConsensusConfig.from_kwargs,
    "ConsensusCore": make_core,
}

FLOAT_PARAMETERS = ("tau", "dt", "slot", "loss_prob", "comm_cost")

# (kwargs, expected exception type(s), regex the message must match: the parameter's name, mostly its domain)
BAD_CONFIGS: list[tuple[dict[str, Any], type[Exception] | tuple[type[Exception], ...], str]] = [
    ({"n_agents": 1}, ValueError, r"n_agents.*>= 2"),
    ({"n_agents": 0}, ValueError, r"n_agents.*>= 2"),
    ({"n_agents": -3}, ValueError, r"n_agents.*>= 2"),
    ({"n_agents": 2.5}, TypeError, r"n_agents.*integer"),
    ({"n_agents": 3.0}, TypeError, r"n_agents.*integer"),
    ({"n_agents": "3"}, TypeError, r"n_agents.*integer"),
    ({"n_agents": True}, TypeError, r"n_agents.*integer"),
    ({"n_agents": None}, TypeError, r"n_agents.*integer"),
    ({"n_agents": math.nan}, TypeError, r"n_agents.*integer"),
    ({"tau": 0.0}, ValueError, r"tau.*> 0"),
    ({"tau": -0.1}, ValueError, r"tau.*> 0"),
    ({"tau": 0.015, "dt": 0.01}, ValueError, r"tau.*whole number of steps"),
    ({"tau": 0.005, "dt": 0.01}, ValueError, r"tau.*whole number of steps"),
    ({"tau": "0.1"}, TypeError, r"tau.*real number"),
    ({"dt": 0.0}, ValueError, r"dt.*> 0"),
    ({"dt": -0.01}, ValueError, r"dt.*> 0"),
    ({"dt": None}, TypeError, r"dt.*real number"),
    ({"mac": "csma_cd"}, ValueError, r"mac.*one of"),
    ({"mac": "ALOHA"}, ValueError, r"mac.*one of"),
    ({"mac": None}, ValueError, r"mac.*one of"),
    ({"mac": 3}, ValueError, r"mac.*one of"),
    ({"mac": "tdma", "slot": 0.05, "tau": 0.1}, ValueError, r"slot.*>= tau"),
    ({"mac": "tdma", "slot": 0.155, "tau": 0.1, "dt": 0.01}, ValueError, r"slot.*whole number of steps"),
    ({"mac": "tdma", "slot": 0.0}, ValueError, r"slot.*whole number of steps"),
    ({"mac": "tdma", "slot": -0.2}, ValueError, r"slot.*whole number of steps"),
    ({"loss_prob": -0.1}, ValueError, r"loss_prob.*\[0, 1\)"),
    ({"loss_prob": 1.0}, ValueError, r"loss_prob.*\[0, 1\)"),
    ({"loss_prob": 1.5}, ValueError, r"loss_prob.*\[0, 1\)"),
    ({"comm_cost": -1.0}, ValueError, r"comm_cost.*>= 0"),
    ({"comm_cost": -1e-9}, ValueError, r"comm_cost.*>= 0"),
    ({"max_cycles": 0}, ValueError, r"max_cycles.*>= 1"),
    ({"max_cycles": -5}, ValueError, r"max_cycles.*>= 1"),
    ({"max_cycles": 10.0}, TypeError, r"max_cycles.*integer"),
    ({"max_cycles": "10"}, TypeError, r"max_cycles.*integer"),
    ({"render_mode": "rgb"}, ValueError, r"render_mode"),
    *[
        ({name: value, "mac": "tdma"}, ValueError, rf"{name}.*finite")
        for name in FLOAT_PARAMETERS
        for value in (math.nan, math.inf, -math.inf)
    ],
]


def case_id(case: tuple[dict[str, Any], Any, str]) -> str:
    return ",".join(f"{k}={v!r}" for k, v in case[0].items())


@pytest.mark.filterwarnings("ignore:.*render_mode='rgb' that is not in the possible render_modes")
@pytest.mark.parametrize("face", list(FACES))
@pytest.mark.parametrize("kwargs, error, pattern", BAD_CONFIGS, ids=[case_id(c) for c in BAD_CONFIGS])
def test_bad_config_is_refused(face: str, kwargs: dict[str, Any], error: type[Exception], pattern: str) -> None:
    with pytest.raises(error, match=pattern):
        FACES[face](**kwargs)


@pytest.mark.parametrize("face", list(FACES))
@pytest.mark.parametrize("keyword", ["foo", "n_agent", "tau_steps", "seed"])
def test_unknown_keyword_is_refused(face: str, keyword: str) -> None:
    # tau_steps is derived (init=False): not a user parameter either
    with pytest.raises(TypeError, match=keyword):
        FACES[face](**{keyword: 1})


@pytest.mark.parametrize("face", list(FACES))
def test_good_config_is_accepted(face: str) -> None:
    """The boundary values of every domain are legal (so the checks above are not refusing everything)."""
    FACES[face](n_agents=2, mac="tdma", tau=0.03, dt=0.01, slot=0.03, loss_prob=0.0, comm_cost=0.0, max_cycles=1)
    FACES[face](n_agents=np.int64(3), mac="bernoulli", tau=0.3, dt=0.1, loss_prob=0.999, comm_cost=2)


def test_derived_steps() -> None:
    config = ConsensusConfig(tau=0.3, dt=0.1, slot=0.7, mac="tdma")  # 0.3/0.1 is 2.9999999999999996 in floats
    assert (config.tau_steps, config.slot_steps) == (3, 7)
    assert config.load == pytest.approx(3 / 7)
    assert ConsensusConfig(tau=0.2, dt=0.1).slot_steps == 2  # slot defaults to τ
    assert ConsensusConfig(mac="aloha").load is None


@pytest.mark.parametrize("n_copies, error", [(0, ValueError), (-1, ValueError), (1.5, TypeError), (True, TypeError)])
def test_core_n_copies(n_copies: Any, error: type[Exception]) -> None:
    with pytest.raises(error, match="n_copies"):
        ConsensusCore(ConsensusConfig(), n_copies=n_copies)


@pytest.mark.parametrize("seed, error", [(-1, ValueError), ("a", TypeError), (1.5, TypeError)])
def test_bad_seed(seed: Any, error: type[Exception]) -> None:
    with pytest.raises(error, match="seed"):
        cnet_env.parallel_env().reset(seed=seed)
    with pytest.raises(error, match="seed"):
        ConsensusCore(ConsensusConfig()).reset(seed=seed)
    # the Gymnasium face: gymnasium.Env.reset refuses it first, with Gymnasium's own error type
    with pytest.raises(gymnasium.error.Error, match="Seed"):
        gymnasium.make(ENV_ID).unwrapped.reset(seed=seed)


# ---------------------------------------------------------------------------------------------- actions
class _IndexOne:
    """Not a number, but ``operator.index`` gives 1 (``bytes([x])`` would take it: the env's fast path must not)."""

    def __index__(self) -> int:
        return 1

    def __repr__(self) -> str:
        return "_IndexOne()"


BAD_ACTIONS: list[tuple[Any, type[Exception]]] = [
    (2, ValueError),
    (-1, ValueError),
    (256, ValueError),  # one byte would wrap it or fail: the fast path leaves it to the per-agent check
    (np.uint8(2), ValueError),
    (_IndexOne(), TypeError),
    (0.5, ValueError),
    (math.nan, ValueError),
    ("1", TypeError),
    (None, TypeError),
    (np.array([0, 1]), TypeError),
    ([1], TypeError),
]


@pytest.mark.parametrize("mac", MAC_NAMES)
@pytest.mark.parametrize("action, error", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_parallel_bad_action(mac: str, action: Any, error: type[Exception]) -> None:
    env = cnet_env.parallel_env(mac=mac)
    env.reset(seed=0)
    actions = {"agent_0": 0, "agent_1": action, "agent_2": 1}
    with pytest.raises(error, match=r"action of agent_1"):
        env.step(actions)


@pytest.mark.parametrize("action, error", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_aec_bad_action(action: Any, error: type[Exception]) -> None:
    """The AEC form collects a cycle of actions and steps the parallel env on the last one: the error comes then."""
    env = cnet_env.env()
    env.reset(seed=0)
    with pytest.raises(error, match=r"action of agent_0"):
        env.step(action)
        env.step(0)
        env.step(0)


@pytest.mark.parametrize("action", [True, False, 1, 0, np.int32(1), np.int64(0), np.array(1), np.bool_(True),
                                    np.uint8(1), np.int8(0)])
def test_parallel_good_action_forms(action: Any) -> None:
    env = cnet_env.parallel_env(mac="ideal")
    env.reset(seed=0)
    _, _, _, _, infos = env.step(dict.fromkeys(env.agents, action))
    assert infos["agent_0"]["attempts"] == 3 * int(bool(action))


@pytest.mark.parametrize(
    "action, error, pattern",
    [
        ([0, 2, 0], ValueError, r"actions must be 0"),
        ([0, -1, 0], ValueError, r"actions must be 0"),
        ([0, 0.5, 0], ValueError, r"actions must be 0"),
        ([0, math.nan, 0], ValueError, r"actions must be 0"),
        (["1", "0", "0"], TypeError, r"actions must be 0/1"),
        ([None, 0, 0], TypeError, r"actions must be 0/1"),
        ([0, 1], ValueError, r"action must have shape \(3,\)"),
        ([[0, 1, 0]], ValueError, r"action must have shape \(3,\)"),
        (1, ValueError, r"action must have shape \(3,\)"),
    ],
)
def test_gym_bad_action(action: Any, error: type[Exception], pattern: str) -> None:
    env = gymnasium.make(ENV_ID, n_agents=3).unwrapped
    env.reset(seed=0)
    with pytest.raises(error, match=pattern):
        env.step(action)


@pytest.mark.parametrize(
    "actions, error, pattern",
    [
        (np.zeros((2, 4)), ValueError, r"actions must have shape \(2, 3\)"),
        (np.zeros(3), ValueError, r"actions must have shape \(2, 3\)"),
        (np.full((2, 3), 2), ValueError, r"actions must be 0 \(silent\) or 1"),
        (np.full((2, 3), -1.0), ValueError, r"actions must be 0 \(silent\) or 1"),
        (np.full((2, 3), 0.5), ValueError, r"actions must be 0 \(silent\) or 1"),
        (np.full((2, 3), "1"), TypeError, r"actions must be 0/1 numbers or bools"),
        (np.full((2, 3), None), TypeError, r"actions must be 0/1 numbers or bools"),
    ],
)
def test_core_bad_actions(actions: np.ndarray, error: type[Exception], pattern: str) -> None:
    core = ConsensusCore(ConsensusConfig(n_agents=3), n_copies=2)
    core.reset(seed=0)
    with pytest.raises(error, match=pattern):
        core.step(actions)


def test_missing_or_unknown_agent() -> None:
    env = cnet_env.parallel_env(n_agents=3)
    env.reset(seed=0)
    with pytest.raises(KeyError, match=r"missing.*agent_2"):
        env.step({"agent_0": 0, "agent_1": 1})
    with pytest.raises(KeyError, match=r"unknown.*agent_3"):
        env.step({"agent_0": 0, "agent_1": 1, "agent_2": 0, "agent_3": 1})
    with pytest.raises(KeyError, match=r"unknown.*'0'"):
        env.step({"0": 0, "agent_1": 1, "agent_2": 0})
    # the refused calls did not advance the episode
    assert env.core.step_count == 0
    env.step({"agent_0": 0, "agent_1": 1, "agent_2": 0})
    assert env.core.step_count == 1


def test_step_before_reset() -> None:
    with pytest.raises(RuntimeError, match=r"before reset"):
        cnet_env.parallel_env().step({"agent_0": 0, "agent_1": 0, "agent_2": 0})
    with pytest.raises(RuntimeError, match=r"before reset"):
        ConsensusCore(ConsensusConfig()).step(np.zeros((1, 3)))
    with pytest.raises(RuntimeError, match=r"before reset"):
        gymnasium.make(ENV_ID).unwrapped.step(np.zeros(3, dtype=np.int8))
    with pytest.raises(RuntimeError, match=r"before reset"):
        cnet_env.parallel_env().state()
    # Gymnasium's and PettingZoo's order-enforcing wrappers refuse it themselves (with their own error types)
    with pytest.raises(gymnasium.error.ResetNeeded):
        gymnasium.make(ENV_ID).step(np.zeros(3, dtype=np.int8))
    with pytest.raises(AssertionError, match=r"reset\(\) needs to be called before step"):
        cnet_env.env().step(0)


def test_step_after_episode_end() -> None:
    env = cnet_env.parallel_env(max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, truncations, _ = env.step(dict.fromkeys(env.agents, 0))
    assert all(truncations.values()) and env.agents == []
    with pytest.raises(RuntimeError, match=r"after the episode ended"):
        env.step({"agent_0": 0, "agent_1": 0, "agent_2": 0})
    env.reset(seed=0)  # a reset starts a new episode
    env.step(dict.fromkeys(env.agents, 0))

    gym_env = gymnasium.make(ENV_ID, max_cycles=2).unwrapped
    gym_env.reset(seed=0)
    gym_env.step(np.zeros(3, dtype=np.int8))
    assert gym_env.step(np.zeros(3, dtype=np.int8))[3] is True
    with pytest.raises(RuntimeError, match=r"after the episode was truncated"):
        gym_env.step(np.zeros(3, dtype=np.int8))
