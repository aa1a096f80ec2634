"""The continuous-time ET system simulated event by event (cnet_env.evaluation.continuous), and the exact ALOHA formula.

* The tables: the interpolated gap and conditional moments agree with direct evaluation to TABLE_RTOL at the
  knots' midpoints (where cubic Hermite interpolation is worst); the killed moments agree with the theory module
  and with Dynkin's formula; the drawn gaps follow S(t)^N (Kolmogorov–Smirnov, and the mean against
  et_interevent_mean).
* The bookkeeping: how long each piece stays in the backlog is checked against a plain loop over the gaps, and
  splitting a run into chunks changes no sum.
* The answers: against the closed forms — pure ALOHA's exact cost (derived by a different route: a two-state
  chain over the gaps, no simulation) and Theorem 4's structure on bernoulli and ideal — within 4.5 standard
  errors (fixed seeds; a 4.5σ miss has probability 7e-6 per check).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from scipy import integrate, stats

from cnet_env import theory
from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import continuous_mode, evaluate
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig

Z_TOL = 4.5


def test_table_interpolation_error_is_below_table_rtol() -> None:
    law = ct.exit_time_law()
    x = law.x0 + law.step * (np.arange(law.values.shape[1] - 1) + 0.5)
    u, f_ratio, g_ratio = law.interpolate(x)
    u_direct = ct.exit_time_for(np.exp(x))
    s, m2, m4 = ct.killed_moments(u_direct)
    assert np.max(np.abs(u / u_direct - 1)) < ct.TABLE_RTOL
    assert np.max(np.abs(f_ratio / (m2 / s) - 1)) < ct.TABLE_RTOL
    assert np.max(np.abs(g_ratio / (m4 / s) - 1)) < ct.TABLE_RTOL
    # and the table inverts what it claims to: −log S(u(x)) = e^x
    assert np.max(np.abs(ct.neg_log_survival(u_direct) / np.exp(x) - 1)) < 1e-12


def test_killed_moments_match_the_theory_module_and_dynkin() -> None:
    """S and m₂ as in cnet_env.theory (another implementation of the same series); m₄ by Dynkin's formula
    m₄(u) = 6∫₀ᵘ m₂ − (1 − S(u)) (E[W⁴] at the stopped time), computed by quadrature of theory's m₂."""
    u = np.geomspace(2e-3, 20.0, 40)
    s, m2, m4 = ct.killed_moments(u)
    np.testing.assert_allclose(s, theory.single_survival(u), rtol=1e-12)
    np.testing.assert_allclose(m2, theory.single_killed_second_moment(u), rtol=1e-12)
    for ui, m4i, si in zip(u[::5], m4[::5], s[::5], strict=True):
        integral = integrate.quad(lambda v: float(theory.single_killed_second_moment(v)), 0.0, ui,
                                  epsabs=1e-15, epsrel=1e-12, limit=200)[0]
        assert m4i == pytest.approx(6.0 * integral - (1.0 - si), rel=1e-7, abs=1e-15)


@pytest.mark.parametrize("n_agents", [2, 12, 72])
def test_drawn_gaps_follow_the_survival_function(n_agents: int) -> None:
    """200 000 gaps: the KS test against P(T <= t) = 1 − S(t)^N (Δ = 1) does not reject at the 1e-4 level, and
    the mean is E[T_ET] within 4.5 standard errors."""
    u, _, _ = ct.exit_time_law().draw(np.random.default_rng(n_agents), (200_000,), n_agents)
    ks = stats.kstest(u, lambda t: 1.0 - np.asarray(theory.single_survival(np.maximum(t, 0.0))) ** n_agents)
    assert ks.pvalue > 1e-4, ks
    mean = theory.et_interevent_mean(n_agents)
    assert abs(u.mean() - mean) < Z_TOL * u.std() / math.sqrt(u.size)


def _stays_by_loop(gaps: np.ndarray, delivered: np.ndarray, tau: float) -> np.ndarray:
    """For one copy: gap k's piece stays from the gap's end until the arrival of the first delivered packet
    started at or after it (NaN where none follows)."""
    starts = np.concatenate([[0.0], np.cumsum(gaps)])
    out = np.full(gaps.size, np.nan)
    for k in range(gaps.size):
        for j in range(k + 1, gaps.size):
            if delivered[j]:
                out[k] = starts[j] + tau - starts[k + 1]
                break
    return out


@pytest.mark.parametrize("mac", ["aloha", "bernoulli", "ideal"])
def test_piece_stays_and_chunking(mac: str) -> None:
    """process_chunk's cost Σ piece·stay + Σ quartic equals the loop's, in one chunk or in five; ALOHA's packet
    j is delivered iff the gaps on both sides of its start are at least τ."""
    rng = np.random.default_rng(7)
    r, m, tau = 3, 400, 0.3
    gaps = rng.exponential(0.4, (r, m))
    piece, quartic = rng.random((r, m)), rng.random((r, m))
    coin = rng.random((r, m)) > 0.4
    long = gaps >= tau
    if mac == "aloha":
        delivered = np.concatenate([np.ones((r, 1), bool), long[:, :-1]], axis=1) & long
    elif mac == "bernoulli":
        delivered = coin
    else:
        delivered = np.ones((r, m), bool)
    measured = m - 50  # the last 50 gaps only drain
    expected = np.zeros(r)
    for c in range(r):
        stays = _stays_by_loop(gaps[c], delivered[c], tau)[:measured]
        assert not np.isnan(stays).any()
        expected[c] = (piece[c, :measured] * stays).sum() + quartic[c, :measured].sum()
    for bounds in ([0, measured, m], [0, 17, 120, 121, 300, measured, measured + 10, m]):
        state = ct.CopySums(r)
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            ct.process_chunk(state, gaps[:, lo:hi], piece[:, lo:hi], quartic[:, lo:hi], coin[:, lo:hi], tau, mac,
                             measured=hi <= measured)
        assert not state.waiting.any()
        np.testing.assert_allclose(state.cost, expected, rtol=1e-12)
        np.testing.assert_allclose(state.time, gaps[:, :measured].sum(axis=1), rtol=1e-12)
        assert state.gaps == measured
        np.testing.assert_array_equal(state.lost, (~delivered[:, 1:measured]).sum(axis=1))


@pytest.mark.parametrize(
    ("mac", "n_agents", "rho"),
    [("aloha", 6, 0.8), ("aloha", 2, 0.3), ("aloha", 72, 1.0), ("bernoulli", 12, 0.7), ("ideal", 3, 0.5)],
)
def test_event_answers_match_the_exact_formulas(mac: str, n_agents: int, rho: float) -> None:
    """The simulated continuous-time cost against the closed form, within 4.5 standard errors at 0.3 % relative
    standard error (at ρ >= 0.6 on ALOHA Theorem 4 lies 4–15 % below: tens of standard errors), and the loss
    rate against Lemma 3's p_PA (ALOHA; exact there) or the coin's p."""
    tau = 1.0
    p = float(theory.aloha_loss_prob(rho, n_agents)) if mac != "ideal" else 0.0
    config = ConsensusConfig(n_agents=n_agents, mac=mac, tau=tau, dt=tau / 8,
                             loss_prob=p if mac == "bernoulli" else 0.1)
    result = evaluate(EventTriggered(et_delta_for_load(rho, n_agents, tau)), config, n_copies=256, seed=11,
                      target_rel_stderr=0.003)
    assert result.time_model == "event" and result.estimator == "event" and result.steps == 0
    assert result.events >= 2048 and result.levels == []
    assert result.discretization_error == pytest.approx(ct.TABLE_RTOL * result.normalized_cost)
    exact = (float(theory.et_aloha_cost_exact(rho, n_agents)) if mac == "aloha"
             else float(theory.et_cost_normalized(rho, n_agents, p)))
    z = (result.normalized_cost - exact) / result.stderr
    assert abs(z) < Z_TOL, (result.normalized_cost, result.stderr, exact)
    if mac == "aloha" and rho >= 0.6:
        assert (result.normalized_cost - float(theory.et_aloha_cost(rho, n_agents))) / result.stderr > 10
    packets = result.load / tau * result.sim_time * result.n_copies
    # neighbouring packets share a gap: allow three times the binomial variance
    loss_se = math.sqrt(3 * p * (1 - p) / packets) if p > 0 else 0.0
    assert abs(result.loss_rate - p) <= Z_TOL * loss_se + 1e-12
    assert result.load == pytest.approx(rho, rel=0.01)
    assert result.collision_rate == (result.loss_rate if mac == "aloha" else 0.0)


def test_event_answers_are_reproducible_and_checked() -> None:
    config = ConsensusConfig(n_agents=4, mac="aloha", tau=1.0, dt=0.25)
    policy = EventTriggered(et_delta_for_load(0.5, 4, 1.0))
    a = evaluate(policy, config, n_copies=64, seed=3, target_rel_stderr=0.01)
    b = evaluate(policy, config, n_copies=64, seed=3, target_rel_stderr=0.01)
    c = evaluate(policy, config, n_copies=64, seed=4, target_rel_stderr=0.01)
    assert (a.normalized_cost, a.stderr, a.load) == (b.normalized_cost, b.stderr, b.load)
    assert a.normalized_cost != c.normalized_cost
    with pytest.raises(ValueError, match="warmup_steps is a grid setting"):
        evaluate(policy, config, warmup_steps=10)
    with pytest.raises(ValueError, match="variance_reduction='plain'"):
        evaluate(policy, config, variance_reduction="plain")
    with pytest.raises(ValueError, match="n_copies must be >= 2"):
        evaluate(policy, config, n_copies=1)
    # max_steps caps the simulated time per copy at max_steps·dt: a target that cannot be met says so
    with pytest.warns(RuntimeWarning, match="was not reached within max_steps"):
        short = evaluate(policy, config, n_copies=16, max_steps=40, target_rel_stderr=1e-4)
    assert short.stderr > 1e-4 * short.normalized_cost
    # the grid answer is still there
    grid = evaluate(policy, config, grid=True, n_copies=16, max_steps=400, target_rel_stderr=1.0)
    assert grid.time_model == "grid" and grid.steps > 0 and grid.events == 0


def _random_sending_cost(rho: float, mac: str, p: float = 0.0) -> float:
    """The exact normalised cost of independent Poisson sending (total rate μ = ρ/τ), by the renewal argument of
    theory.et_aloha_cost_exact (docs/theory-notes.md) with exponential gaps and eᵢ(T) ~ N(0, T) given T: on ALOHA
    the two-state chain over the gaps, on bernoulli/ideal Lemma 2 with ∫₀ᵀ e₁² of mean E[T²]/2 = 1/μ², i.e.
    J̃ = 1/ρ + p/((1 − p)ρ) + 1. Derived by hand, not by the simulator: a reference for it. τ = 1."""
    mu = rho
    if mac != "aloha":
        return 1.0 / rho + p / ((1.0 - p) * rho) + 1.0
    mean = 1.0 / mu
    p_long = math.exp(-rho)
    short = (1.0 - p_long * (1.0 + rho)) / mu  # E[T; T < τ], and E[e₁(T)²; T < τ] alike
    long = mean - short
    v1 = short / p_long + (1.0 - p_long) * mean / p_long**2
    v0 = v1 + mean / p_long
    return (long * (v1 + 1.0) + short * (v0 + 1.0) + 1.0 / mu**2) / mean


@pytest.mark.parametrize(("mac", "rho"), [("aloha", 0.3), ("aloha", 0.8), ("bernoulli", 0.6), ("ideal", 0.5)])
def test_random_sending_event_by_event_matches_its_renewal_formula(mac: str, rho: float) -> None:
    """RandomTrigger's continuous-time answer (Poisson starts) against its exact renewal cost, within 4.5 standard
    errors at 0.3 %; ALOHA's loss rate is 1 − e^{−2ρ}."""
    from cnet_env.policies import RandomTrigger, random_rate_for_load

    n_agents, p = 3, 0.3
    config = ConsensusConfig(n_agents=n_agents, mac=mac, tau=1.0, dt=0.125, loss_prob=p if mac == "bernoulli" else 0.1)
    result = evaluate(RandomTrigger(random_rate_for_load(rho, n_agents, 1.0)), config, n_copies=256, seed=5,
                      target_rel_stderr=0.003)
    assert result.time_model == "event"
    exact = _random_sending_cost(rho, mac, p if mac == "bernoulli" else 0.0)
    assert abs(result.normalized_cost - exact) < Z_TOL * result.stderr, (result.normalized_cost, exact)
    if mac == "aloha":
        packets = result.load * result.sim_time * result.n_copies
        loss = 1.0 - math.exp(-2.0 * rho)
        assert abs(result.loss_rate - loss) < Z_TOL * math.sqrt(3 * loss * (1 - loss) / packets)


def test_which_rules_are_simulated_event_by_event() -> None:
    """The threshold trigger and random sending themselves on aloha, bernoulli, ideal on the complete graph; a
    subclass (ET-CS), other channels, or a general graph off pure ALOHA fall back to the extrapolation over grids."""
    from cnet_env.policies import RandomTrigger

    et = EventTriggered(1.0)
    for mac in ct.EVENT_CHANNELS:
        assert continuous_mode(et, ConsensusConfig(n_agents=3, mac=mac, tau=0.04, dt=0.01)) == "event"
        assert continuous_mode(RandomTrigger(2.0), ConsensusConfig(n_agents=3, mac=mac, tau=0.04, dt=0.01)) == "event"
    assert ct.gap_law_of(et) == ct.ThresholdExit(1.0)

    class Subclass(EventTriggered):  # changes nothing, declares nothing: not trusted with the parent's law
        pass

    assert continuous_mode(Subclass(1.0), ConsensusConfig(n_agents=3, mac="aloha", tau=0.04, dt=0.01)) == "extrapolated"
    # non-persistent CSMA has its own event form (tests/evaluation/test_event_csma.py)
    assert continuous_mode(et, ConsensusConfig(n_agents=3, mac="csma", tau=0.04, dt=0.01)) == "event"
    # slotted ALOHA has its own slot-by-slot form: tests/evaluation/test_event_slotted.py
    assert continuous_mode(et, ConsensusConfig(n_agents=3, mac="slotted_aloha", tau=0.04, dt=0.01)) == "event"
    # a general graph (or mixing < 1) on pure ALOHA has its own per-receiver event form
    # (tests/evaluation/test_event_graph.py); on bernoulli it is extrapolated
    ring = ConsensusConfig(n_agents=4, mac="aloha", tau=0.04, dt=0.01, graph="ring")
    assert continuous_mode(et, ring) == "event" and not ct.supports(et, ring)
    mixed = ConsensusConfig(n_agents=4, mac="aloha", tau=0.04, dt=0.01, mixing=0.5)
    assert continuous_mode(et, mixed) == "event" and not ct.supports(et, mixed)
    lossy_ring = dataclasses.replace(ring, mac="bernoulli", loss_prob=0.1)
    assert continuous_mode(et, lossy_ring) == "extrapolated"
    # carrier sense has its own event form, any backoff window (tests/evaluation/test_event_carrier_sense.py)
    for window in (0.04, 0.0):
        cs = EventTriggeredCarrierSense(1.0, backoff=window)
        assert continuous_mode(cs, ConsensusConfig(n_agents=3, mac="aloha", tau=0.04, dt=0.01)) == "event"


def test_exact_aloha_cost_against_theorem_4() -> None:
    """The two meet as ρ → 0, where losses vanish (relative difference at most 2·p_PA). At high load the exact
    cost is far above Theorem 4 (runs of losses cost more than independent ones: > 10 % at ρ = 1). In between it
    may dip a little below (a short gap loses a smaller piece than Theorem 4's mean charge E[T]): by less than
    0.05 %, which the simulation cannot resolve and the test pins."""
    rho = np.geomspace(1e-3, 1.0, 40)
    for n in (2, 6, 12, 72):
        exact = np.asarray(theory.et_aloha_cost_exact(rho, n))
        paper = np.asarray(theory.et_aloha_cost(rho, n))
        ratio = exact / paper - 1
        assert np.all(ratio > -5e-4)
        assert ratio[-1] > 0.10
        p = np.asarray(theory.aloha_loss_prob(rho, n))
        low = rho < 0.05
        assert np.all(np.abs(ratio[low]) <= 2 * p[low] + 1e-12)
    with pytest.raises(ValueError, match="rho"):
        theory.et_aloha_cost_exact(0.0, 3)
    for extreme in (40.0, 60.0, 200.0):  # P(T >= τ)² underflows: infinite, as Theorem 4 there
        assert math.isinf(theory.et_aloha_cost_exact(extreme, 72))


def test_simulate_checks_its_arguments_and_stops_at_its_target() -> None:
    with pytest.raises(ValueError, match="mac must be one of"):
        ct.simulate(ct.ThresholdExit(1.0), 3, 0.1, "tdma", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="n_copies must be an integer >= 2"):
        ct.simulate(ct.ThresholdExit(1.0), 3, 0.1, "aloha", n_copies=1, rng=np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run = ct.simulate(ct.ThresholdExit(1.0), 3, 0.1, "ideal", n_copies=8, rng=np.random.default_rng(0),
                          target_rel_stderr=0.05)
    assert run.target_reached and run.loss_rate == 0.0


def test_exact_crossover_with_tt() -> None:
    """At the returned load ET's exact cost equals Theorem 3's, below it ET is cheaper, above it dearer; it comes
    no later than Theorem 4's crossover, since the exact cost is above Theorem 4 near the crossovers."""
    for n in (2, 3, 6, 12):
        star = theory.et_aloha_tt_crossover_load_exact(n)
        assert 0.0 < star < 1.0
        assert theory.et_aloha_cost_exact(star, n) == pytest.approx(theory.tt_tdma_cost(star), rel=1e-9)
        assert theory.et_aloha_cost_exact(0.99 * star, n) < theory.tt_tdma_cost(0.99 * star)
        assert theory.et_aloha_cost_exact(1.01 * star, n) > theory.tt_tdma_cost(1.01 * star)
        assert star <= theory.et_aloha_tt_crossover_load(n)
    assert theory.et_aloha_tt_crossover_load_exact(72) == 0.0  # ET loses at every load (as by Theorem 4)
