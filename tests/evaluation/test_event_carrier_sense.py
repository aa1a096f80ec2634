"""ET with carrier sense in continuous time, event by event (cnet_env.evaluation.continuous_cs).

Stochastic checks use fixed seeds and |z| < Z_TOL = 4.5 against the Monte Carlo standard error (a false alarm per
check below 1e-5); the tables are checked at their midpoints against the killed moments computed directly.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from grid_checks import GRID_TARGET, RICHARDSON_TARGET, SLOW_STEPS_PER_EVENT, against_grids, grid_answers
from scipy import stats

from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import continuous_cs as cc
from cnet_env.evaluation import evaluate
from cnet_env.evaluation.modes import continuous_mode
from cnet_env.experiments.sweeps import build_point, run_point, schedule_hint
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig

Z_TOL = 4.5


def _delta(rho: float, n: int) -> float:
    return et_delta_for_load(rho, n, 1.0)


# --------------------------------------------------------------------------- the pieces
def test_stay_table_matches_the_killed_moments_at_its_midpoints() -> None:
    """The backoff-end table of m₂/S and m₄/S against the killed moments computed directly, at every midpoint
    (where a cubic Hermite interpolant is least accurate), for a short and a long busy period."""
    for slot, window in ((0.02, 0.05), (0.3, 0.3), (1.5, 4.0)):
        table = cc.StayTable(slot, window)
        u = table.u0 + table.step * (np.arange(cc._STAY_KNOTS - 1) + 0.5)
        s, m2, m4 = ct.killed_moments(u)
        f, g = table.interpolate(u)
        assert np.max(np.abs(f / (m2 / s) - 1.0)) < ct.TABLE_RTOL
        assert np.max(np.abs(g / (m4 / s) - 1.0)) < ct.TABLE_RTOL


def test_busy_period_moments_are_those_of_an_agent_that_exited_in_it() -> None:
    """a₂ = E[e(τ)² | exit before τ] and a₄ likewise, against a quadrature over the exit density: an agent that
    exits at t sits at ±1 and diffuses for τ − t, so E[e²] = 1 + τ − t and E[e⁴] = 1 + 6(τ − t) + 3(τ − t)²."""
    from cnet_env import theory

    for slot in (0.05, 0.4, 2.0):
        _, a2, a4 = cc._busy_period(slot)
        y, w = np.polynomial.legendre.leggauss(200)
        t = 0.5 * slot * (y + 1.0)
        f = np.asarray(theory.single_exit_density(t)) * 0.5 * slot * w
        r = slot - t
        assert a2 == pytest.approx(f @ (1.0 + r) / f.sum(), rel=1e-9)
        assert a4 == pytest.approx(f @ (1.0 + 6.0 * r + 3.0 * r * r) / f.sum(), rel=1e-9)


@pytest.mark.parametrize(("n", "rho", "window"), [(2, 0.5, 1.0), (12, 0.7, 1.0), (6, 0.9, 0.25), (72, 0.3, 2.0)])
def test_drawn_gaps_follow_the_law_and_the_state_means_are_right(n: int, rho: float, window: float) -> None:
    """The drawn gaps against their exact law, P(T > τ + v) = Σ_m P(M = m)(1 − v/W)₊^m (S(τ + v)/S(τ))^(N − m)
    (Kolmogorov–Smirnov, on a fine grid of v), with mean E[T] of the quadrature; and the conditional means of the
    state at the gaps' ends against two identities the simulation does not use: E[Σeᵢ(T)²] = N·E[T] (optional
    stopping) and E[Σeᵢ(T)⁴]/6 = E[∫₀ᵀ|e|² dt] (the quadrature's, from the killed second moment over time)."""
    delta = _delta(rho, n)
    law = cc.CarrierSenseGaps(delta, window, 1.0)
    gap, piece, quartic = law.draw(np.random.default_rng(7), (200_000,), n)
    mean_gap, state, _, _ = cc._exact_sums(delta, window, 1.0, n)
    assert gap.min() >= 1.0
    for sample, mean in ((gap, mean_gap), (piece, n * mean_gap), (quartic, state)):
        assert abs(sample.mean() - mean) < Z_TOL * sample.std() / math.sqrt(sample.size), (sample.mean(), mean)
    # the survival of T on a grid of v, exactly
    d2 = delta * delta
    slot, w_u = 1.0 / d2, window / d2
    v = np.linspace(0.0, 3.0 * mean_gap, 600)
    neg_log_tau = cc._busy_period(slot)[0]
    ratio = np.exp(neg_log_tau - ct.neg_log_survival(slot + v / d2))
    m = np.arange(n + 1)[:, None]
    weight = stats.binom.pmf(m[:, 0], n, -math.expm1(-neg_log_tau))
    survival = weight @ (np.clip(1.0 - v / d2 / w_u, 0.0, 1.0) ** m * ratio ** (n - m))
    empirical = (gap[None, :] - 1.0 > v[:, None]).mean(axis=1)
    # Kolmogorov–Smirnov at a false-alarm rate of 1e-5 (2e^(−2c²)); the grid's sup is at most the full one
    assert np.max(np.abs(empirical - survival)) < 2.47 / math.sqrt(gap.size)


def test_pending_count_is_binomial() -> None:
    """M, the agents pending when the channel frees, is drawn by inverting the distribution function of
    Binomial(N, 1 − S(τ)): the draws pass a chi-square test against it."""
    n, q = 12, 0.3
    cdf = cc._binomial_cdf(n, -math.log1p(-q))
    draws = np.searchsorted(cdf, np.random.default_rng(3).random(100_000), side="right")
    counts = np.bincount(draws, minlength=n + 1)
    expected = stats.binom.pmf(np.arange(n + 1), n, q) * draws.size
    keep = expected > 5
    chi2 = (((counts - expected) ** 2 / expected)[keep]).sum()
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-4


# --------------------------------------------------------------------------- the answers
@pytest.mark.parametrize(("n", "rho", "mac", "loss_prob"),
                         [(2, 0.3, "aloha", 0.0), (12, 0.7, "aloha", 0.0), (72, 1.0, "aloha", 0.0),
                          (6, 0.5, "bernoulli", 0.3), (3, 0.8, "ideal", 0.0)])
def test_event_answer_matches_the_exact_cost(n: int, rho: float, mac: str, loss_prob: float) -> None:
    """The simulation against the renewal-reward quadrature (cost_exact), cost and load, within Z_TOL standard
    errors; on pure ALOHA no packet is lost (no two starts ever overlap)."""
    delta = _delta(rho, n)
    run = cc.simulate(cc.CarrierSenseExit(delta), n, 1.0, mac, loss_prob=loss_prob, n_copies=256,
                      rng=np.random.default_rng(11), target_rel_stderr=0.003)
    exact = cc.cost_exact(delta, n, 1.0, loss_prob=loss_prob, mac=mac)
    assert abs(run.normalized_cost - exact.normalized_cost) < Z_TOL * run.stderr, (run, exact)
    assert run.load == pytest.approx(exact.load, rel=0.01)
    if mac != "bernoulli":
        assert run.loss_rate == 0.0
    else:
        assert run.loss_rate == pytest.approx(loss_prob, abs=0.01)


@pytest.mark.parametrize(("n", "rho", "mac", "loss_prob"),
                         [(2, 0.3, "aloha", 0.0), (12, 0.7, "aloha", 0.0), (72, 1.0, "aloha", 0.0),
                          (6, 0.5, "bernoulli", 0.3), (3, 0.8, "ideal", 0.0)])
def test_a_window_of_zero_matches_its_exact_cost(n: int, rho: float, mac: str, loss_prob: float) -> None:
    """W = 0: the pending agents start together as the channel frees (collisions on pure ALOHA, each packet its
    coin on ``bernoulli``, all arriving on ``ideal``). The simulation (groups through the channel's verdict and
    continuous.advance's bookkeeping) against the renewal-reward formula (cost_exact's E[P·(1 − π(M))] term), two
    routes that share only the gap law's moments: cost within Z_TOL standard errors; the load (packets, not
    starts) within 1 %, and the loss rate against the formula's own E[C·(1 − π)]/E[C] within 0.01."""
    delta = _delta(rho, n)
    run = cc.simulate(cc.CarrierSenseExit(delta, 0.0), n, 1.0, mac, loss_prob=loss_prob, n_copies=256,
                      rng=np.random.default_rng(12), target_rel_stderr=0.003)
    exact = cc.cost_exact(delta, n, 1.0, 0.0, loss_prob=loss_prob, mac=mac)
    assert abs(run.normalized_cost - exact.normalized_cost) < Z_TOL * run.stderr, (run, exact)
    assert run.load == pytest.approx(exact.load, rel=0.01)
    _, _, _, weight = cc._exact_sums(delta, 0.0, 1.0, n)
    starts = np.maximum(np.arange(n + 1), 1)
    per_packet = {"aloha": np.where(starts > 1, 1.0, 0.0), "bernoulli": np.full(n + 1, loss_prob),
                  "ideal": np.zeros(n + 1)}[mac]
    assert run.loss_rate == pytest.approx(float(weight @ (starts * per_packet) / (weight @ starts)), abs=0.01)
    if mac == "aloha" and rho >= 0.7:
        assert run.loss_rate > 0.02  # the groups do collide: the case is not vacuous


def test_a_window_of_zero_draws_groups_of_the_pending_agents() -> None:
    """draw_starts with W = 0: a gap is τ exactly when M >= 1 agents are pending, and C = M packets close it;
    when none is, a fresh trigger closes it after τ, one packet. P(C = c) against the binomial weights
    (chi-square over 2e5 gaps, p > 1e-4); with W > 0, draw and draw_starts draw the same gaps from one seed."""
    n, tau = 6, 1.0
    law = cc.CarrierSenseExit(_delta(0.6, n), 0.0).gaps(tau)
    gaps, counts, piece, quartic = law.draw_starts(np.random.default_rng(5), (200_000,), n)
    d2 = law.delta**2
    neg_log, _, _ = cc._busy_period(tau / d2)
    weight = stats.binom.pmf(np.arange(n + 1), n, -math.expm1(-neg_log))
    together = np.abs(gaps - tau) <= 1e-12 * tau
    assert np.all(gaps >= tau * (1 - 1e-12))
    observed = np.bincount(np.where(together, counts, 0), minlength=n + 1)
    assert np.all(counts[~together] == 1)
    expected = weight * counts.size
    keep = expected > 20
    chi2 = float((((observed - expected) ** 2 / expected)[keep]).sum())
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-4
    # the state's conditional means against the quadrature's E[T], E[∫|e|²] and E[P | M] (by M, where drawn often)
    mean_gap, state, piece_given, _ = cc._exact_sums(law.delta, 0.0, tau, n)
    groups = np.where(together, counts, 0)
    for sample, mean in [(gaps, mean_gap), (piece, n * mean_gap), (quartic, state)] + [
            (piece[groups == m], piece_given[m]) for m in range(n + 1) if observed[m] > 1000]:
        # a group's piece (M >= 1) is one number: its spread is 0 and it must agree to rounding
        tolerance = Z_TOL * sample.std() / math.sqrt(sample.size) + 1e-12 * abs(mean)
        assert abs(sample.mean() - mean) < tolerance, (sample.mean(), mean)
    windowed = cc.CarrierSenseExit(_delta(0.6, n), 0.3).gaps(tau)
    three = windowed.draw(np.random.default_rng(6), (64, 8), n)
    four = windowed.draw_starts(np.random.default_rng(6), (64, 8), n)
    for a, b in zip(three, (four[0], four[2], four[3]), strict=True):
        assert np.array_equal(a, b)
    assert np.all(four[1] == 1)


def test_exact_cost_quadrature_is_converged_and_carrier_sense_beats_et_on_aloha() -> None:
    """Doubling the panels and nodes moves cost_exact by < 1e-10 relative; with the same Δ, ET-CS on pure ALOHA
    costs less than ET there (its exact cost, theory.et_aloha_cost_exact) at high load, where ET loses packets."""
    from cnet_env import theory

    delta = _delta(0.9, 6)
    base = cc.cost_exact(delta, 6).normalized_cost
    panels, nodes = cc._PANELS, cc._NODES
    try:
        cc._PANELS, cc._NODES = 2 * panels, 2 * nodes
        cc._exact_sums.cache_clear()
        assert cc.cost_exact(delta, 6).normalized_cost == pytest.approx(base, rel=1e-10)
    finally:
        cc._PANELS, cc._NODES = panels, nodes
        cc._exact_sums.cache_clear()
    assert base < float(theory.et_aloha_cost_exact(0.9, 6))


def test_evaluate_answers_et_cs_event_by_event_where_it_can() -> None:
    """ET-CS on the event channels of the complete graph is answered event by event (no steps), with a window of 0
    (every pending agent starts at once) too; a general graph, CSMA and slotted ALOHA are extrapolated; ET itself
    keeps its own form."""
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.04, dt=0.01)
    assert continuous_mode(EventTriggeredCarrierSense(1.0, backoff=0.04), config) == "event"
    assert continuous_mode(EventTriggeredCarrierSense(1.0), config) == "event"  # None: τ
    assert continuous_mode(EventTriggeredCarrierSense(1.0, backoff=0.0), config) == "event"
    for other in (ConsensusConfig(n_agents=4, mac="aloha", tau=0.04, dt=0.01, graph="ring"),
                  ConsensusConfig(n_agents=3, mac="csma", tau=0.04, dt=0.01),
                  ConsensusConfig(n_agents=3, mac="slotted_aloha", tau=0.04, dt=0.01)):
        assert continuous_mode(EventTriggeredCarrierSense(1.0, backoff=0.04), other) == "extrapolated"
    assert continuous_mode(EventTriggered(1.0), config) == "event"
    assert not ct.supports(EventTriggeredCarrierSense(1.0), config)  # not the plain renewal simulator's
    record = run_point(build_point("et_cs", "aloha", 6, 0.5), seed=0, n_copies=64, target_rel_stderr=0.02)
    assert record["time_model"] == "event" and record["steps"] == 0 and record["events"] > 0
    exact = cc.cost_exact(record["delta"], 6, backoff=record["backoff"])
    assert abs(record["normalized_cost"] - exact.normalized_cost) < Z_TOL * record["stderr"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = evaluate(EventTriggeredCarrierSense(1.0, backoff=0.02), config, n_copies=16, seed=0,
                          target_rel_stderr=0.05)
    assert result.time_model == "event" and result.collision_rate == 0.0


def test_the_cli_record_carries_the_exact_cost() -> None:
    """``python -m baselines.evaluate --policy et_cs`` adds the exact cost and its z to an event-by-event record,
    and leaves any other record as it is."""
    from baselines.evaluate import with_carrier_sense_exact

    record = {"policy": "et_cs", "mac": "aloha", "time_model": "event", "delta": 1.5, "n_agents": 6, "tau": 1.0,
              "backoff": 0.5,
              "loss_prob": None, "normalized_cost": 2.0, "stderr": 0.01, "theory_exact": None}
    out = with_carrier_sense_exact(record)
    exact = cc.cost_exact(1.5, 6, 1.0, 0.5).normalized_cost
    assert out["theory_exact"] == exact and out["z_theory_exact"] == pytest.approx((2.0 - exact) / 0.01, rel=1e-12)
    for other in ({**record, "time_model": "extrapolated"}, {**record, "policy": "et"}):
        assert with_carrier_sense_exact(other) == other


def test_bad_arguments_are_refused() -> None:
    """Δ, the window and τ/Δ² are checked where the law is made; cost_exact checks p."""
    with pytest.raises(ValueError, match="delta"):
        cc.CarrierSenseExit(-1.0)
    with pytest.raises(ValueError, match="backoff"):
        cc.CarrierSenseExit(1.0, backoff=-0.5)
    with pytest.raises(ValueError, match="draw_starts"):  # a window of 0 starts groups: the 3-tuple draw refuses
        cc.CarrierSenseExit(1.0, backoff=0.0).gaps(1.0).draw(np.random.default_rng(0), (2, 2), 3)
    with pytest.raises(ValueError, match="mac"):
        cc.cost_exact(1.0, 3, mac="csma")
    with pytest.raises(ValueError, match="loss_prob"):  # a coin's p on a channel without coins: refused, not ignored
        cc.cost_exact(1.0, 3, loss_prob=0.2, mac="aloha")
    with pytest.raises(ValueError, match="tau/delta"):
        cc.CarrierSenseExit(0.1).gaps(10.0)
    with pytest.raises(ValueError, match="loss_prob"):
        cc.cost_exact(1.0, 3, loss_prob=1.0)
    with pytest.raises(ValueError, match="law"):
        cc.simulate(ct.ThresholdExit(1.0), 3, 1.0, rng=np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mac"):
        cc.simulate(cc.CarrierSenseExit(1.0), 3, 1.0, "csma", rng=np.random.default_rng(0))


# --------------------------------------------------------------------------- against the grids (slow)
class _CarrierSenseOnTheGrids(EventTriggeredCarrierSense):
    """The same rule, answered by the extrapolation over three grids with the same estimators (the answer before
    issue 30)."""

    time_model = "extrapolate"
    estimator_contract = EventTriggeredCarrierSense.estimator_contract


@pytest.mark.slow  # about 10 CPU-seconds a point: `pytest -m "not slow"` leaves it out
@pytest.mark.parametrize(("n_agents", "rho", "window"),
                         [(2, 0.3, None), (2, 0.9, None), (3, 0.6, None), (6, 0.5, None), (12, 0.7, None),
                          (72, 0.4, None), (2, 0.9, 0.0), (6, 0.5, 0.0), (12, 0.7, 0.0)])
def test_event_answer_agrees_with_richardson_and_a_grid_eight_times_finer(n_agents: int, rho: float,
                                                                          window: float | None) -> None:
    """The default answer (event by event) against (a) the Richardson extrapolation over dt, 2dt, 4dt (dt of about
    SLOW_STEPS_PER_EVENT steps per mean gap) and (b) an independent grid answer at dt/8 whose error includes its own
    first-order discretisation error (the distance to an independent grid answer at dt/4), within 3 combined standard
    errors; the grid rule is the package's (``build_point("et_cs", "aloha", …)``: Δ for the continuous trigger, the
    window τ, or 0: every pending agent starts as the channel frees, the groups collide), with the same estimators
    and the point's warm-up (grid_checks.grid_answers). Also against the exact cost. Power: see RICHARDSON_TARGET
    and GRID_TARGET (a bias of about 2–5 % of the cost fails the Richardson check, of about 6 % the dt/8 one)."""
    point = build_point("et_cs", "aloha", n_agents, rho, steps_per_event=SLOW_STEPS_PER_EVENT, backoff=window)
    config, delta, window = point.config, point.params["delta"], point.params["backoff"]
    default = evaluate(point.make_policy(), config, n_copies=256, seed=1, target_rel_stderr=0.003)
    assert default.time_model == "event"
    richardson, fine, finer = grid_answers(_CarrierSenseOnTheGrids(delta, backoff=window), config, schedule_hint(point),
                                           richardson_target=RICHARDSON_TARGET, grid_target=GRID_TARGET,
                                           richardson_max_steps=60_000, grid_max_steps=15_000)
    value, error = default.normalized_cost, default.stderr
    exact = cc.cost_exact(delta, n_agents, config.tau, window).normalized_cost
    z_richardson, z_finer, finer_error = against_grids(default, richardson, fine, finer)
    print(f"ET-CS N={n_agents} rho={rho} W={window} (dt={config.dt:.4g}): event {value:.4f}±{error:.4f} "
          f"(exact {exact:.4f}, z={(value - exact) / error:+.2f}), "
          f"Richardson {richardson.normalized_cost:.4f}±{richardson.stderr:.4f} (z={z_richardson:+.2f}), "
          f"dt/8 {finer.normalized_cost:.4f}±{finer_error:.4f} (z={z_finer:+.2f})")
    assert abs(value - exact) < Z_TOL * error
    assert abs(z_richardson) < 3.0, (richardson.normalized_cost, richardson.stderr, value, error)
    assert abs(z_finer) < 3.0, (finer.normalized_cost, finer_error, value, error)
