"""Continuous-time answers (issue 11): ET simulated event by event, the other rules extrapolated over grids.

* The extrapolation's arithmetic is exact on a polynomial error model, and its error estimate is the distance
  between the first- and second-order extrapolations.
* Shown, not asserted: at a high-load ET/ALOHA point the default answer (event by event, no grid) agrees, within
  the combined errors, with an independent run on a grid 8× finer, and the fixed-grid answer (the package's
  answer before) does not; so does the Richardson extrapolation over three grids, the default for the rules
  that have no event-by-event form.
* Which rules are extrapolated: TT on a channel without random backoff is exact on its grid (the default answer
  is the grid answer, discretisation error 0); a policy without a continuous-time meaning (a learned one) is
  scored on its grid; grids that cannot be coarsened are refined.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from cnet_env.evaluation import (
    RICHARDSON_1,
    RICHARDSON_2,
    continuous_mode,
    evaluate,
    extrapolate_levels,
    level_configs,
)
from cnet_env.experiments.sweeps import build_point, run_point
from cnet_env.policies import EventTriggered, RandomTrigger, TimeTriggered
from cnet_env.sim.config import ConsensusConfig


def test_extrapolation_on_a_quadratic_error() -> None:
    """J(h) = J₀ + a·h + b·h²: the first-order extrapolation is J₀ − 2b·h², the second-order one J₀, and the error
    estimate their distance |2b·h²| (exact here); the statistical error adds the runs' errors with the weights
    (2, −1) squared."""
    j0, a, b, h = 2.5, -3.0, 7.0, 0.01
    values = np.array([j0 + a * x + b * x * x for x in (h, 2 * h, 4 * h)])
    value, statistical, discretization = extrapolate_levels(values, np.array([0.01, 0.02, 0.04]))
    assert value == pytest.approx(j0 - 2 * b * h * h, rel=1e-12)
    assert float(RICHARDSON_2 @ values) == pytest.approx(j0, rel=1e-12)
    assert discretization == pytest.approx(2 * b * h * h, rel=1e-9)
    assert abs(value - j0) <= discretization * (1 + 1e-9)  # the estimate covers the error left
    assert statistical == pytest.approx(math.sqrt(4e-4 + 4e-4))
    assert np.all(RICHARDSON_1 == [2.0, -1.0, 0.0])


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_default_answer_matches_a_grid_eight_times_finer_and_the_fixed_grid_does_not() -> None:
    """ET on pure ALOHA, N = 6, ρ = 0.8 (the grids: dt with 30 steps per mean event, dt/4 and dt/8).

    The default answer (event by event, no grid) agrees within 4.5 combined standard errors with an independent
    grid answer at dt/8 (same Δ) whose error includes its own first-order discretisation error, estimated by
    the distance to an independent answer at dt/4 (about 1.5 % here: the grid fires late and its collision window
    is a step short), and with the extrapolation 2·J(dt/8) − J(dt/4) of the two. The fixed-grid answer at dt
    (Δ designed for the discrete trigger, the package's answer before) lies more than 5 combined standard errors
    below. The Richardson extrapolation over dt, 2dt, 4dt (what evaluate does for the rules without an
    event-by-event form) agrees too."""
    n_agents, rho = 6, 0.8
    point = build_point("et", "aloha", n_agents, rho, steps_per_event=30)
    default = run_point(point, seed=1, n_copies=256, target_rel_stderr=0.003)
    assert default["time_model"] == "event" and default["steps"] == 0 and default["events"] > 0
    assert default["stderr"] >= default["stderr_statistical"]
    value, error = default["normalized_cost"], default["stderr"]
    fixed = run_point(build_point("et", "aloha", n_agents, rho, steps_per_event=30, grid=True), seed=2,
                      n_copies=256, target_rel_stderr=0.003)
    assert fixed["time_model"] == "grid" and fixed["dt"] == point.config.dt
    policy = point.make_policy()
    fine, finer = (evaluate(policy, ConsensusConfig(n_agents=n_agents, mac="aloha", tau=1.0, dt=point.config.dt / k),
                            grid=True, n_copies=96, seed=k, target_rel_stderr=0.004) for k in (4, 8))
    grid_bias = abs(finer.normalized_cost - fine.normalized_cost)  # first order: J(h) − J₀ ≈ J(2h) − J(h)
    finer_error = math.hypot(finer.stderr, grid_bias)
    extrapolated = 2 * finer.normalized_cost - fine.normalized_cost
    extrapolated_error = math.hypot(2 * finer.stderr, fine.stderr)
    assert abs(value - finer.normalized_cost) < 4.5 * math.hypot(error, finer_error)
    assert abs(value - extrapolated) < 4.5 * math.hypot(error, extrapolated_error), (value, extrapolated)
    assert (fixed["normalized_cost"] - value) / math.hypot(fixed["stderr"], error) < -5.0
    from cnet_env.evaluation.modes import evaluate_extrapolated

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the extrapolated error may exceed the target
        richardson = evaluate_extrapolated(policy, point.config, n_copies=256, seed=4, target_rel_stderr=0.01)
    assert richardson.time_model == "extrapolated" and richardson.discretization_error > 0
    assert abs(richardson.normalized_cost - value) < 4.5 * math.hypot(richardson.stderr, error)


def test_time_triggered_on_tdma_is_exact_on_its_grid() -> None:
    """TT's sends and arrivals fall on the grid and the step cost is the bridge expectation: the default answer is
    the grid answer itself (same seed, same numbers), with discretisation error 0."""
    point = build_point("tt", "tdma", 3, 0.5)
    default = run_point(point, seed=4, n_copies=64, target_rel_stderr=0.02)
    grid = run_point(build_point("tt", "tdma", 3, 0.5, grid=True), seed=4, n_copies=64, target_rel_stderr=0.02)
    assert default["time_model"] == "exact" and default["discretization_error"] == 0.0
    assert default["normalized_cost"] == grid["normalized_cost"] and default["stderr"] == grid["stderr"]


def test_which_answers_are_extrapolated() -> None:
    aloha = ConsensusConfig(n_agents=3, mac="aloha", tau=0.04, dt=0.01)
    csma = ConsensusConfig(n_agents=3, mac="csma", tau=0.04, dt=0.01)

    class Learned:  # no time_model: defined on its grid
        def reset(self, config, n_copies, seed=None): ...
        def act(self, obs): return np.zeros(obs.shape[:2], dtype=bool)

    assert continuous_mode(TimeTriggered(0.04), aloha) == "exact"
    assert continuous_mode(TimeTriggered(0.04), csma) == "extrapolated"  # the backoff is drawn in steps
    assert continuous_mode(EventTriggered(1.0), aloha) == "event"  # tests/evaluation/test_event_driven.py
    assert continuous_mode(EventTriggered(1.0), csma) == "event"  # tests/evaluation/test_event_csma.py
    assert continuous_mode(RandomTrigger(1.0), csma) == "extrapolated"
    assert continuous_mode(RandomTrigger(1.0), aloha) == "event"
    assert continuous_mode(RandomTrigger(0.0), aloha) == "extrapolated"  # never sends: no gap law
    assert continuous_mode(Learned(), aloha) == "grid"
    result = evaluate(Learned(), aloha, n_copies=8, max_steps=200, target_rel_stderr=1.0)
    assert result.time_model == "grid" and result.discretization_error == 0.0 and not result.levels


def test_level_configs_coarsen_when_they_can_and_refine_otherwise() -> None:
    """τ = 8 steps: grids dt, 2dt, 4dt. τ = 10 steps (the training default): 4dt would hold 2.5 steps, so the grids
    are dt/4, dt/2, dt."""
    policy = EventTriggered(1.0)
    coarse = level_configs(policy, ConsensusConfig(n_agents=2, mac="aloha", tau=0.08, dt=0.01))
    assert [c.tau_steps for c in coarse] == [8, 4, 2]
    refined = level_configs(policy, ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.01))
    assert [c.tau_steps for c in refined] == [40, 20, 10]
    assert [c.dt for c in refined] == pytest.approx([0.0025, 0.005, 0.01])
    with pytest.raises(ValueError, match="per grid"):  # an extrapolated answer (ET's own is event by event)
        evaluate(RandomTrigger(1.0), ConsensusConfig(n_agents=2, mac="csma", tau=0.08, dt=0.01), warmup_steps=10)
