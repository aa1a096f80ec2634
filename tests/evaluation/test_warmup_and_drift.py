"""Warm-ups that fit the rule for every rule, and the drift check that calls a non-stationary run so (issue 22,
items 4 and 5)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from cnet_env.evaluation import (
    DRIFT_Z,
    WARMUP_UNFORGOTTEN,
    ScheduleHint,
    drift_statistic,
    evaluate,
    evaluate_on_grid,
    run_schedule,
    schedule_measures_warmup,
)
from cnet_env.experiments.references import centralized_point
from cnet_env.experiments.sweeps import build_point, run_point, schedule_hint, warmup_loss_prob
from cnet_env.policies import TimeTriggered
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore
from cnet_env.sim.streams import seed_sequence

Z_GATE = 4.5


# ---------------------------------------------------------------------------------------------------------------
# item 4: the warm-up
# ---------------------------------------------------------------------------------------------------------------
def test_random_sending_on_aloha_gets_its_exact_loss_probability() -> None:
    """random/aloha N = 2 ρ = 0.2 on the grid: the hint's p is the packet loss the channel produces (it was 0, which
    gave 7 time units of warm-up at a loss rate of 0.32 and a cost 2 % low). The channel's loss fraction is
    compared with it within 4.5 standard errors of its spread between copies."""
    point = build_point("random", "aloha", 2, 0.2, grid=True)
    p = warmup_loss_prob(point)
    assert p is not None and schedule_hint(point).loss_prob == p
    a = point.params["rate"] * point.config.dt
    assert p == pytest.approx(1.0 - (1.0 - a) ** ((2 * point.config.tau_steps - 1) * 2 - 1), rel=1e-12)

    copies, steps = 256, 6000
    core, policy = ConsensusCore(point.config, copies), point.make_policy()
    obs = core.reset(seed=1)
    policy.reset(point.config, copies, 2)
    lost, due = np.zeros(copies), np.zeros(copies)
    for _ in range(steps):
        result = core.step(policy.act(obs))
        obs = core.observe()
        lost += result.losses
        due += result.losses + result.deliveries
    fraction = lost / due
    se = fraction.std(ddof=1) / math.sqrt(copies)
    assert abs(fraction.mean() - p) < Z_GATE * se, (fraction.mean(), p, se)
    # and the rule's warm-up covers ln(1e-2)/ln(p) mean gaps (+ 2τ)
    events = math.log(WARMUP_UNFORGOTTEN) / math.log(p)
    warmup, _ = run_schedule(point.config, schedule_hint(point))
    assert warmup >= events * point.mean_interevent_design / point.config.dt


@pytest.mark.parametrize(
    "policy, mac, expected",
    [
        ("random", "bernoulli", "channel"),  # only the channel's coin flips lose packets
        ("et_cs", "bernoulli", "channel"),
        ("tt", "bernoulli", "channel"),
        ("random", "ideal", 0.0),
        ("et_cs", "aloha", None),  # carrier sense: no formula, the warm-up is measured
        ("et", "csma", None),
        ("random", "csma", None),
        ("random", "slotted_aloha", None),
        ("et", "aloha", "p_discrete"),  # Lemma 3 on the step grid, as before
        ("tt", "tdma", 0.0),
    ],
)
def test_every_rule_gets_a_loss_probability_or_none(policy: str, mac: str, expected: object) -> None:
    """Each rule's hint carries what is known of its losses; ``None`` (no formula) where it was silently 0."""
    point = build_point(policy, mac, 6, 0.6, grid=True)
    hint = schedule_hint(point)
    if expected == "channel":
        assert hint.loss_prob == point.config.loss_prob > 0
    elif expected == "p_discrete":
        assert hint.loss_prob == point.p_discrete is not None
    else:
        assert hint.loss_prob == expected
    assert schedule_measures_warmup(hint)


def test_the_centralised_reference_knows_its_losses() -> None:
    """One packet at a time never overlaps: p = 0 on aloha, the channel's p on bernoulli (was 0 there)."""
    for mac, expected in (("aloha", 0.0), ("bernoulli", 0.3), ("ideal", 0.0)):
        config = ConsensusConfig(n_agents=6, mac=mac, tau=0.1, dt=0.01, loss_prob=0.3)
        assert schedule_hint(centralized_point(config, 4.0, 0.6)).loss_prob == expected


def test_a_period_with_losses_waits_for_a_delivery() -> None:
    """TT on bernoulli: each period's one packet is lost with probability p, so the warm-up holds ln(1e-2)/ln(p)
    periods after the first send (it was one period whatever p)."""
    point = build_point("tt", "bernoulli", 6, 0.6, grid=True, loss_prob=0.5)
    warmup, _ = run_schedule(point.config, schedule_hint(point))
    period = round(point.params["period"] / point.config.dt)
    first = max(period, point.config.tau_steps)
    assert warmup == first + math.ceil(math.log(1e-2) / math.log(0.5) * period)
    lossless = run_schedule(point.config, ScheduleHint(period=point.params["period"], loss_prob=0.0))[0]
    assert lossless == first + period  # unchanged without losses


def _remembering(point, seed, steps: int, copies: int) -> float:
    """Replays :func:`evaluate_on_grid`'s warm-up (its seeds; the estimator's recorders draw nothing) and returns
    the fraction of copies that have not yet delivered a packet started τ or more after the start."""
    sim_seed, policy_seed = seed_sequence(seed).spawn(2)
    core, policy = ConsensusCore(point.config, copies), point.make_policy()
    obs = core.reset(seed=sim_seed)
    policy.reset(point.config, copies, policy_seed)
    forgotten = np.zeros(copies, dtype=bool)
    q = point.config.tau_steps
    for k in range(1, steps + 1):
        result = core.step(policy.act(obs))
        obs = core.observe()
        if k >= 2 * q:  # delivered at the end of step k: started at step k − q + 1 >= q (time τ)
            forgotten |= result.deliveries > 0
    return 1.0 - forgotten.mean()


def test_the_measured_warmup_meets_the_rule_for_poisson_starts() -> None:
    """Random sending has Poisson starts: the rule's count ln(1e-2)/ln(p) is too short for them (P(no delivery)
    = exp(−k(1−p)) after k mean gaps, not p^k). The evaluation extends the warm-up, whole mean gaps at a time,
    until at most 1 % of the copies still remember the start; replaying its warm-up checks that it stopped at
    the first gap where that held."""
    point = build_point("random", "aloha", 2, 0.2, grid=True)
    hint = schedule_hint(point)
    copies, seed = 512, 3
    result = evaluate_on_grid(point.make_policy(), point.config, n_copies=copies, seed=seed, schedule=hint,
                              max_steps=400, target_rel_stderr=10.0)
    rule, _ = run_schedule(point.config, hint)
    gap = math.ceil(point.mean_interevent_design / point.config.dt)
    assert result.warmup_steps > rule and (result.warmup_steps - rule) % gap == 0
    assert _remembering(point, seed, result.warmup_steps, copies) <= WARMUP_UNFORGOTTEN
    assert _remembering(point, seed, result.warmup_steps - gap, copies) > WARMUP_UNFORGOTTEN
    # the record of run_point reports the warm-up actually run
    record = run_point(point, seed=seed, n_copies=copies, max_steps=400, target_rel_stderr=10.0)
    assert record["warmup_steps"] == result.warmup_steps


def test_an_explicit_warmup_is_kept_exactly() -> None:
    """warmup_steps given by the caller is not measured or extended."""
    point = build_point("random", "aloha", 2, 0.2, grid=True)
    result = evaluate_on_grid(point.make_policy(), point.config, n_copies=16, seed=0, warmup_steps=7,
                              schedule=schedule_hint(point), max_steps=100, target_rel_stderr=10.0)
    assert result.warmup_steps == 7


def test_a_warmup_that_never_forgets_warns() -> None:
    """A rule whose packets are (almost) all lost: the measured warm-up gives up after its cap and says so."""
    config = ConsensusConfig(n_agents=2, mac="bernoulli", tau=1.0, dt=0.5, loss_prob=0.999)
    policy = TimeTriggered(1.0)
    with pytest.warns(RuntimeWarning, match="delivered no packet"):
        result = evaluate_on_grid(policy, config, n_copies=16, seed=0, schedule=ScheduleHint(period=1.0),
                                  max_steps=20, target_rel_stderr=10.0)
    assert result.warmup_steps > 200 * 2  # 200 periods of 2 steps beyond the rule's


# ---------------------------------------------------------------------------------------------------------------
# item 5: the drift check
# ---------------------------------------------------------------------------------------------------------------
def test_drift_statistic_on_synthetic_halves() -> None:
    """Same law in both halves: |z| small, not flagged; a second half twice the first: flagged; a significant
    but tiny change (1 %) is below DRIFT_MIN_CHANGE: not flagged."""
    rng = np.random.default_rng(0)
    first = rng.exponential(1.0, 256)
    same = drift_statistic(first, rng.exponential(1.0, 256))
    assert not same.detected and abs(same.z) < Z_GATE
    grown = drift_statistic(first, 2.0 * first + rng.exponential(0.1, 256))
    assert grown.detected and grown.ratio == pytest.approx(2.0, rel=0.1) and grown.z > DRIFT_Z
    tiny = drift_statistic(first, 1.01 * first)  # z is infinite-like (no spread), the change is not material
    assert tiny.z > DRIFT_Z and not tiny.detected
    with pytest.raises(ValueError, match="first and second"):
        drift_statistic(first, first[:10])


def test_the_ring_with_reuse_and_copying_receptions_is_called_not_stationary() -> None:
    """The issue's example: N = 16 on the ring, reuse TDMA, γ = 1 grows without bound (docs/topologies.md):
    a warning and the flag in the result and its JSON, at evaluate's default 128 copies (the z-score between
    copies grows as √R: with 32 copies this run's second half costs 1.8× its first at z = 4.4 only)."""
    config = ConsensusConfig(n_agents=16, graph="ring", mac="tdma", tau=1.0, dt=1.0, slot=1.0, tdma_reuse=True)
    with pytest.warns(RuntimeWarning, match="not stationary"):
        result = evaluate(TimeTriggered(), config, max_steps=2000, seed=0)
    assert result.drift_detected is True and result.drift > 1.5 and result.drift_z > DRIFT_Z
    record = json.loads(json.dumps(result.as_dict()))
    assert record["drift_detected"] is True and record["drift"] == result.drift


def test_stationary_points_are_not_flagged() -> None:
    """TT/TDMA and ET/ALOHA at usual points: checked, not flagged, and run_point's record carries the keys."""
    for policy, mac in (("tt", "tdma"), ("et", "aloha")):
        point = build_point(policy, mac, 6, 0.6, grid=True)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no drift warning (nor any other)
            record = run_point(point, seed=0, n_copies=64, max_steps=4000, target_rel_stderr=0.01)
        assert record["drift_detected"] is False and abs(record["drift_z"]) < DRIFT_Z
        assert record["drift"] == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize("policy, mac", [("tt", "tdma"), ("et", "aloha")])
def test_the_drift_z_is_calibrated_on_a_stationary_point(policy: str, mac: str) -> None:
    """On a stationary point, 32 independent groups of 64 copies (one run of 2048 copies after the rule's
    warm-up) give z-scores that behave like standard normals: none beyond DRIFT_Z, and the mean of z² within 4.5
    of its standard deviation √(2/32) of 1 (chi-square with 1 degree of freedom, the t with 63 degrees of freedom
    is near enough), so the threshold's false-alarm bound (below 1e-6 for normal z) applies."""
    point = build_point(policy, mac, 2, 0.5, grid=True, steps_per_event=20)
    groups, per_group, half = 32, 64, 500
    copies = groups * per_group
    warmup, _ = run_schedule(point.config, schedule_hint(point))
    core, rule = ConsensusCore(point.config, copies), point.make_policy()
    obs = core.reset(seed=5)
    rule.reset(point.config, copies, 6)
    halves = np.zeros((2, copies))
    for k in range(warmup + 2 * half):
        result = core.step(rule.act(obs))
        obs = core.observe()
        if k >= warmup:
            halves[(k - warmup) // half] += result.cost
    zs = np.array([drift_statistic(*halves[:, g * per_group:(g + 1) * per_group]).z for g in range(groups)])
    assert np.all(np.abs(zs) < DRIFT_Z), zs
    assert abs(np.mean(zs**2) - 1.0) < Z_GATE * math.sqrt(2.0 / groups), zs


def test_drift_is_not_checked_where_it_does_not_apply() -> None:
    """An event-by-event answer (a renewal process, stationary by construction) and a run with too few copies
    report ``None``, not a verdict."""
    event = run_point(build_point("et", "aloha", 2, 0.5), seed=0, n_copies=64, target_rel_stderr=0.05)
    assert event["time_model"] == "event" and event["drift_detected"] is None
    few = evaluate(TimeTriggered(), ConsensusConfig(n_agents=2, mac="tdma", tau=1.0, dt=1.0, slot=2.0),
                   n_copies=8, max_steps=400, seed=0)
    assert few.drift_detected is None and few.drift is None


def test_an_extrapolated_answer_carries_the_check() -> None:
    """Random sending on CSMA is extrapolated from three grids: each is checked and the answer reports the
    verdict."""
    point = build_point("random", "csma", 2, 0.5)
    record = run_point(point, seed=0, n_copies=32, max_steps=1000, target_rel_stderr=0.05)
    assert record["time_model"] == "extrapolated" and record["drift_detected"] is False
    assert abs(record["drift_z"]) < DRIFT_Z
