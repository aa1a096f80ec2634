"""Tests of the baseline policies (:mod:`cnet_env.policies`), the sweep helpers (:mod:`cnet_env.experiments.sweeps`) and
``python -m baselines.evaluate``.

Statistical gates. Every Monte Carlo comparison uses a fixed seed and gates on |z| < 4.5, z = (estimate −
reference) / (Monte Carlo standard error between independent copies). For a correct implementation a false
alarm has probability < 1e-5 per gate; the sample sizes are chosen so that the standard error is 0.3–1 % of the
value, so a wrong formula or a broken simulator (errors of a few %) fails. Two kinds of reference are used:

* the paper's continuous-time formulas (``theory``), checked where the simulated step is fine enough that the
  exactly known discretisation error is below about one standard error;
* the exact prediction for the simulated step (``theory_discrete``, :mod:`cnet_env.experiments.sweeps`), which has no
  discretisation error at all, so a failure there is a real disagreement.

Where the paper's formula is expected to fail (ET on pure ALOHA at high load, where losses are not independent
of the inter-event times as Lemma 2 assumes), the test asserts the failure instead of loosening a gate.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import per_copy_counts

from cnet_env import theory
from cnet_env.experiments import sweeps
from cnet_env.experiments.sweeps import (
    default_steps_per_event,
    et_discrete_aloha_loss_prob,
    et_discrete_cost_normalized,
    et_discrete_moments,
    run_point,
)
from cnet_env.policies import (
    EventTriggered,
    EventTriggeredCarrierSense,
    RandomTrigger,
    TimeTriggered,
    bridge_exit_prob_small_step,
    et_delta_for_load,
    random_rate_for_load,
    tdma_slot_for_load,
    tt_period_for_load,
)
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_BUSY, OBS_DIM, ConsensusCore

REPO = Path(__file__).resolve().parents[2]
Z_GATE = 4.5


def build_point(*args, **kwargs):
    """The grid system's points: these tests compare the simulation with the exact formulas *on its step grid*
    (the continuous-time answers are tested in test_continuous.py)."""
    return sweeps.build_point(*args, grid=True, **kwargs)


def z_of(record: dict, key: str = "theory") -> float:
    return (record["normalized_cost"] - record[key]) / record["stderr"]


# ------------------------------------------------------------------------------------------------------------
# helpers that step the one simulator and keep per-copy counts (evaluate() only reports pooled rates)
# ------------------------------------------------------------------------------------------------------------
def ratio_and_stderr(num: np.ndarray, den: np.ndarray) -> tuple[float, float]:
    """Σnum/Σden over copies and its delta-method standard error (copies are independent)."""
    ratio = num.sum() / den.sum()
    resid = num - ratio * den
    return float(ratio), float(resid.std(ddof=1) * math.sqrt(len(num)) / den.sum())


def interevent_gaps(policy, config: ConsensusConfig, n_copies: int, n_gaps: int, seed: int) -> np.ndarray:
    """The first ``n_gaps`` gaps between steps with a start, per copy (i.i.d. samples of T: e restarts at every
    start), as an ``(n_copies, n_gaps)`` array of times."""
    core = ConsensusCore(config, n_copies)
    obs = core.reset(seed=seed)
    policy.reset(config, n_copies, seed + 1)
    gaps = np.zeros((n_copies, n_gaps))
    count = np.zeros(n_copies, dtype=int)
    last = np.full(n_copies, -1)
    k = 0
    while count.min() < n_gaps:
        result = core.step(policy.act(obs))
        obs = core.observe()
        started = np.flatnonzero(result.starts > 0)
        record = started[(last[started] >= 0) & (count[started] < n_gaps)]
        gaps[record, count[record]] = (k - last[record]) * config.dt
        count[record] += 1
        last[started] = k
        k += 1
    return gaps


# ------------------------------------------------------------------------------------------------------------
# parameters from a load
# ------------------------------------------------------------------------------------------------------------
def test_et_delta_for_load_inverts_the_mean_interevent_time():
    """Δ from ρ gives τ/E[T] = ρ: continuous (E[T] = Δ²E[T|Δ=1]) and on the step grid (E[T_d] = E[T] + dt/2,
    checked against the directly summed series of et_discrete_moments, an independent route)."""
    tau, rho, n = 1.0, 0.3, 6
    delta = et_delta_for_load(rho, n, tau)
    assert tau / theory.et_interevent_mean(n, delta) == pytest.approx(rho, rel=1e-12)
    dt = 0.02
    delta_d = et_delta_for_load(rho, n, tau, dt)
    mean_d, _ = et_discrete_moments(n, delta_d, dt)
    assert tau / mean_d == pytest.approx(rho, rel=1e-9)
    assert delta_d < delta


def test_load_helpers_validate_and_round():
    assert tdma_slot_for_load(0.25, 1.0, 0.5) == pytest.approx(4.0)
    assert tdma_slot_for_load(0.3, 1.0, 1.0) == pytest.approx(3.0)  # rounded to whole steps
    assert tt_period_for_load(0.2, 1.0) == pytest.approx(5.0)
    assert random_rate_for_load(0.3, 3, 1.0) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="rho"):
        tdma_slot_for_load(1.5, 1.0, 0.5)
    with pytest.raises(ValueError, match="rho"):
        et_delta_for_load(0.0, 3, 1.0)
    with pytest.raises(ValueError, match="n_agents"):
        et_delta_for_load(0.2, 1, 1.0)
    with pytest.raises(ValueError, match="dt"):
        et_delta_for_load(0.5, 3, 1.0, dt=3.0)  # asks for fewer than one step per event
    with pytest.raises(TypeError, match="rho"):
        et_delta_for_load("0.2", 3, 1.0)


def test_discrete_theory_converges_to_the_paper_as_dt_shrinks():
    """The exact step-grid predictions approach the continuous formulas with an error that shrinks like dt."""
    n, rho, tau = 3, 0.4, 1.0
    errors_cost, errors_p = [], []
    for q in (10, 40, 160):
        dt = tau / q
        delta = et_delta_for_load(rho, n, tau, dt)
        p_d = et_discrete_aloha_loss_prob(n, delta, dt, q)
        errors_p.append(abs(p_d - theory.aloha_loss_prob(rho, n)))
        errors_cost.append(abs(et_discrete_cost_normalized(n, delta, dt, tau, p_d) - theory.et_aloha_cost(rho, n)))
    for errors in (errors_cost, errors_p):
        assert errors[0] > errors[1] > errors[2]
        assert errors[1] / errors[2] == pytest.approx(4.0, rel=0.15)  # O(dt): 4× finer, 4× smaller


# ------------------------------------------------------------------------------------------------------------
# policy mechanics
# ------------------------------------------------------------------------------------------------------------
def test_policies_validate_input():
    with pytest.raises(ValueError, match="delta"):
        EventTriggered(0.0)
    with pytest.raises(TypeError, match="delta"):
        EventTriggered("1")
    with pytest.raises(ValueError, match="rate"):
        RandomTrigger(-1.0)
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    policy = EventTriggered(1.0)
    with pytest.raises(RuntimeError, match="reset"):
        policy.act(np.zeros((2, 3, OBS_DIM), np.float32))
    policy.reset(config, 2, seed=0)
    with pytest.raises(ValueError, match="shape"):
        policy.act(np.zeros((3, 3, OBS_DIM), np.float32))
    with pytest.raises(ValueError, match="rate"):
        RandomTrigger(200.0).reset(config, 2, seed=0)  # rate·dt = 2 > 1
    with pytest.raises(ValueError, match="period"):
        TimeTriggered(period=0.015).reset(config, 2, seed=0)  # not a whole number of steps
    with pytest.raises(ValueError, match="backoff"):
        EventTriggeredCarrierSense(1.0, backoff=0.005).reset(config, 2, seed=0)


def test_time_triggered_round_robin_off_tdma():
    """Off TDMA, TT sends one agent every period, rotating 0, 1, 2, …; on TDMA it follows the slots exactly."""
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.02, dt=0.01)
    policy = TimeTriggered(period=0.04)
    core = ConsensusCore(config, 2)
    obs = core.reset(seed=0)
    policy.reset(config, 2, seed=0)
    senders = []
    for _ in range(24):
        actions = policy.act(obs)
        senders.append([np.flatnonzero(a).tolist() for a in actions])
        core.step(actions)
        obs = core.observe()
    expected = [[[(k // 4) % 3]] * 2 if k % 4 == 0 else [[]] * 2 for k in range(24)]
    assert senders == expected

    tdma = ConsensusConfig(n_agents=3, mac="tdma", tau=0.02, dt=0.01, slot=0.04)
    core = ConsensusCore(tdma, 4)
    obs = core.reset(seed=1)
    policy = TimeTriggered()
    policy.reset(tdma, 4, seed=0)
    for _ in range(50):
        result = core.step(policy.act(obs))
        obs = core.observe()
        assert result.refusals.sum() == 0  # never asks outside its slot start
    # one start per slot of 4 steps in every copy: 13 slot starts in steps 0..49
    assert core.last_start_step.tolist() == [48] * 4


def test_one_sender_per_step_and_its_absence():
    """With the tie-break at most one agent of a copy starts per step; without it, coarse steps give ties."""
    config = ConsensusConfig(n_agents=12, mac="ideal", tau=0.05, dt=0.05)
    for flag, expect_ties in ((True, False), (False, True)):
        policy = EventTriggered(0.5, one_sender_per_step=flag)
        core = ConsensusCore(config, 256)
        obs = core.reset(seed=3)
        policy.reset(config, 256, seed=4)
        most = 0
        for _ in range(200):
            result = core.step(policy.act(obs))
            obs = core.observe()
            most = max(most, int(result.starts.max()))
        assert (most > 1) == expect_ties


def test_bridge_skip_threshold_is_negligible():
    """The policy evaluates the bridge series only where (Δ−|a|)(Δ−|b|) < 18·dt; elsewhere the exit
    probability is below 1e-15 (checked with theory.bridge_exit_prob on a grid of end points)."""
    delta, h = 1.0, 0.01
    a = np.linspace(-0.999, 0.999, 801)
    aa, bb = np.meshgrid(a, a)
    skip = (delta - np.abs(aa)) * (delta - np.abs(bb)) >= 18.0 * h
    prob = np.asarray(theory.bridge_exit_prob(aa[skip], bb[skip], delta, h))
    assert skip.sum() > 1000 and prob.max() < 1e-15


@pytest.mark.parametrize("h", [1e-4, 0.01, 0.2, 0.3])
def test_fast_bridge_formula_equals_theory(h):
    """The policy's four-term bridge formula (and its fallback for long steps) equals
    theory.bridge_exit_prob to rounding, near the barriers and in the bulk."""
    rng = np.random.default_rng(1)
    a = np.concatenate([rng.uniform(-0.999, 0.999, 5000), rng.uniform(0.95, 0.9999, 5000)])
    b = np.clip(a + math.sqrt(h) * rng.standard_normal(a.size), -0.99999, 0.99999)
    a[:3], b[3:6], a[6:9], b[6:9] = 1.2, -1.1, -5.0, 5.0  # outside: probability 1
    fast = bridge_exit_prob_small_step(a, b, 1.0, h)
    assert np.abs(fast - np.asarray(theory.bridge_exit_prob(a, b, 1.0, h))).max() < 1e-14
    assert fast.max() > 0.5  # the near-barrier half really exercises the formula


# ------------------------------------------------------------------------------------------------------------
# Theorem 3: TT on TDMA
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n_agents", "rho"), [(2, 0.1), (3, 0.25), (6, 1.0)])
def test_tt_tdma_matches_theorem_3(n_agents, rho):
    """Theorem 3 is exact for TT on TDMA (deterministic inter-event times, no loss, delay τ), at any dt (the
    step cost is an exact expectation), so the simulated cost must agree within the Monte Carlo error."""
    record = run_point(build_point("tt", "tdma", n_agents, rho), seed=11, target_rel_stderr=0.003)
    assert record["theory"] == pytest.approx(1 / (2 * rho) + 1)
    assert record["load"] == pytest.approx(rho, rel=1e-9)
    assert record["loss_rate"] == 0.0
    assert abs(z_of(record)) < Z_GATE, record


# ------------------------------------------------------------------------------------------------------------
# the ET trigger's inter-event time
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow  # statistical: 22k gaps at two dt; the bridge's exit probability is checked exactly by
# test_fast_bridge_formula_equals_theory, the corrected trigger's mean through the discrete predictions of the
# Theorem 4 tests
def test_et_interevent_mean_bridge_vs_plain():
    """Mean inter-event time of the ET trigger (ideal channel, N = 3, Δ = 1), from 16 i.i.d. gaps per copy:

    * bridge-corrected: exactly E[T_d] = E[T_ET] + dt/2 (z-gate, at a coarse dt where dt/2 is about 5
      standard errors), and within the Monte Carlo error of theory.et_interevent_mean at a fine dt;
    * plain step-end check: biased by O(√dt) (the path's excursions inside a step are missed), the bias is
      many times the bridge-corrected one and shrinks as dt does."""
    n, delta = 3, 1.0
    mean_c = theory.et_interevent_mean(n, delta)
    results = {}
    for dt in (0.01, 0.004):
        config = ConsensusConfig(n_agents=n, mac="ideal", tau=dt, dt=dt)
        for bridge in (True, False):
            copies = 4096 if dt == 0.01 and bridge else (1024 if dt == 0.01 else 512)
            gaps = interevent_gaps(EventTriggered(delta, bridge_correction=bridge), config, copies, 16, seed=5)
            results[dt, bridge] = (gaps.mean(), gaps.std(ddof=1) / math.sqrt(gaps.size))
    coarse, se = results[0.01, True]
    assert abs(coarse - (mean_c + 0.005)) / se < Z_GATE
    assert (coarse - mean_c) / se > 3.0  # the +dt/2 is resolved, so the gate above is not vacuous
    fine, se_fine = results[0.004, True]
    assert abs(fine - mean_c) / se_fine < Z_GATE  # dt/2 is 0.8 standard errors here
    plain_coarse = results[0.01, False][0] - mean_c
    plain_fine = results[0.004, False][0] - mean_c
    assert plain_coarse > plain_fine > 5 * results[0.004, False][1]
    assert plain_coarse > 5 * abs(coarse - mean_c)


# ------------------------------------------------------------------------------------------------------------
# Theorem 4 structure on the Bernoulli channel
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n_agents", "rho", "loss_prob", "steps_per_event"),
    [(3, 0.1, None, 100), (6, 0.05, 0.3, 60)],
)
def test_et_bernoulli_matches_theorem_4_at_low_load(n_agents, rho, loss_prob, steps_per_event):
    """At low load packets practically never overlap, and Lemma 2's independent loss is the channel's, so
    Theorem 4's structure holds: with p = p_PA(ρ) (N = 3, ρ = 0.1) and with a large p = 0.3 at ρ = 0.05
    (N = 6), where the loss term p/((1−p)ρ) is 8.6 of the 13.4 total. Gated against the exact step-grid value
    and against the continuous formula (the discretisation error here is < 0.5 %, about one standard error)."""
    point = build_point("et", "bernoulli", n_agents, rho, loss_prob=loss_prob, steps_per_event=steps_per_event)
    assert abs(point.theory_discrete / point.theory - 1) < 0.005
    record = run_point(point, seed=21, target_rel_stderr=0.005)
    assert abs(z_of(record, "theory_discrete")) < Z_GATE, record
    assert abs(z_of(record)) < Z_GATE, record


def test_et_bernoulli_matches_theorem_4_at_high_load():
    """At ρ = 0.5 (N = 2, p_PA = 0.43) packets often overlap on the Bernoulli channel (P(T_ET < τ) = 0.24) and
    both arrive. Lemma 1's proof needs every arrival to leave the group in consensus up to the noise since its
    send time; the core's arrival rule guarantees that also under overlap (see
    test_overlapping_arrivals_reset_to_stale_consensus), so Theorem 4's structure with the channel's p must
    still hold. (With a literal superposition of eq. (3)'s jumps, the core's rule before commit 73391aa, the
    later packet re-applied a correction the earlier one had made and the cost came out 22 % higher here: a
    standard error of 1 % catches that.)"""
    point = build_point("et", "bernoulli", 2, 0.5, steps_per_event=50)
    record = run_point(point, seed=23, target_rel_stderr=0.01)
    assert record["stderr"] < 0.011 * record["normalized_cost"]
    assert abs(z_of(record, "theory_discrete")) < Z_GATE, record
    assert abs(z_of(record)) < Z_GATE, record


def test_overlapping_arrivals_reset_to_stale_consensus():
    """The property Lemma 1 needs, exactly, on the ideal channel (N = 3, τ = 3 steps): right after a packet sent
    at s arrives, every difference x_i − x_k is the noise i and k collected since s, for a lone packet and for
    a packet sent while an earlier one was still in flight (e restarts at every start, so after the last start
    it is the noise since that start)."""
    config = ConsensusConfig(n_agents=3, mac="ideal", tau=0.03, dt=0.01)
    core = ConsensusCore(config, 1)
    core.reset(seed=9)
    silent = np.zeros((1, 3), bool)
    for _ in range(5):
        core.step(silent)
    send0 = np.array([[True, False, False]])
    core.step(send0)  # lone packet of agent 0 at step 5, arrives at 8
    for _ in range(4):
        core.step(silent)
    assert np.allclose(core.x[0] - core.x[0, 0], core.e[0] - core.e[0, 0], atol=1e-12)

    for _ in range(3):
        core.step(silent)
    disagreement_first = core.x[0] - core.x[0, 0]
    core.step(send0)  # agent 0 at step 13 (arrives at 16)
    core.step(np.array([[False, True, False]]))  # agent 1 at step 14, before agent 0's packet arrived
    for _ in range(3):
        core.step(silent)  # both have arrived (at 16 and 17)
    diff = core.x[0] - core.x[0, 0]
    assert np.allclose(diff, core.e[0] - core.e[0, 0], atol=1e-12)
    # a literal superposition of eq. (3)'s jumps would have left the first send's disagreement in, negated
    assert not np.allclose(diff, core.e[0] - core.e[0, 0] - disagreement_first, atol=1e-3)


# ------------------------------------------------------------------------------------------------------------
# Theorem 4 and Lemma 3 on pure ALOHA
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n_agents", "rho", "steps_per_event"), [(3, 0.1, 100), (6, 0.2, 100)])
def test_et_aloha_matches_theorem_4_at_low_load(n_agents, rho, steps_per_event):
    """ET on pure ALOHA with real collisions agrees with Theorem 4 at low load (p_PA = 3e-5 and 3.7e-3)."""
    point = build_point("et", "aloha", n_agents, rho, steps_per_event=steps_per_event)
    assert abs(point.theory_discrete / point.theory - 1) < 0.005
    record = run_point(point, seed=31, target_rel_stderr=0.005)
    assert abs(z_of(record, "theory_discrete")) < Z_GATE, record
    assert abs(z_of(record)) < Z_GATE, record


def test_et_aloha_exceeds_theorem_4_at_high_load():
    """Theorem 4 takes Lemma 2's loss model, losses independent of the inter-event times; on a real collision
    channel a packet is lost exactly when a neighbouring gap is short, and runs of short gaps make runs of losses
    longer than geometric. At ρ = 0.77 (N = 12, p = 0.51) the simulated cost is about 9 % above even the exact
    step-grid value of Theorem 4's formula (z ≈ 8 at a 1 % standard error), while the loss fraction itself is
    Lemma 3's (test_et_aloha_loss_rate_is_lemma_3_at_any_load). This is docs/theory-notes.md, "Where the formulas
    meet a faithful channel"; the test pins it so that a change of the collision model shows up."""
    point = build_point("et", "aloha", 12, 0.77, steps_per_event=40)
    record = run_point(point, seed=33, target_rel_stderr=0.01)
    assert z_of(record, "theory_discrete") > 5.0, record
    assert z_of(record) > 2.0, record
    assert abs(record["loss_rate"] - point.p_discrete) < 0.03


@pytest.mark.parametrize(
    ("n_agents", "rho", "q", "n_copies", "events"),
    # the two N = 3 cases, the longest, are slow: N = 6 and 12 check the same formula fast
    [pytest.param(3, 0.3, 30, 512, 100, marks=pytest.mark.slow), (6, 0.5, 50, 256, 60), (12, 2.0, 50, 256, 100),
     pytest.param(3, 1.0, 200, 512, 40, marks=pytest.mark.slow)],
)
def test_et_aloha_loss_rate_is_lemma_3_at_any_load(n_agents, rho, q, n_copies, events):
    """The collision process of ET on pure ALOHA is exactly Lemma 3's (a packet is lost iff the previous or the
    next start is less than τ away; gaps i.i.d.), so the measured loss fraction matches it at every load, from
    p = 0.07 to p = 0.9994. On the step grid the collision window is q−1 steps, so the exact value is
    p_d = 1 − S((q−1)dt)^{2N}; the continuous p_PA differs from it by O(1/q). Where that difference is below
    half a standard error (q = 200) the continuous p_PA is gated too; where it is several standard errors the
    simulation must be closer to p_d than to p_PA (the window effect is resolved, not hidden)."""
    tau = 1.0
    dt = tau / q
    delta = et_delta_for_load(rho, n_agents, tau, dt)
    config = ConsensusConfig(n_agents=n_agents, mac="aloha", tau=tau, dt=dt)
    p_d = et_discrete_aloha_loss_prob(n_agents, delta, dt, q)
    p_c = theory.aloha_loss_prob(rho, n_agents)
    mean_steps = int(tau / rho / dt)
    _, delivered, lost = per_copy_counts(EventTriggered(delta), config, n_copies, 2 * mean_steps + 2 * q,
                                         events * mean_steps, seed=41)
    rate, se = ratio_and_stderr(lost, lost + delivered)
    assert abs(rate - p_d) / se < Z_GATE, (rate, se, p_d)
    if abs(p_d - p_c) < 0.5 * se:
        assert abs(rate - p_c) / se < Z_GATE, (rate, se, p_c)
    elif abs(p_d - p_c) > 4 * se:
        assert abs(rate - p_d) < abs(rate - p_c)


# ------------------------------------------------------------------------------------------------------------
# carrier sense (beyond the paper)
# ------------------------------------------------------------------------------------------------------------
def test_carrier_sense_claims_no_grid_gap_law():
    """ET's exact law of the steps between starts (``gap_survival``, used by the renewal control variates) is not
    carrier sense's, whose deferrals and backoffs lengthen the gaps: ET-CS, a subclass, must not inherit it."""
    config = ConsensusConfig(n_agents=4, mac="aloha", tau=0.04, dt=0.01)
    assert EventTriggered(1.0).gap_survival(config) is not None
    assert EventTriggeredCarrierSense(1.0).gap_survival(config) is None
    assert EventTriggeredCarrierSense(1.0, backoff=0.0).gap_survival(config) is None


def test_carrier_sense_never_starts_on_a_busy_channel():
    """ET-CS never asks to send while the channel is busy, so on ALOHA every lost packet started in a step with
    two or more starts (exact count), and a longer backoff window makes such same-step starts rarer."""
    n, rho, tau, dt = 6, 0.8, 1.0, 0.05
    delta = et_delta_for_load(rho, n, tau, dt)
    config = ConsensusConfig(n_agents=n, mac="aloha", tau=tau, dt=dt)
    loss_fraction = {}
    for window in (0.0, 2.0):
        policy = EventTriggeredCarrierSense(delta, backoff=window)
        core = ConsensusCore(config, 256)
        obs = core.reset(seed=51)
        policy.reset(config, 256, seed=52)
        lost = due = same_step = 0
        for _ in range(2000):
            actions = policy.act(obs)
            assert not (actions & (obs[:, :, OBS_BUSY] > 0.5)).any()
            result = core.step(actions)
            obs = core.observe()
            same_step += int(result.starts[result.starts >= 2].sum())
            lost += int(result.losses.sum())
            due += int(result.losses.sum() + result.deliveries.sum())
        in_flight = int(core.in_flight.sum())  # packets of the last τ, not yet due
        assert lost <= same_step <= lost + in_flight
        loss_fraction[window] = (lost / due, due)
    (p0, n0), (p2, n2) = loss_fraction[0.0], loss_fraction[2.0]
    se = math.sqrt(p0 * (1 - p0) / n0 + p2 * (1 - p2) / n2)  # binomial; collisions pair packets: x√2 margin
    assert (p0 - p2) / se > 5 * math.sqrt(2), (p0, p2, se)
    # and far fewer losses than plain ET on the same channel at the same Δ (Lemma 3 on the grid)
    assert p2 < 0.5 * et_discrete_aloha_loss_prob(n, delta, dt, config.tau_steps)


# ------------------------------------------------------------------------------------------------------------
# Stable-Baselines3 face
# ------------------------------------------------------------------------------------------------------------
def test_predict_matches_act_and_handles_episode_start():
    """predict() on (R·N, 9) rows in copy·N + agent order gives act()'s decisions; episode_start clears the
    memory of the copies concerned; a single row works for memoryless rules and is refused for stateful ones."""
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    core = ConsensusCore(config, 4)
    obs = core.reset(seed=61)
    batched, rows = EventTriggeredCarrierSense(0.3), EventTriggeredCarrierSense(0.3)
    batched.reset(config, 4, seed=62)
    rows.reset(config, 4, seed=62)
    for _ in range(300):
        expected = batched.act(obs)
        actions, state = rows.predict(obs.reshape(12, OBS_DIM))
        assert state is None and actions.dtype == np.int64
        assert np.array_equal(actions.reshape(4, 3), expected)
        core.step(expected)
        obs = core.observe()
    assert rows.pending.any()  # the comparison above exercised the memory

    # episode_start restarts the memory of the copies concerned only: TT's step counter off TDMA
    tt = TimeTriggered(period=0.03)
    tt.reset(config, 4, seed=0)
    for _ in range(4):
        tt.predict(obs.reshape(12, OBS_DIM))
    starts = np.zeros(12, bool)
    starts[3:6] = True  # copy 1 starts a new episode: step 0 again, agent 0 sends
    actions, _ = tt.predict(obs.reshape(12, OBS_DIM), episode_start=starts)
    assert actions.reshape(4, 3).tolist() == [[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]]

    single = EventTriggered(0.3)
    single.reset(config, 4, seed=0)
    row = np.zeros(OBS_DIM, np.float32)
    row[0] = 0.5
    action, _ = single.predict(row)
    assert action.shape == () and int(action) == 1
    with pytest.raises(ValueError, match="memory"):
        rows.predict(row)
    with pytest.raises(ValueError, match="shape"):
        single.predict(np.zeros((5, OBS_DIM), np.float32))


def test_sb3_evaluate_policy_runs_baselines_on_the_vec_env():
    """SB3's evaluate_policy drives the baselines' predict on ConsensusVecEnv (skipped if either is missing);
    TT on TDMA gives the same mean episode return as a manual rollout with act() on an identical VecEnv."""
    pytest.importorskip("stable_baselines3")
    vec_env_module = pytest.importorskip("cnet_env.envs.vec_env")
    from stable_baselines3.common.evaluation import evaluate_policy

    kwargs = dict(n_agents=3, mac="tdma", tau=0.02, dt=0.01, slot=0.04, max_cycles=60)
    env = vec_env_module.ConsensusVecEnv(4, **kwargs)
    policy = TimeTriggered()
    policy.reset(env.config, env.n_copies, seed=0)
    env.seed(71)
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=env.num_envs, warn=False)

    manual = vec_env_module.ConsensusVecEnv(4, **kwargs)
    manual.seed(71)
    obs = manual.reset()
    total = np.zeros(manual.num_envs)
    for _ in range(60):
        actions = policy.act(obs.reshape(4, 3, OBS_DIM)).reshape(-1).astype(np.int64)
        obs, rewards, _, _ = manual.step(actions)
        total += rewards
    assert mean == pytest.approx(total.mean(), rel=1e-6)

    for stateful in (EventTriggeredCarrierSense(0.2), TimeTriggered(period=0.05), RandomTrigger(5.0)):
        aloha = vec_env_module.ConsensusVecEnv(2, n_agents=3, mac="aloha", tau=0.02, dt=0.01, max_cycles=30)
        stateful.reset(aloha.config, aloha.n_copies, seed=1)
        aloha.seed(2)
        mean, _ = evaluate_policy(stateful, aloha, n_eval_episodes=2 * aloha.num_envs, warn=False)
        assert math.isfinite(mean) and mean < 0


# ------------------------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------------------------
def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "baselines.evaluate", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_evaluate_cli_json():
    """``python -m baselines.evaluate ... --json`` prints one valid JSON object with the documented keys; TT on
    TDMA at ρ = 0.5 agrees with Theorem 3 (2.0) within the reported standard error."""
    done = run_cli("--policy", "tt", "--mac", "tdma", "--n-agents", "2", "--rho", "0.5", "--json",
                   "--target-rel-stderr", "0.01", "--seed", "3")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    for key in ("normalized_cost", "stderr", "theory", "load", "loss_rate", "p_theory", "delta", "slot", "dt",
                "tau", "rho", "rho_design"):
        assert key in record
    assert record["theory"] == pytest.approx(2.0)
    assert abs(record["normalized_cost"] - 2.0) < Z_GATE * record["stderr"]
    assert record["slot"] == pytest.approx(2.0) and record["delta"] is None

    done = run_cli("--policy", "et", "--mac", "bernoulli", "--n-agents", "3", "--rho", "0.2", "--json",
                   "--target-rel-stderr", "0.05", "--steps-per-event", "20", "--n-copies", "256")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["loss_prob"] == pytest.approx(theory.aloha_loss_prob(0.2, 3))  # p_PA by default
    assert record["p_theory"] == pytest.approx(record["loss_prob"])
    assert record["theory"] == pytest.approx(theory.et_cost_normalized(0.2, 3, record["loss_prob"]))


def test_evaluate_cli_answers_a_ring_event_by_event():
    """``--graph ring``: ET on pure ALOHA on a ring is answered event by event (no steps), with no theory (the
    complete graph's formulas do not apply) and the graph in the record."""
    done = run_cli("--policy", "et", "--mac", "aloha", "--graph", "ring", "--n-agents", "4", "--rho", "0.5", "--json",
                   "--target-rel-stderr", "0.05", "--n-copies", "1024")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["time_model"] == "event" and record["steps"] == 0 and record["graph"] == "ring"
    assert record["theory"] is None and record["theory_exact"] is None
    assert record["stderr"] <= 0.05 * record["normalized_cost"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--policy", "tt", "--mac", "tdma", "--n-agents", "2", "--rho", "1.5"), "--rho"),
        (("--policy", "et", "--mac", "aloha", "--n-agents", "1", "--rho", "0.2"), "--n-agents"),
        (("--policy", "et", "--mac", "aloha", "--n-agents", "3", "--rho", "0.2", "--dt", "0.3"), "tau"),
        (("--policy", "et", "--mac", "bernoulli", "--n-agents", "3", "--rho", "0.2", "--loss-prob", "1"),
         "--loss-prob"),
        (("--policy", "xx", "--mac", "aloha", "--n-agents", "3", "--rho", "0.2"), "--policy"),
        (("--policy", "et", "--mac", "aloha", "--n-agents", "3", "--rho", "0.2", "--backoff", "1"), "--backoff"),
        (("--policy", "et", "--mac", "aloha", "--n-agents", "4", "--rho", "0.5", "--graph", "hexagon"), "graph"),
    ],
)
def test_evaluate_cli_rejects_bad_values(args, message, capsys):
    """Bad values exit with argparse's status 2 and a message naming the option (in-process: fast)."""
    from baselines.evaluate import main

    with pytest.raises(SystemExit) as excinfo:
        main(list(args))
    assert excinfo.value.code == 2
    assert message in capsys.readouterr().err


def test_evaluate_cli_error_as_a_subprocess():
    done = run_cli("--policy", "et", "--mac", "aloha", "--n-agents", "3", "--rho", "nan")
    assert done.returncode == 2
    assert "--rho must be finite" in done.stderr


def test_default_steps_per_event_table():
    assert default_steps_per_event(2) == 100
    assert default_steps_per_event(72) == 40
    assert 40 <= default_steps_per_event(30) <= 60
