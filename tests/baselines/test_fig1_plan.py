"""Fig. 1's plan of sample sizes (``baselines.fig1_plan``, used by ``baselines.reproduce``): event-by-event points
measure from :data:`~baselines.fig1_plan.EVENT_MIN_GAPS` gaps and stop once their CI meets the target; TT/TDMA's
first runs use about :data:`~baselines.fig1_plan.TT_AGENT_COPIES` agents, so that they too stop near it. The points
keep the target (±1 % at 95 %) and stay unbiased against their exact costs (|z| < 4: each run's error is its own
standard error, so a correct run is that far off with probability 6e-5)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.fig1_plan import (
    EVENT_MIN_GAPS,
    EVENT_STAT_SHARE,
    TT_AGENT_COPIES,
    TT_MIN_COPIES,
    event_gaps_per_copy,
    tt_copies,
)
from baselines.reproduce import N_AGENTS_PAPER, Args, make_tasks, run_task
from cnet_env.experiments.sweeps import default_n_copies

TARGET = 0.01 / 1.96


def test_event_gaps_per_copy_is_the_total_over_the_copies_at_least_64() -> None:
    assert event_gaps_per_copy(512) == max(64, EVENT_MIN_GAPS // 512) == 64
    assert event_gaps_per_copy(113) == EVENT_MIN_GAPS // 113 == 289
    assert event_gaps_per_copy(2) == EVENT_MIN_GAPS // 2
    assert 0 < EVENT_STAT_SHARE < 1


def test_tt_copies_are_about_2048_agents_between_64_and_the_default() -> None:
    assert [tt_copies(n) for n in N_AGENTS_PAPER] == [1024, 682, 341, 170, 64]
    for n in (2, 3, 6, 12, 72, 200, 5000):
        assert TT_MIN_COPIES <= tt_copies(n) <= max(TT_MIN_COPIES, default_n_copies(n))
        assert tt_copies(n) == min(default_n_copies(n), max(TT_MIN_COPIES, TT_AGENT_COPIES // n))


def test_the_first_runs_of_fig1_use_the_plan() -> None:
    tasks = make_tasks(Args(), (2, 72), [0.02, 1.0], None, TARGET, 0.04 * 190)
    tt = [t for t in tasks if t.policy == "tt"]
    assert [t.n_copies for t in tt] == [1024, 1024, 64, 64]
    assert all(t.n_copies in (512, 113) for t in tasks if t.policy == "et")


@pytest.mark.parametrize(("scheme", "n", "rho"), [("ET/ALOHA", 2, 0.02), ("ET/Bernoulli(p_PA)", 72, 0.02)])
def test_a_low_load_event_point_stops_at_its_minimum_within_target(scheme: str, n: int, rho: float) -> None:
    """At low load ±1 % takes fewer gaps than the minimum: the run measures exactly the minimum (one chunk) and its
    CI is inside the target, its value within 4 standard errors of ET's exact cost."""
    [task] = [t for t in make_tasks(Args(), (n,), [rho], None, TARGET, 0.04 * 190) if t.scheme == scheme]
    _, record = run_task(task)
    assert record["time_model"] == "event"
    assert record["events"] == event_gaps_per_copy(task.n_copies)
    assert record["target_reached"] and record["ci95_rel"] <= 0.01
    assert abs(record["z_theory_exact"]) < 4


def test_a_high_load_event_point_runs_on_until_its_target() -> None:
    """ET/ALOHA at N = 2, ρ = 1 needs many chunks: it stops inside the target, at its stopping share of it
    (EVENT_STAT_SHARE) or just past it after the drain, and agrees with ET's exact cost."""
    [task] = [t for t in make_tasks(Args(), (2,), [1.0], None, TARGET, 0.04 * 190) if t.scheme == "ET/ALOHA"]
    _, record = run_task(task)
    per_copy = event_gaps_per_copy(task.n_copies)
    assert record["events"] > per_copy and record["events"] % per_copy == 0
    assert record["target_reached"] and 0.8 * EVENT_STAT_SHARE * 0.01 < record["ci95_rel"] <= 0.01
    assert abs(record["z_theory_exact"]) < 4


@pytest.mark.parametrize("rho", [0.02, 1.0])
def test_a_tt_point_with_the_plans_copies_meets_theorem_3(rho: float) -> None:
    [task] = [t for t in make_tasks(Args(), (2,), [rho], None, TARGET, 0.04 * 190) if t.policy == "tt"]
    _, record = run_task(task)
    assert record["n_copies"] == tt_copies(2)
    assert record["target_reached"] and record["ci95_rel"] <= 0.01
    assert abs(record["z_theory"]) < 4
    assert np.isfinite(record["normalized_cost"])
