"""The references a learned trigger is compared with (cnet_env.experiments.references) and the centralised scheduler.

The scheduler's rule is checked step by step against its definition (it starts exactly when the channel is free
and xᵀLx >= θ, one agent, never a collision); the tuners are checked for what they promise (the achieved load
within LOAD_MATCH_RTOL, the chosen ET-CS window the cheapest of the search). Runs are small and seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnet_env.evaluation import evaluate
from cnet_env.experiments import references
from cnet_env.policies import CentralizedScheduler, centralized_threshold_guess
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_BUSY, ConsensusCore

QUICK = references.EvalOptions(n_copies=32, rel_stderr=0.03, seed=3, max_steps=20_000, progress=False)


def _disagreement(x: np.ndarray) -> np.ndarray:
    """xᵀLx of the complete graph, from the Laplacian itself (not the scheduler's closed form)."""
    n = x.shape[1]
    laplacian = n * np.eye(n) - np.ones((n, n))
    return np.einsum("ri,ij,rj->r", x, laplacian, x)


@pytest.mark.parametrize("mac", ["aloha", "ideal"])
def test_scheduler_starts_exactly_when_free_and_over_threshold(mac):
    config = ConsensusConfig(n_agents=4, mac=mac, tau=0.05, dt=0.01)
    theta = centralized_threshold_guess(0.5, 4, 0.05)
    policy = CentralizedScheduler(theta)
    core = ConsensusCore(config, n_copies=16)
    obs = core.reset(seed=7)
    policy.reset(config, 16, seed=8)
    starts = 0
    for _ in range(3000):
        due = (_disagreement(core.x) >= theta) & (obs[:, 0, OBS_BUSY] < 0.5)
        action = policy.act(obs, core.x)
        assert np.array_equal(action.sum(axis=1), due.astype(int))  # one agent where due, nobody elsewhere
        result = core.step(action)
        assert np.array_equal(result.starts, due.astype(int))
        assert not result.collisions.any() and not result.losses.any()
        starts += int(result.starts.sum())
        obs = core.observe()
    assert starts > 100  # the rule did act (not a vacuous pass)


@pytest.mark.slow  # statistical: two runs to 2 %; the load matching below relies on the same monotonicity
def test_scheduler_load_falls_as_the_threshold_rises():
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    low, high = (evaluate(CentralizedScheduler(theta), config, grid=True, n_copies=32, seed=1, target_rel_stderr=0.02)
                 for theta in (0.5, 2.0))
    # a start per disagreement crossing: a four times higher threshold waits longer; both loads are counts of
    # thousands of starts, so their difference is many standard errors
    assert high.load < 0.8 * low.load
    assert high.collision_rate == 0 and low.collision_rate == 0


def test_scheduler_refuses_what_it_is_not_defined_for():
    with pytest.raises(ValueError, match="threshold"):
        CentralizedScheduler(0.0)
    with pytest.raises(ValueError, match="rho"):
        centralized_threshold_guess(1.0, 3, 0.1)
    policy = CentralizedScheduler(1.0)
    with pytest.raises(ValueError, match="starts a request at once"):
        policy.reset(ConsensusConfig(n_agents=3, mac="tdma", tau=0.1, dt=0.01), 2)
    with pytest.raises(ValueError, match="complete graph"):
        policy.reset(ConsensusConfig(n_agents=4, mac="aloha", tau=0.1, dt=0.01, graph="ring"), 2)
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    policy.reset(config, 2)
    obs = ConsensusCore(config, n_copies=2).reset(seed=0)
    with pytest.raises(TypeError, match="needs the states"):
        policy.act(obs)
    with pytest.raises(TypeError, match="evaluate"):
        policy.predict(obs.reshape(6, -1))
    with pytest.raises(ValueError, match="shape"):
        policy.act(obs, np.zeros((2, 2)))


def test_centralized_and_tt_meet_the_load():
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    central = references.centralized_at_load(config, 0.5, options=QUICK)
    assert abs(central["load"] / 0.5 - 1) < references.LOAD_MATCH_RTOL
    assert central["threshold"] > 0 and central["collision_rate"] == 0
    tt = references.tt_tdma_at_load(config, 0.6, options=QUICK)
    assert tt["load"] == pytest.approx(0.6, rel=1e-9)  # on a grid of its own: slot τ/0.6 exactly
    assert references.tt_tdma_at_load(config, 1.5, options=QUICK) is None


def test_et_cs_tuning_picks_the_cheapest_window_and_rescores_it():
    """Round 1 scores every window once; the windows within SELECTION_MARGIN combined standard errors of the
    cheapest are scored again on another seed (round 2), and the cheapest there is re-scored on the run's seed."""
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    record = references.et_cs_tuned_at_load(config, 0.5, windows_tau=(0.0, 0.25, 1.0, 1.02), options=QUICK)
    search = record["window_search"]
    first = [row for row in search if row["round"] == 1]
    second = [row for row in search if row["round"] == 2]
    assert [row["backoff_steps"] for row in first] == [0, 2, 10]  # 1.02τ rounds to 10 steps too: searched once
    leader = min(first, key=lambda row: row["normalized_cost"])
    close = [row["backoff_steps"] for row in first if row["normalized_cost"] - leader["normalized_cost"]
             <= references.SELECTION_MARGIN * math.hypot(row["stderr"], leader["stderr"])]
    if len(close) > 1:
        assert [row["backoff_steps"] for row in second] == close
        best = min(second, key=lambda row: row["normalized_cost"])
    else:
        assert second == []
        best = leader
    assert record["backoff_steps"] == best["backoff_steps"]
    assert record["backoff"] == pytest.approx(best["backoff"])
    assert abs(record["load"] / 0.5 - 1) < references.LOAD_MATCH_RTOL
    # re-scored on the run's own seed, not a selection seed: not a search row's number
    assert record["normalized_cost"] not in {row["normalized_cost"] for row in search}


@pytest.mark.slow  # end to end: every reference tuned at two loads (each one's tuning: the tests above)
def test_references_at_load_names_every_scheme():
    config = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.01)
    refs = references.references_at_load(config, 0.4, options=QUICK)
    assert set(refs) == {"tt_tdma", "et_aloha", "et_cs", "centralized"}
    for name, record in refs.items():
        assert record is not None, name
        assert record["normalized_cost"] > 0 and record["stderr"] > 0, name
        assert abs(record["load"] / 0.4 - 1) < 0.05, name  # ET's Δ is designed for the load, the rest matched
    with pytest.raises(ValueError, match="load"):
        references.references_at_load(config, 0.0, options=QUICK)
    high = references.references_at_load(config, 1.2, options=QUICK)
    assert high["tt_tdma"] is None and high["centralized"] is None
    assert high["et_cs"]["load_matched"] is False  # carrier sense saturates below 1.2 at N = 2: said, not hidden


def test_et_log_delta_step_raises_delta_when_the_load_is_high_and_is_clipped():
    """The in-run step's elasticity is 2·max(1 − L, 0.2): a load e^0.3 × the target at L = 0.5 moves log Δ up by
    0.3, at L = 0.9 (elasticity floored at 0.4) by 0.75; the limit clips either way, element by element."""
    assert math.isclose(references.et_log_delta_step(0.3, 0.5, 1.0), 0.3, rel_tol=1e-15)
    assert math.isclose(references.et_log_delta_step(0.3, 0.9, 1.0), 0.75, rel_tol=1e-15)
    steps = references.et_log_delta_step(np.array([-3.0, -0.1, 0.1, 3.0]), 0.5, 0.2)
    np.testing.assert_array_equal(steps, [-0.2, -0.1, 0.1, 0.2])
