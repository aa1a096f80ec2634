"""Property-based tests: random valid configurations × random action sequences never break the invariants.

Hypothesis draws the number of agents (2..6), the channel, dt, τ and the TDMA slot as whole numbers of steps,
the loss probability and the communication cost, a seed, and a sequence of joint actions (≤ 200 steps, each
a bit mask over the agents). ``derandomize=True`` makes the examples the same on every run, so CI is
deterministic; ``max_examples`` is modest to keep the suite fast.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cnet_env
from cnet_env import MAC_NAMES, ConsensusConfig, ConsensusCore

PROPERTY_SETTINGS = settings(
    max_examples=50, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)

GROUP_KEYS = ("attempts", "starts", "deliveries", "losses", "collisions", "refusals")
# per-agent flag -> the group count it adds up to
FLAG_COUNTS = (("started", "starts"), ("refused", "refusals"), ("delivered", "deliveries"), ("lost", "losses"))


@st.composite
def configs(draw: st.DrawFn) -> dict[str, Any]:
    """A valid configuration: τ and slot are whole numbers of steps of a random dt."""
    dt = draw(st.sampled_from([0.01, 0.1, 0.25, 1.0]) | st.floats(1e-3, 2.0, allow_nan=False))
    tau_steps = draw(st.integers(1, 6))
    slot_steps = draw(st.integers(tau_steps, 3 * tau_steps))
    return {
        "n_agents": draw(st.integers(2, 6)),
        "mac": draw(st.sampled_from(MAC_NAMES)),
        "dt": dt,
        "tau": tau_steps * dt,
        "slot": slot_steps * dt,
        "loss_prob": draw(st.sampled_from([0.0, 0.5]) | st.floats(0.0, 0.99)),
        "comm_cost": draw(st.sampled_from([0.0, 1.0]) | st.floats(0.0, 10.0)),
    }


@st.composite
def scenarios(draw: st.DrawFn) -> tuple[dict[str, Any], int, np.ndarray]:
    """A configuration, a seed and a ``(steps, N)`` bool array of requests, drawn as one bit mask per step."""
    config = draw(configs())
    n = config["n_agents"]
    # short and long episodes (long enough for many packets to come due); silent steps are frequent
    length = draw(st.one_of(st.integers(1, 30), st.integers(150, 200)))
    step_mask = st.one_of(st.just(0), st.integers(0, 2**n - 1))
    masks = draw(st.lists(step_mask, min_size=length, max_size=length))
    actions = (np.array(masks)[:, None] >> np.arange(n)) & 1
    return config, draw(st.integers(0, 2**32 - 1)), actions.astype(bool)


@PROPERTY_SETTINGS
@given(scenarios())
def test_random_episodes_keep_the_invariants(scenario: tuple[dict[str, Any], int, np.ndarray]) -> None:
    config, seed, actions = scenario
    mac, n_steps = config["mac"], len(actions)
    env = cnet_env.parallel_env(max_cycles=n_steps, **config)
    comm_cost = env.config.comm_cost
    obs, _ = env.reset(seed=seed)
    totals = dict.fromkeys(GROUP_KEYS, 0)
    for k, joint in enumerate(actions):
        for agent, o in obs.items():
            assert np.all(np.isfinite(o)) and o in env.observation_space(agent)
        state = env.state()
        assert np.all(np.isfinite(state)) and state in env.state_space
        actions = dict(zip(env.possible_agents, joint.astype(int), strict=True))
        obs, rewards, terminations, truncations, infos = env.step(actions)

        info = infos["agent_0"]
        reward = rewards["agent_0"]
        assert all(r == reward for r in rewards.values())  # one team reward
        for other in infos.values():  # the group part of every agent's info is the same
            assert all(other[key] == info[key] for key in (*GROUP_KEYS, "cost"))
        assert np.isfinite(reward) and np.isfinite(info["cost"]) and info["cost"] > 0
        assert reward == pytest.approx(-info["cost"] - comm_cost * info["starts"], rel=1e-12, abs=0)
        if comm_cost == 0:
            assert reward <= 0
        # per-agent flags add up to the group counts
        for flag, key in FLAG_COUNTS:
            assert sum(i[flag] for i in infos.values()) == info[key]
        assert info["attempts"] == int(joint.sum())
        assert info["refusals"] <= info["attempts"] and info["collisions"] <= info["losses"]
        assert not any(i["started"] and i["refused"] for i in infos.values())
        # every request starts now or is refused, except where the MAC puts it off: slotted ALOHA queues it for the
        # next slot, CSMA defers one made while the channel is sensed busy
        if mac not in ("slotted_aloha", "csma"):
            assert info["attempts"] == info["starts"] + info["refusals"]
        for key in GROUP_KEYS:
            totals[key] += info[key]
        assert not any(terminations.values())  # a continuing task: truncation only
        assert all(truncations.values()) == (k == n_steps - 1)
    assert env.agents == []
    for agent, o in obs.items():
        assert np.all(np.isfinite(o)) and o in env.observation_space(agent)

    assert totals["deliveries"] + totals["losses"] <= totals["starts"] <= totals["attempts"]
    assert totals["starts"] - totals["deliveries"] - totals["losses"] == int(env.core.in_flight[0])  # the rest flies
    if mac in ("tdma", "bernoulli", "ideal"):
        assert totals["collisions"] == 0
    if mac != "tdma":
        assert totals["refusals"] == 0
    if mac in ("tdma", "ideal") or (mac == "bernoulli" and env.config.loss_prob == 0):
        assert totals["losses"] == 0
    if mac in ("aloha", "slotted_aloha"):
        assert totals["collisions"] == totals["losses"]  # every ALOHA loss is a collision


@PROPERTY_SETTINGS
@given(scenarios(), st.integers(2, 4))
def test_core_copies_agree_with_a_single_copy(
    scenario: tuple[dict[str, Any], int, np.ndarray], n_copies: int
) -> None:
    """Copy 0 of an R-copy core driven by the same requests as a 1-copy core is the same run (states and
    observations bitwise); per-copy counters and masks agree with each other in every copy."""
    config_kwargs, seed, actions = scenario
    config = ConsensusConfig(**config_kwargs)
    single, batch = ConsensusCore(config, 1), ConsensusCore(config, n_copies)
    single.reset(seed=seed)
    batch.reset(seed=seed)
    others = np.random.default_rng(seed).random((len(actions), n_copies, config.n_agents)) < 0.3
    for k, joint in enumerate(actions):
        batch_actions = others[k]
        batch_actions[0] = joint
        one, many = single.step(joint[None, :]), batch.step(batch_actions)
        # the cost's row sums are BLAS products whose rounding may depend on R: equal to round-off, not bitwise
        assert one.cost[0] == pytest.approx(many.cost[0], rel=1e-12, abs=0)
        assert one.reward[0] == pytest.approx(many.reward[0], rel=1e-12, abs=0)
        assert one.starts[0] == many.starts[0] and one.deliveries[0] == many.deliveries[0]
        np.testing.assert_array_equal(single.x[0], batch.x[0])
        np.testing.assert_array_equal(single.observe()[0], batch.observe()[0])
        for mask, count in FLAG_COUNTS:
            np.testing.assert_array_equal(getattr(many, mask).sum(axis=1), getattr(many, count))
        np.testing.assert_array_equal(many.attempts, batch_actions.sum(axis=1))
        assert np.all(many.cost > 0) and np.all(np.isfinite(many.cost))
