"""Non-persistent CSMA (``mac="csma"``): hand-built scenarios with exact outcomes, the backoff law, and baselines.

Scenarios use ``dt = 1`` and ``τ = 3`` steps (as in ``test_channels.py``), so step numbers read as times; a
packet started at step s occupies the channel at the decision instants s+1 … s+2 and is released (arrives, unless
lost) at the end of step s+2, before the decisions of step s+3. ``backoff = dt`` makes every backoff exactly one
step, so the retry times are known in advance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import W, agents_mask, counts, drive, events, make_core

import cnet_env
from cnet_env import ConsensusConfig, ConsensusCore
from cnet_env.evaluation import choose_estimator
from cnet_env.experiments.sweeps import build_point, run_point
from cnet_env.sim.core import OBS_ACCESS_WAIT, OBS_BUSY, OBS_CAN_START, OBS_PENDING

TAU = 3


def test_request_on_busy_channel_is_deferred_then_delivered() -> None:
    """Agent 0 starts at W; agent 1 asks at W+1 (busy: deferred), retries at W+2 (still busy: deferred again),
    retries at W+3 (idle: starts), and its packet, carrying its state at W+3, arrives at the end of W+5."""
    core = make_core(mac="csma", tau=float(TAU), dt=1.0, backoff=1.0)
    n = core.n_agents
    trace = drive(core, {W: [0], W + 1: [1]}, n_steps=W + 8, seed=2)
    assert counts(trace, "attempts") == events(W + 8, {W: 1, W + 1: 1})
    assert counts(trace, "deferrals") == events(W + 8, {W + 1: 1, W + 2: 1})
    assert counts(trace, "starts") == events(W + 8, {W: 1, W + 3: 1})
    np.testing.assert_array_equal(trace.results[W + 3].started[0], agents_mask(n, 1))
    assert counts(trace, "deliveries") == events(W + 8, {W + 2: 1, W + 5: 1})
    assert sum(counts(trace, "losses")) == 0
    # the packet carries the sender's state when it starts (W+3), not when it was asked for (W+1)
    noise = np.sum(trace.increments[W + 3 : W + 6], axis=0)[0]
    np.testing.assert_allclose(trace.x_after[W + 5][0], trace.x_before[W + 3][0][1] + noise, rtol=0, atol=1e-12)
    # observations: pending from the deferral until the start; can_start / access_wait as documented
    pending = [trace.obs[k][0, 1, OBS_PENDING] for k in range(W + 1, W + 5)]
    assert pending == [0.0, 1.0, 1.0, 0.0]  # obs k is taken at the start of step k
    obs = trace.obs[W + 2][0]  # at W+2: channel busy (until W+3), agent 1 retries now, agents 0 and 2 idle
    assert obs[1, OBS_BUSY] == 1.0 and obs[1, OBS_CAN_START] == 0.0
    np.testing.assert_array_equal(obs[[0, 2], OBS_CAN_START], 0.0)
    np.testing.assert_array_equal(obs[:, OBS_ACCESS_WAIT], [1.0, 0.0, 1.0])  # free at W+3; retry now
    obs = trace.obs[W + 3][0]  # idle again: everyone may start at once
    np.testing.assert_array_equal(obs[:, OBS_CAN_START], 1.0)
    np.testing.assert_array_equal(obs[:, OBS_ACCESS_WAIT], 0.0)


def test_two_same_step_starts_are_both_lost() -> None:
    """Starts in the same step do not sense each other: both start, both are lost (collisions), nobody defers."""
    core = make_core(mac="csma", tau=float(TAU), dt=1.0)
    trace = drive(core, {W: [0, 2]}, n_steps=W + 5, seed=1)
    assert counts(trace, "starts") == events(W + 5, {W: 2})
    assert counts(trace, "losses") == events(W + 5, {W + 2: 2})
    assert counts(trace, "collisions") == counts(trace, "losses")
    assert sum(counts(trace, "deferrals")) == 0 and sum(counts(trace, "deliveries")) == 0
    np.testing.assert_array_equal(trace.results[W + 2].lost[0], agents_mask(3, 0, 2))


def test_requests_while_pending_are_one_request() -> None:
    """A pending agent that keeps asking is the same request: counted as an attempt each time, deferred only at
    its retry instants (once per step, not once per ask), and started once."""
    core = make_core(mac="csma", tau=float(TAU), dt=1.0, backoff=1.0)
    schedule = {W: [0], W + 1: [1], W + 2: [1], W + 3: [1]}
    trace = drive(core, schedule, n_steps=W + 8, seed=5)
    assert counts(trace, "attempts") == events(W + 8, {W: 1, W + 1: 1, W + 2: 1, W + 3: 1})
    assert counts(trace, "deferrals") == events(W + 8, {W + 1: 1, W + 2: 1})
    assert counts(trace, "starts") == events(W + 8, {W: 1, W + 3: 1})


def test_no_start_while_an_earlier_transmission_occupies_the_channel() -> None:
    """Under random traffic on many copies: a step starts something only where the channel was idle before it,
    and every loss is a packet of a step with two or more starts."""
    core = ConsensusCore(ConsensusConfig(n_agents=4, mac="csma", tau=0.04, dt=0.01, backoff=0.03), n_copies=32)
    core.reset(seed=3)
    rng = np.random.default_rng(0)
    multi_start_packets = lost = starts = deferrals = 0
    for _ in range(3000):
        idle_before = core.in_flight == 0
        result = core.step(rng.random((32, 4)) < 0.05)
        assert np.all(idle_before[result.starts > 0])
        multi_start_packets += int(result.starts[result.starts >= 2].sum())
        lost += int(result.losses.sum())
        starts += int(result.starts.sum())
        deferrals += int(result.deferrals.sum())
    in_flight_lost = int(core.in_flight.sum())  # packets not yet due at the end
    assert lost <= multi_start_packets <= lost + in_flight_lost
    assert starts > 1000 and deferrals > 1000 and lost > 100  # the run exercised every path


def test_backoff_is_uniform_on_one_to_w_steps() -> None:
    """The retry delay of a deferral is uniform on {1, …, W}: every value occurs, and the mean is (W+1)/2 within
    4.5 standard errors (variance (W²−1)/12 per draw). Driven on the channel itself, kept busy."""
    from cnet_env.sim.channels import CsmaChannel

    w, r, n = 5, 400, 4
    channel = CsmaChannel(ConsensusConfig(n_agents=n, mac="csma", tau=0.03, dt=0.01, backoff=w * 0.01))
    channel.reset(r)
    channel.medium.in_flight[:] = 1  # busy: every fresh request is deferred
    rng = np.random.default_rng(4)
    want = np.ones((r, n), dtype=bool)
    admission = channel.admit(want, 10, rng.random((r, n)))
    assert admission.deferred is not None and admission.deferred.all() and not admission.started.any()
    delays = (channel._retry_step - 10).ravel()
    assert set(np.unique(delays)) == set(range(1, w + 1))
    z = (delays.mean() - (w + 1) / 2) / math.sqrt((w * w - 1) / 12 / delays.size)
    assert abs(z) < 4.5
    np.testing.assert_array_equal(channel.pending(), True)


def test_backoff_must_be_whole_steps() -> None:
    with pytest.raises(ValueError, match="backoff"):
        ConsensusConfig(mac="csma", tau=0.1, dt=0.01, backoff=0.015)
    with pytest.raises(ValueError, match="backoff"):
        ConsensusConfig(mac="csma", tau=0.1, dt=0.01, backoff=-0.01)
    assert ConsensusConfig(mac="csma", tau=0.1, dt=0.01).backoff_steps == 10  # default: τ


def test_csma_factory_and_checkers() -> None:
    """The issue's one-liner, and PettingZoo's parallel API test on csma."""
    from pettingzoo.test import parallel_api_test

    env = cnet_env.parallel_env(mac="csma", n_agents=3)
    env.reset(seed=0)
    parallel_api_test(cnet_env.parallel_env(mac="csma", n_agents=3, tau=0.03, dt=0.01), num_cycles=300)


@pytest.mark.parametrize("policy", ["et", "et_cs", "random"])
def test_baselines_evaluate_on_csma(policy: str) -> None:
    """ET, ET-CS and random sending run on csma through the one evaluation path; carrier sensing in the MAC
    leaves only same-step collisions, so ET loses far fewer packets than on pure ALOHA at the same load."""
    kwargs = dict(seed=3, target_rel_stderr=0.03, n_copies=64, max_steps=40_000)
    record = run_point(build_point(policy, "csma", 3, 0.6, steps_per_event=20), **kwargs)
    assert math.isfinite(record["normalized_cost"]) and record["stderr"] > 0
    # ET: event by event in continuous time (tests/evaluation/test_event_csma.py); the others: sign-invariant rules
    # averaged on their grids (csma defers, so no renewal controls)
    assert record["estimator"] == ("event" if policy == "et" else "symmetrized")
    assert 0.05 < record["load"] < 1.0
    if policy == "et":
        aloha = run_point(build_point("et", "aloha", 3, 0.6, steps_per_event=20), **kwargs)
        assert record["loss_rate"] < 0.5 * aloha["loss_rate"]


def test_csma_is_not_a_renewal_channel() -> None:
    """Deferrals make the gap between starts depend on the channel state: no renewal control variates."""
    config = ConsensusConfig(n_agents=2, mac="csma", tau=0.1, dt=0.05)
    point = build_point("et", "csma", 2, 0.5)
    assert choose_estimator(point.make_policy(), config) == "symmetrized"
