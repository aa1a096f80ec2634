"""ET (and random sending) on slotted ALOHA in continuous time, simulated slot by slot
(cnet_env.evaluation.continuous_slotted).

* The slot table: the conditional moments of an exited agent's state at the slot's closing boundary agree with
  a direct quadrature over the exit density (another route than the killed moments' differences).
* The draws: (K, M) follow P(K = k, M = m) = C(N, m)·d_kᵐ·s_k^(N−m) (chi-square).
* The answers: against cnet_env.theory.et_slotted_aloha_cost_exact (derived by sums over the slot index, no
  simulation) within 4.5 standard errors (fixed seeds; a 4.5σ miss has probability 7e-6 per check), with the
  load and packet loss of the same theory; random sending against its renewal formula, derived here;
  ``evaluate`` and the command line answer event by event.
* Slow: against the Richardson extrapolation over three grids and a grid 8× finer at six points, within 3
  combined standard errors (issue 30 item 6's criterion; the grid's own first-order error is estimated from a
  grid at dt/4 and included).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import warnings

import numpy as np
import pytest
from grid_checks import against_grids, grid_answers
from scipy import integrate, stats

from cnet_env import theory
from cnet_env.evaluation import ScheduleHint, continuous_mode, continuous_slotted, evaluate
from cnet_env.evaluation import continuous as ct
from cnet_env.policies import EventTriggered, RandomTrigger
from cnet_env.sim.channels import CHANNELS, SlottedAlohaChannel
from cnet_env.sim.config import ConsensusConfig

Z_TOL = 4.5


def _delta(rho: float, n_agents: int) -> float:
    """Δ of the continuous trigger at nominal load ρ with τ = 1."""
    return math.sqrt(1.0 / (rho * theory.et_interevent_mean(n_agents)))


def test_slot_table_moments_match_a_quadrature_over_the_exit_time() -> None:
    """An agent that exits at t inside slot k sits at ±1 and diffuses for r = kτ − t more, so
    E[e² | exit in slot k] = E[1 + r] and E[e⁴ | exit in slot k] = E[1 + 6r + 3r²] over the exit density f on the
    slot; the table has them from killed-moment differences (optional stopping). Survivors: m_j/S directly."""
    for slot in (0.05, 0.4, 2.0):
        table = continuous_slotted.SlotTable(slot)
        table.cover(5.0)
        for k in (1, 2, 5, 17):
            lo, hi = (k - 1) * slot, k * slot

            def moment(weight, lo=lo, hi=hi):
                return integrate.quad(lambda t: weight(hi - t) * float(theory.single_exit_density(t)), lo, hi,
                                      epsabs=0.0, epsrel=1e-12, limit=200)[0]

            mass = moment(lambda r: 1.0)
            assert mass == pytest.approx(float(theory.single_survival(lo) - theory.single_survival(hi)), rel=1e-9)
            assert table.exit_square[k] == pytest.approx(moment(lambda r: 1.0 + r) / mass, rel=1e-9)
            assert table.exit_quartic[k] == pytest.approx(moment(lambda r: 1.0 + 6 * r + 3 * r * r) / mass, rel=1e-9)
            s, m2, m4 = ct.killed_moments(np.array([hi]))
            assert table.stay_square[k] == pytest.approx(float(m2[0] / s[0]), rel=1e-12)
            assert table.stay_quartic[k] == pytest.approx(float(m4[0] / s[0]), rel=1e-12)
            assert math.exp(-table.neg_log_survival[k]) == pytest.approx(float(s[0]), rel=1e-10)


@pytest.mark.parametrize(("n_agents", "slot"), [(3, 0.3), (6, 0.05)])
def test_drawn_slots_and_starts_follow_the_joint_law(n_agents: int, slot: float) -> None:
    """200 000 gaps: the counts of (K, M) against P(K = k, M = m) = C(N, m)·(s_{k−1} − s_k)ᵐ·s_k^(N−m), cells with
    an expectation below 20 pooled; the chi-square test does not reject at the 1e-4 level."""
    table = continuous_slotted.SlotTable(slot)
    k, m, _, _ = table.draw(np.random.default_rng(n_agents), (200_000,), n_agents)
    k_max = int(k.max())
    s = np.asarray(theory.single_survival(np.arange(k_max + 1) * slot))
    d = s[:-1] - s[1:]
    ms = np.arange(1, n_agents + 1)
    from scipy.special import comb

    prob = comb(n_agents, ms)[None, :] * d[:, None] ** ms[None, :] * s[1:, None] ** (n_agents - ms)[None, :]
    observed = np.zeros_like(prob)
    np.add.at(observed, (k - 1, m - 1), 1)
    expected = prob.ravel() * k.size
    observed = observed.ravel()
    big = expected >= 20
    tail = s[-1] ** n_agents * k.size  # K > k_max: none drawn, pooled with the small cells
    f_obs = np.append(observed[big], observed[~big].sum())
    f_exp = np.append(expected[big], expected[~big].sum() + tail)
    assert f_exp.sum() == pytest.approx(k.size, rel=1e-12)  # the cells hold every outcome
    test = stats.chisquare(f_obs, f_exp)
    assert test.pvalue > 1e-4, test


def test_slot_bookkeeping_matches_a_loop_in_any_chunking() -> None:
    """process_slots: gap k's piece stays from the gap's end until τ after the first boundary at or after it where
    exactly one agent starts (a plain loop over the gaps), the same in one chunk or in eight (the starts that
    close a chunk's last gap are carried into the next); packets and lost packets count every start of a
    measured gap's closing boundary."""
    rng = np.random.default_rng(3)
    r, m, tau = 3, 400, 0.5
    slots = rng.integers(1, 5, (r, m))
    counts = 1 + rng.binomial(3, 0.25, (r, m))
    counts[:, -40:] = 1  # every piece meets a delivery inside the draws
    piece, quartic = rng.random((r, m)), rng.random((r, m))
    measured = m - 50  # the last 50 gaps only drain
    ends = np.cumsum(tau * slots, axis=1)
    expected = np.zeros(r)
    for c in range(r):
        for k in range(measured):
            j = next(j for j in range(k, m) if counts[c, j] == 1)
            expected[c] += piece[c, k] * (ends[c, j] + tau - ends[c, k]) + quartic[c, k]
    channel = SlottedAlohaChannel
    for bounds in ([0, measured, m], [0, 1, 17, 120, 121, 300, measured, measured + 10, m]):
        state = ct.CopySums(r)
        packets, lost = np.zeros(r), np.zeros(r)
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            counted = continuous_slotted.process_slots(state, slots[:, lo:hi], counts[:, lo:hi], piece[:, lo:hi],
                                                       quartic[:, lo:hi], tau, channel, measured=hi <= measured)
            if counted is not None:
                packets += counted[0]
                lost += counted[1]
        assert not state.waiting.any()
        np.testing.assert_allclose(state.cost, expected, rtol=1e-12)
        np.testing.assert_allclose(state.time, ends[:, measured - 1], rtol=1e-12)
        np.testing.assert_array_equal(packets, counts[:, :measured].sum(axis=1))
        np.testing.assert_array_equal(lost, np.where(counts[:, :measured] >= 2, counts[:, :measured], 0).sum(axis=1))
        np.testing.assert_array_equal(state.previous_count, counts[:, -1])


@pytest.mark.parametrize(("n", "p"), [(1, 0.3), (5, 0.02), (71, 0.01), (71, 0.2), (71, 0.999)])
def test_binomial_by_first_success_is_binomial(n: int, p: float) -> None:
    """400 000 draws against scipy's Binomial(n, p) pmf (chi-square, cells below 20 expected pooled, p-value >
    1e-4); p = 0 and p = 1 give 0 and n exactly; mixed probabilities in one call keep their shape."""
    rng = np.random.default_rng(n)
    x = continuous_slotted.binomial_by_first_success(rng, n, np.full(400_000, p))
    expected = stats.binom(n, p).pmf(np.arange(n + 1)) * x.size
    observed = np.bincount(x, minlength=n + 1)
    big = expected >= 20
    f_obs, f_exp = observed[big], expected[big]
    if not big.all():
        f_obs, f_exp = np.append(f_obs, observed[~big].sum()), np.append(f_exp, expected[~big].sum())
    assert stats.chisquare(f_obs, f_exp * x.size / f_exp.sum()).pvalue > 1e-4
    assert np.all(continuous_slotted.binomial_by_first_success(rng, n, np.zeros(1000)) == 0)
    assert np.all(continuous_slotted.binomial_by_first_success(rng, n, np.ones(1000)) == n)
    mixed = continuous_slotted.binomial_by_first_success(rng, n, np.array([[0.0, 1.0], [1.0, 0.0]]))
    np.testing.assert_array_equal(mixed, [[0, n], [n, 0]])


@pytest.mark.parametrize(("n_agents", "rho"), [(2, 0.05), (3, 1.0), (6, 0.5), (12, 0.2), (72, 0.77)])
def test_slot_answers_match_the_exact_cost(n_agents: int, rho: float) -> None:
    """The simulated cost against the exact slotted-ALOHA cost; load (packets per unit time × τ) and packet loss
    against slotted_aloha_achieved_load and slotted_aloha_packet_loss_prob (binomial and ratio standard errors
    from the packets drawn, inflated ×√3 for the correlation of a slot's packets)."""
    run = continuous_slotted.simulate(ct.ThresholdExit(_delta(rho, n_agents)), n_agents, 1.0, n_copies=256,
                                      rng=np.random.default_rng(1000 + n_agents), target_rel_stderr=0.004)
    exact = float(theory.et_slotted_aloha_cost_exact(rho, n_agents))
    assert run.target_reached
    assert abs(run.normalized_cost - exact) < Z_TOL * run.stderr, (run.normalized_cost, exact, run.stderr)
    packets = run.load * run.sim_time * run.n_copies
    loss = float(theory.slotted_aloha_packet_loss_prob(rho, n_agents))
    assert abs(run.loss_rate - loss) < Z_TOL * math.sqrt(3 * loss * (1 - loss) / packets)
    # the load is the ratio Σ M / Σ K: its relative standard error by the delta method, the spread of
    # M/E[M] − K/E[K] per gap measured on independent draws of the same law
    k, m, _, _ = continuous_slotted.SlotTable(1.0 / _delta(rho, n_agents) ** 2).draw(
        np.random.default_rng(1), (100_000,), n_agents)
    spread = float(np.std(m / m.mean() - k / k.mean()))
    load = float(theory.slotted_aloha_achieved_load(rho, n_agents))
    assert abs(run.load / load - 1) < Z_TOL * spread / math.sqrt(run.gaps * run.n_copies)


@pytest.mark.parametrize(("n_agents", "a"), [(2, 0.3), (6, 0.1), (12, 0.05), (3, 1.5)])
def test_random_sending_slot_by_slot_matches_its_renewal_formula(n_agents: int, a: float) -> None:
    """Poisson requests at rate λ per agent (a = λτ): K is geometric with g = 1 − e^(−Na), M independent of K
    (memoryless) with P(M = 1) = N(1 − e^(−a))e^(−(N−1)a)/g, and the noise unconditioned, so Lemma 2 holds
    exactly: J/(τN(N−1)) = (2 − g)/(2g) + 1 + p/((1 − p)g) with p = 1 − P(M = 1); the load is N(1 − e^(−a)) and
    the packet loss 1 − e^(−(N−1)a). Derived by hand, not by the code under test; within 4.5 standard errors."""
    run = continuous_slotted.simulate(ct.PoissonStarts(a), n_agents, 1.0, n_copies=256,
                                      rng=np.random.default_rng(int(100 * a) + n_agents), target_rel_stderr=0.004)
    g = -math.expm1(-n_agents * a)
    p = 1.0 - n_agents * -math.expm1(-a) * math.exp(-(n_agents - 1) * a) / g
    exact = (2.0 - g) / (2.0 * g) + 1.0 + p / ((1.0 - p) * g)
    assert abs(run.normalized_cost - exact) < Z_TOL * run.stderr, (run.normalized_cost, exact, run.stderr)
    packets = run.load * run.sim_time * run.n_copies
    loss = -math.expm1(-(n_agents - 1) * a)
    assert abs(run.loss_rate - loss) < Z_TOL * math.sqrt(3 * loss * (1 - loss) / packets)
    assert run.load == pytest.approx(n_agents * -math.expm1(-a), rel=Z_TOL * math.sqrt(3 / packets))


def test_evaluate_and_the_command_line_answer_slot_by_slot() -> None:
    """The issue's command: ``time_model`` ``event``, no steps, the exact cost within 3 combined standard errors
    (its own z); ``evaluate`` is reproducible for a seed."""
    from baselines import evaluate as cli_evaluate

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli_evaluate.main(["--policy", "et", "--mac", "slotted_aloha", "--n-agents", "6", "--rho", "0.5",
                                  "--json"]) == 0
    record = json.loads(out.getvalue())
    assert record["time_model"] == "event" and record["steps"] == 0 and record["events"] > 0
    assert record["theory_exact"] == pytest.approx(float(theory.et_slotted_aloha_cost_exact(0.5, 6)), rel=1e-12)
    assert abs(record["z_theory_exact"]) < 3.0
    assert record["discretization_error"] == pytest.approx(ct.TABLE_RTOL * record["normalized_cost"], rel=1e-9)

    config = ConsensusConfig(n_agents=3, mac="slotted_aloha", tau=1.0, dt=0.25)
    policy = EventTriggered(_delta(0.4, 3))
    first, again = (evaluate(policy, config, n_copies=64, seed=7, target_rel_stderr=0.02) for _ in range(2))
    other = evaluate(policy, config, n_copies=64, seed=8, target_rel_stderr=0.02)
    assert first.time_model == "event" and first.estimator == "event"
    assert first.normalized_cost == again.normalized_cost and first.stderr == again.stderr
    assert first.load == again.load and first.loss_rate == again.loss_rate
    assert other.normalized_cost != first.normalized_cost
    assert first.collision_rate == first.loss_rate > 0


def test_which_slotted_rules_are_simulated_slot_by_slot() -> None:
    """ET and random sending themselves on the complete graph; a rule that never sends, a subclass that declares
    nothing, ET with carrier sense, a general graph or mixing < 1 are extrapolated; the slot event form is the
    slotted channel's own."""
    from cnet_env.policies import EventTriggeredCarrierSense

    config = ConsensusConfig(n_agents=4, mac="slotted_aloha", tau=0.04, dt=0.01)
    assert continuous_mode(EventTriggered(1.0), config) == "event"
    assert continuous_mode(RandomTrigger(2.0), config) == "event"
    assert continuous_mode(RandomTrigger(0.0), config) == "extrapolated"  # never sends: no gap law
    result = evaluate(RandomTrigger(2.0), config, n_copies=16, seed=0, target_rel_stderr=0.05)
    assert result.time_model == "event" and result.steps == 0
    assert continuous_mode(EventTriggeredCarrierSense(1.0, backoff=0.04), config) == "extrapolated"

    class Subclass(EventTriggered):
        pass

    assert continuous_mode(Subclass(1.0), config) == "extrapolated"
    for other in ({"graph": "ring"}, {"mixing": 0.5}):
        assert continuous_mode(EventTriggered(1.0), dataclasses.replace(config, **other)) == "extrapolated"
    assert continuous_slotted.slot_channels() == ("slotted_aloha",)
    assert [name for name, cls in CHANNELS.items() if cls.has_event_form()] == list(ct.EVENT_CHANNELS)

    class Derived(SlottedAlohaChannel):  # changes admission or losses: must declare the form again
        pass

    assert SlottedAlohaChannel.has_slot_event_form() and not Derived.has_slot_event_form()
    np.testing.assert_array_equal(SlottedAlohaChannel.event_slot_delivered(np.array([1, 2, 3, 1])),
                                  [True, False, False, True])
    with pytest.raises(NotImplementedError, match="slot event form"):
        CHANNELS["aloha"].event_slot_delivered(np.array([1]))


def test_simulate_checks_its_arguments() -> None:
    law = ct.ThresholdExit(1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="mac must be one of"):
        continuous_slotted.simulate(law, 3, 1.0, "aloha", rng=rng)
    with pytest.raises(ValueError, match="mac must be one of"):
        continuous_slotted.simulate(law, 3, 1.0, "no_such_mac", rng=rng)
    with pytest.raises(ValueError, match="law must be one of"):
        continuous_slotted.simulate(object(), 3, 1.0, rng=rng)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_copies must be an integer >= 2"):
        continuous_slotted.simulate(law, 3, 1.0, n_copies=1, rng=rng)
    with pytest.raises(ValueError, match="n_agents must be an integer >= 2"):
        continuous_slotted.simulate(law, 1, 1.0, rng=rng)
    with pytest.raises(ValueError, match=r"tau must be in \[1e-30, 1e\+30\], got 0.0"):
        continuous_slotted.simulate(law, 3, 0.0, rng=rng)
    with pytest.raises(ValueError, match="max_time must be > 0"):
        continuous_slotted.simulate(law, 3, 1.0, rng=rng, max_time=0.0)
    with pytest.raises(ValueError, match="drain_seconds must be >= 0, got -1.0"):
        continuous_slotted.simulate(law, 3, 1.0, rng=rng, drain_seconds=-1.0)
    for bad in (0.0, -1.0, math.inf, math.nan, 1):
        with pytest.raises(ValueError, match="slot must be a float in"):
            continuous_slotted.SlotTable(bad)  # type: ignore[arg-type]


def test_a_load_that_never_delivers_is_one_error_line(capsys: pytest.CaptureFixture[str]) -> None:
    """N = 12, ρ = 20: no slot is ever delivered (p_SA = 1 to double precision), so the pieces cannot be followed
    to a delivery: the drain's bound stops the run during the measured gaps, and the command line prints one
    error line naming the flags and the exact cost (infinite), status 2, no traceback."""
    from baselines import evaluate as cli_evaluate

    with pytest.raises(ct.DrainBudgetError, match=r"slotted_aloha at load 20 \(N=12\)"):
        continuous_slotted.simulate(ct.ThresholdExit(_delta(20.0, 12)), 12, 1.0, n_copies=64,
                                    rng=np.random.default_rng(0), drain_seconds=1.0)
    with pytest.raises(SystemExit) as caught:
        cli_evaluate.main(["--policy", "et", "--mac", "slotted_aloha", "--n-agents", "12", "--rho", "20", "--json",
                           "--no-progress"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "--rho" in err and "infinite" in err


def test_max_time_caps_the_run_and_keeps_it_unbiased() -> None:
    """A time cap: every copy stops with the gap in progress at max_time (whole gaps), the target is reported
    missed, and the short runs' pooled answer still agrees with the exact cost."""
    rho, n = 0.6, 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run = continuous_slotted.simulate(ct.ThresholdExit(_delta(rho, n)), n, 1.0, n_copies=4096,
                                          rng=np.random.default_rng(3), target_rel_stderr=1e-4, max_time=20.0)
    assert not run.target_reached
    assert 20.0 <= run.sim_time < 20.0 + 10.0
    exact = float(theory.et_slotted_aloha_cost_exact(rho, n))
    assert abs(run.normalized_cost - exact) < Z_TOL * run.stderr


# --------------------------------------------------------------------------- against the grids (slow)
class _OnTheGrids(EventTriggered):
    """The same trigger, answered by the extrapolation over three grids with the same estimators (the answer
    before issue 30)."""

    time_model = "extrapolate"
    estimator_contract = EventTriggered.estimator_contract


class _RandomOnTheGrids(RandomTrigger):
    """Random sending, likewise (its grid draws a Bernoulli request per step: O(dt) from the Poisson limit)."""

    time_model = "extrapolate"
    estimator_contract = RandomTrigger.estimator_contract


def _rules(rule: str, n_agents: int, rho: float) -> tuple[object, object, float]:
    """``(default policy, the same rule on the grids, exact cost)`` at nominal load ρ: the threshold trigger (Δ for
    τ/E[T_ET] = ρ, the package's grid trigger without the same-step tie-break) or random sending at N·λ·τ = ρ."""
    if rule == "et":
        delta = _delta(rho, n_agents)
        return (EventTriggered(delta), _OnTheGrids(delta, one_sender_per_step=False),
                float(theory.et_slotted_aloha_cost_exact(rho, n_agents)))
    rate = rho / n_agents
    g = -math.expm1(-rho)
    p = 1.0 - n_agents * -math.expm1(-rate) * math.exp(-(n_agents - 1) * rate) / g
    return RandomTrigger(rate), _RandomOnTheGrids(rate), (2.0 - g) / (2.0 * g) + 1.0 + p / ((1.0 - p) * g)


@pytest.mark.slow  # about a CPU-minute in all: `pytest -m "not slow"` leaves it out
@pytest.mark.parametrize("rule", ["et", "random"])
@pytest.mark.parametrize(("n_agents", "rho"), [(2, 0.1), (2, 0.9), (3, 0.5), (6, 0.25), (12, 0.7), (72, 0.3)])
def test_slot_answer_agrees_with_richardson_and_a_grid_eight_times_finer(rule: str, n_agents: int,
                                                                         rho: float) -> None:
    """The default answer (slot by slot) against (a) the Richardson extrapolation over dt, 2dt, 4dt and (b) an
    independent grid answer at dt/8 whose error includes its own first-order discretisation error (the distance
    to an independent grid answer at dt/4), within 3 combined standard errors; dt carries 4 steps per τ. The
    grid trigger is the package's for this channel (``build_point``: no same-step tie-break, which would drop
    real collisions here, docs/theory-notes.md), with the same estimators and the warm-up of a point with this
    mean gap, τ/ρ (grid_checks.grid_answers). Power: the Richardson answer's target of 1.2 % and the grids' of
    0.8 % let a bias of about 4–5 % of the cost fail."""
    dt = 0.25
    config = ConsensusConfig(n_agents=n_agents, mac="slotted_aloha", tau=1.0, dt=dt)
    policy, grid_policy, exact = _rules(rule, n_agents, rho)
    default = evaluate(policy, config, n_copies=256, seed=1, target_rel_stderr=0.003)
    assert default.time_model == "event"
    richardson, fine, finer = grid_answers(grid_policy, config, ScheduleHint(mean_gap=config.tau / rho),
                                           richardson_target=0.012, grid_target=0.008, grid_copies=128)
    value, error = default.normalized_cost, default.stderr
    z_richardson, z_finer, finer_error = against_grids(default, richardson, fine, finer)
    print(f"{rule} N={n_agents} rho={rho}: slot by slot {value:.4f}±{error:.4f} (exact {exact:.4f}), Richardson "
          f"{richardson.normalized_cost:.4f}±{richardson.stderr:.4f} (z={z_richardson:+.2f}), dt/8 "
          f"{finer.normalized_cost:.4f}±{finer_error:.4f} (z={z_finer:+.2f})")
    assert abs(z_richardson) < 3.0, (richardson.normalized_cost, richardson.stderr, value, error)
    assert abs(z_finer) < 3.0, (finer.normalized_cost, finer_error, value, error)
