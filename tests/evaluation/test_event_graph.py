"""ET and random sending on a general graph, event by event (cnet_env.evaluation.continuous_graph): the complete graph
written as a graph against the exact cost and the group simulation, the bookkeeping, the dispatch; slow: against
the Richardson extrapolation and a grid eight times finer on rings and grids."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from cnet_env import theory
from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import continuous_graph as cg
from cnet_env.evaluation import continuous_mode, evaluate
from cnet_env.experiments.sweeps import build_point
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, RandomTrigger, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.graphs import family_edges
from cnet_env.sim.topology import GraphTopology, make_topology
from tests.evaluation.grid_checks import against_grids

Z_TOL = 4.5


def _complete_as_graph(n: int) -> GraphTopology:
    """The complete graph with the per-receiver rule (γ = 1): on pure ALOHA it is the paper's system (a packet is
    lost at every receiver or at none, and a delivery copies the sender's stale state plus own noise)."""
    return GraphTopology(n, family_edges("complete", n))


@pytest.mark.parametrize(("n", "rho"), [(4, 0.5), (3, 0.8)])
def test_et_on_the_complete_graph_written_as_a_graph_meets_the_exact_aloha_cost(n: int, rho: float) -> None:
    """Written as a graph, the complete graph on pure ALOHA is the paper's system, whose exact cost is
    :func:`cnet_env.theory.et_aloha_cost_exact` (derived by another route, a chain over the gaps): the per-receiver
    simulation (covariances, local restarts, per-reception verdicts) must meet it within Z_TOL standard errors."""
    delta = et_delta_for_load(rho, n, 1.0)
    run = cg.simulate(ct.ThresholdExit(delta), _complete_as_graph(n), 1.0, "aloha", n_copies=1024,
                      rng=np.random.default_rng(3), target_rel_stderr=0.01)
    exact = theory.et_aloha_cost_exact(rho, n)
    assert abs(run.normalized_cost - exact) < Z_TOL * run.stderr, (run, exact)
    assert run.load == pytest.approx(rho, rel=0.05)
    p_exact = float(theory.aloha_loss_prob(rho, n))  # Lemma 3 is exact for the loss of ET's gaps on pure ALOHA
    assert run.loss_rate == pytest.approx(p_exact, abs=0.03)


def test_random_sending_on_the_complete_graph_written_as_a_graph_meets_the_group_simulation() -> None:
    """Random sending on the complete graph as a graph against :func:`cnet_env.evaluation.continuous.simulate` (the
    group reset's event simulation): independent runs, within Z_TOL combined standard errors."""
    n, rate = 4, 0.15
    graph = cg.simulate(ct.PoissonStarts(rate), _complete_as_graph(n), 1.0, "aloha", n_copies=1024,
                        rng=np.random.default_rng(4), target_rel_stderr=0.01)
    group = ct.simulate(ct.PoissonStarts(rate), n, 1.0, "aloha", n_copies=256, rng=np.random.default_rng(5),
                        target_rel_stderr=0.004)
    z = (graph.normalized_cost - group.normalized_cost) / math.hypot(graph.stderr, group.stderr)
    assert abs(z) < Z_TOL, (graph, group)
    assert graph.load == pytest.approx(n * rate, rel=0.05)


def test_the_survivor_tables_meet_the_killed_moments_at_every_midpoint() -> None:
    """m₂/S and m₄/S of a survivor, interpolated, within TABLE_RTOL of the killed moments at every midpoint between
    knots (where a cubic Hermite table errs most), on both tables (young ages and the rest)."""
    for table in cg.survivor_tables():
        u = table.u0 + table.step * (np.arange(table.values.shape[1] - 1) + 0.5)
        s, m2, m4 = ct.killed_moments(u)
        f, g = table.interpolate(u)
        np.testing.assert_allclose(f, m2 / s, rtol=ct.TABLE_RTOL, atol=0.0)
        np.testing.assert_allclose(g, m4 / s, rtol=ct.TABLE_RTOL, atol=0.0)


def test_the_covariance_bookkeeping_stays_consistent_on_a_grid() -> None:
    """After many events on a 3×3 grid (γ = 0.5, the communication graph's cost): the running tr(L·Σ_cc) equals its
    recomputation, Σ stays symmetric positive semi-definite, and no reception of a packet whose sender started again
    within τ was delivered (its neighbours heard that start)."""
    n = 9
    topology = GraphTopology(n, family_edges("grid", n, (3, 3)), mixing=0.5, cost_graph="communication")
    copies = cg._Copies(64, topology.event_graph(), 1.0, ct.ThresholdExit(1.2), np.random.default_rng(6))
    counts = cg._Counts(np.zeros(64), np.zeros(64), np.zeros(64))
    for _ in range(cg._RESYNC - 1):  # stop before the resync so that the running sum is checked
        copies.step(0.0, counts)
    exact = np.einsum("ab,rab->r", copies.lap, copies.sigma[:, :n, :n])
    np.testing.assert_allclose(copies.rate, exact, rtol=1e-9)
    np.testing.assert_array_equal(copies.sigma, copies.sigma.transpose(0, 2, 1))
    eigen = np.linalg.eigvalsh(copies.sigma)
    assert eigen.min() > -1e-9 * eigen.max()
    assert counts.packets.sum() > 0 and 0 < counts.lost.sum() < counts.packets.sum()
    assert copies.received.sum() > 0


def test_dispatch_answers_et_and_random_on_rings_and_grids_event_by_event() -> None:
    """ET and random sending on pure ALOHA on a ring, a grid or a mixing complete graph are answered event by event;
    a channel whose packets of one sender may overlap and all arrive (``ideal``, ``bernoulli``), slotted ALOHA,
    carrier sense, and the complete graph's own path are not this module's."""
    et, rnd = EventTriggered(1.0), RandomTrigger(0.1)
    for graph in ("ring", "grid"):
        config = ConsensusConfig(n_agents=6, mac="aloha", graph=graph)
        assert cg.supports(et, config) and cg.supports(rnd, config)
        assert continuous_mode(et, config) == continuous_mode(rnd, config) == "event"
        for mac in ("ideal", "bernoulli", "slotted_aloha", "csma"):
            assert not cg.supports(et, ConsensusConfig(n_agents=6, mac=mac, graph=graph, loss_prob=0.1))
        assert continuous_mode(EventTriggeredCarrierSense(1.0), config) == "extrapolated"
    assert cg.supports(et, ConsensusConfig(n_agents=4, mac="aloha", mixing=0.5))
    assert not cg.supports(et, ConsensusConfig(n_agents=4, mac="aloha"))  # the group reset's own simulation
    assert cg.graph_channels() == ("aloha",)


def test_evaluate_reports_the_event_answer_on_a_ring() -> None:
    """``evaluate`` on a ring gives an event-by-event answer (no steps), with its load, losses and error."""
    config = ConsensusConfig(n_agents=5, mac="aloha", graph="ring", tau=1.0, dt=0.125)
    result = evaluate(EventTriggered(et_delta_for_load(0.5, 5, 1.0)), config, n_copies=1024, seed=2,
                      target_rel_stderr=0.03)
    assert result.time_model == "event" and result.steps == 0 and result.events > 0
    assert result.stderr <= 0.03 * result.normalized_cost
    assert 0.0 < result.loss_rate < 1.0 and result.load > 0.5  # local restarts: more starts than designed


def test_bad_arguments_are_refused() -> None:
    law = ct.ThresholdExit(1.0)
    with pytest.raises(TypeError, match="topology"):
        cg.simulate(law, make_topology(4), 1.0, "aloha", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="mac"):
        cg.simulate(law, _complete_as_graph(4), 1.0, "ideal", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="warmup_time"):
        cg.simulate(law, _complete_as_graph(4), 1.0, "aloha", rng=np.random.default_rng(0), warmup_time=0.0)
    with pytest.raises(ValueError, match="n_copies"):
        cg.simulate(law, _complete_as_graph(4), 1.0, "aloha", n_copies=1, rng=np.random.default_rng(0))


def test_a_max_time_within_the_warm_up_is_refused_not_a_hang() -> None:
    """A window that would close before it opens (max_time at or under the warm-up) is refused by name, with the
    given warm-up and with the pilot's (which stops at max_time, so its warm-up lies beyond it); before, the window's
    closing loop waited for copies already past its end."""
    law = ct.ThresholdExit(1.0)
    with pytest.raises(ValueError, match="max_time must exceed the warm-up"):
        cg.simulate(law, _complete_as_graph(4), 1.0, "aloha", rng=np.random.default_rng(0), warmup_time=5.0,
                    max_time=5.0)
    config = ConsensusConfig(n_agents=5, mac="aloha", graph="ring", tau=1.0, dt=0.125)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(EventTriggered(et_delta_for_load(0.5, 5, 1.0)), config, n_copies=16, seed=0, max_steps=8)


# --------------------------------------------------------------------------- against the grids (slow)
class _EtOnTheGrids(EventTriggered):
    """The same trigger, answered by the extrapolation over three grids (the answer before)."""

    time_model = "extrapolate"
    estimator_contract = EventTriggered.estimator_contract


class _RandomOnTheGrids(RandomTrigger):
    """Random sending, answered by the extrapolation over three grids."""

    time_model = "extrapolate"
    estimator_contract = RandomTrigger.estimator_contract


#: (graph, N, ρ) of the slow cross-checks: three rings and three grids (2×3, 3×3, 2×4), small enough that the grids at
#: dt/8 fit about a CPU-minute a point; the same points for both rules
SLOW_POINTS = [("ring", 4, 0.3), ("ring", 6, 0.6), ("ring", 8, 0.4), ("grid", 6, 0.5), ("grid", 9, 0.3),
               ("grid", 8, 0.7)]
#: the grids: a base dt of τ/8 (dt, 2dt, 4dt for Richardson; dt/4 and dt/8 for the fine grid), a warm-up of
#: SLOW_WARMUP·τ on every grid (the slowest relaxation of these graphs, 1/(γνλ₂), is a few tens of τ), and the
#: simulated time after it per copy
SLOW_DT, SLOW_WARMUP, SLOW_RICHARDSON_TIME, SLOW_FINE_TIME = 0.125, 200.0, 1600.0, 500.0


def _grid_answer(policy: EventTriggered | RandomTrigger, config: ConsensusConfig, dt: float, seed: int,
                 time_after: float) -> object:
    """One grid answer at ``dt``: the warm-up and the window given in time (each grid the same)."""
    level = dataclasses.replace(config, dt=dt)
    return evaluate(policy, level, grid=True, n_copies=256, seed=seed, target_rel_stderr=1e-9,
                    warmup_steps=round(SLOW_WARMUP / dt), max_steps=round(time_after / dt))


@pytest.mark.slow  # about a CPU-minute a point: `pytest -m "not slow"` leaves it out
@pytest.mark.parametrize("policy_name", ["et", "random"])
@pytest.mark.parametrize(("graph", "n_agents", "rho"), SLOW_POINTS)
def test_event_answer_agrees_with_richardson_and_a_grid_eight_times_finer(policy_name: str, graph: str,
                                                                          n_agents: int, rho: float) -> None:
    """The default answer (event by event) against (a) the Richardson extrapolation over dt, 2dt, 4dt
    (:func:`cnet_env.evaluation.modes.extrapolate_levels`, dt = τ/8) and (b) an independent grid answer at dt/8 whose
    error includes its own first-order discretisation error (the distance to a grid answer at dt/4), within 3
    combined standard errors; the grid rules are the package's (``build_point(policy, "aloha", …)``), every grid run
    with the same warm-up and window in time (the schedule's warm-up is only a lower bound on a sparse graph)."""
    from cnet_env.evaluation.modes import extrapolate_levels

    point = build_point(policy_name, "aloha", n_agents, rho, dt=SLOW_DT)
    config = dataclasses.replace(point.config, graph=graph)
    default = evaluate(point.make_policy(), config, n_copies=512, seed=1, target_rel_stderr=0.005)
    assert default.time_model == "event"
    grid_policy: EventTriggered | RandomTrigger
    if policy_name == "et":
        grid_policy = _EtOnTheGrids(point.params["delta"], one_sender_per_step=point.params["one_sender_per_step"])
    else:
        grid_policy = _RandomOnTheGrids(point.params["rate"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a grid's target is its window, not an error bar
        levels = [_grid_answer(grid_policy, config, SLOW_DT * k, 10 + k, SLOW_RICHARDSON_TIME) for k in (1, 2, 4)]
        fine, finer = (_grid_answer(grid_policy, config, SLOW_DT / k, 20 + k, SLOW_FINE_TIME) for k in (4, 8))
    value_r, statistical, discretization = extrapolate_levels(
        np.array([r.normalized_cost for r in levels]), np.array([r.stderr for r in levels]))
    richardson = dataclasses.replace(levels[0], normalized_cost=value_r, stderr=math.hypot(statistical,
                                                                                           discretization))
    value, error = default.normalized_cost, default.stderr
    z_richardson, z_finer, finer_error = against_grids(default, richardson, fine, finer)
    print(f"{policy_name}/aloha on {graph} N={n_agents} rho={rho}: event {value:.4f}±{error:.4f} (load "
          f"{default.load:.3f}, loss {default.loss_rate:.3f}), Richardson {richardson.normalized_cost:.4f}±"
          f"{richardson.stderr:.4f} (z={z_richardson:+.2f}), dt/8 {finer.normalized_cost:.4f}±{finer_error:.4f} "
          f"(z={z_finer:+.2f}); grids {[round(r.normalized_cost, 4) for r in levels]}")
    assert abs(z_richardson) < 3.0 and abs(z_finer) < 3.0
