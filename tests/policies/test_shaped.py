"""The searchable trigger :class:`cnet_env.policies.shaped.ShapedThreshold` and the population scorer of the search."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnet_env.evaluation.estimators import contract_of
from cnet_env.evaluation.grid import choose_estimator
from cnet_env.evaluation.protocol import PLAIN_CONTRACT, EstimatorContract
from cnet_env.policies import EventTriggeredCarrierSense
from cnet_env.policies.shaped import DEFAULT_KNOTS_TAU, FIRST_KNOTS_TAU, ShapedThreshold, knots_for_budget
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_E, OBS_E_STEP_START, OBS_TIME_SINCE_ARRIVAL, OBS_TIME_SINCE_START, ConsensusCore
from training.search import population_scores


@pytest.mark.parametrize("n_agents, backoff", [(2, 0.0), (6, 0.02), (12, 0.2)])
def test_the_flat_shape_is_et_cs_decision_for_decision(n_agents, backoff):
    """g ≡ 0, no lost factor, no carry: the same decisions as ET-CS with Δ = exp(log_delta) at every step of
    3000, with the same core and policy seeds (so the warm start of the search *is* tuned ET-CS)."""
    config = ConsensusConfig(n_agents=n_agents, mac="aloha")
    log_delta = math.log(0.7)
    shaped, reference = ShapedThreshold(log_delta, backoff=backoff), EventTriggeredCarrierSense(math.exp(log_delta),
                                                                                                backoff)
    cores = ConsensusCore(config, 32), ConsensusCore(config, 32)
    obs = [core.reset(seed=3) for core in cores]
    shaped.reset(config, 32, 9)
    reference.reset(config, 32, 9)
    starts = 0
    for _ in range(3000):
        a, b = shaped.act(obs[0]), reference.act(obs[1])
        np.testing.assert_array_equal(a, b)
        starts += int(cores[0].step(a).starts.sum())
        cores[1].step(b)
        obs = [core.observe() for core in cores]
    assert starts > 1000  # not vacuous: the rule sent all along


def test_a_population_gives_each_candidate_its_own_rows():
    """Rows k·C … k·C + C − 1 get candidate k's thresholds: equal to those of the candidate alone."""
    config = ConsensusConfig(n_agents=3, mac="aloha")
    rng = np.random.default_rng(0)
    params = rng.normal(scale=0.2, size=(3, ShapedThreshold(0.0).n_params))
    params[:, 0] += math.log(0.8)
    population = ShapedThreshold.population(params, 4, backoff=0.0)
    population.reset(config, 12, 0)
    core = ConsensusCore(config, 12)
    obs = core.reset(seed=1)
    for _ in range(50):
        obs = (core.step(np.zeros((12, 3), dtype=bool)), core.observe())[1]
    together = population.thresholds(obs)
    for k in range(3):
        alone = ShapedThreshold.from_vector(params[k], backoff=0.0)
        alone.reset(config, 4, 0)
        np.testing.assert_array_equal(together[4 * k:4 * k + 4], alone.thresholds(obs[4 * k:4 * k + 4]))
    assert not np.array_equal(together[:4], together[4:8])


def test_the_threshold_follows_the_knots_and_the_lost_flag():
    """Δ at time s since the last start is exp(log_delta + g(s/τ)), linear in between, constant beyond the last
    knot; a missing packet multiplies it by exp(lost_log_factor)."""
    config = ConsensusConfig(n_agents=2, mac="aloha")
    factors = np.linspace(0.3, -0.4, len(DEFAULT_KNOTS_TAU))
    rule = ShapedThreshold(math.log(0.5), factors, lost_log_factor=-0.25)
    rule.reset(config, 1, 0)
    obs = np.zeros((1, 2, 9), dtype=np.float32)
    tau = config.tau
    knots = np.array(DEFAULT_KNOTS_TAU)
    middle = 0.5 * (knots[1] + knots[2])  # halfway between the second and third knots
    for s, arrival, expected in [(0.0, 0.0, factors[0]), (middle * tau, middle * tau, 0.5 * (factors[1] + factors[2])),
                                 (0.6 * tau, 0.6 * tau, np.interp(0.6, knots, factors)),
                                 (9 * tau, 8 * tau, factors[-1]),  # arrived τ after the start: delivered
                                 (9 * tau, 20 * tau, factors[-1] - 0.25)]:  # no arrival since: lost
        obs[..., 2], obs[..., 4] = s, arrival
        np.testing.assert_allclose(rule.thresholds(obs), 0.5 * np.exp(expected), rtol=1e-6)


def test_carry_adds_the_noise_a_lost_packet_left_uncorrected():
    """Two agents send at once on ALOHA: the packets collide. Each agent's uncorrected noise is then its e just
    before the start, until the next delivered packet clears it."""
    config = ConsensusConfig(n_agents=2, mac="aloha")
    rule = ShapedThreshold(math.log(10.0), carry=1.0)  # a threshold that never fires: we send by hand
    rule.reset(config, 1, 0)
    core = ConsensusCore(config, 1)
    obs = core.reset(seed=4)
    for _ in range(30):
        rule.act(obs)
        core.step(np.zeros((1, 2), dtype=bool))
        obs = core.observe()
    before = obs[0, :, OBS_E].astype(np.float64)
    rule.act(obs)
    result = core.step(np.ones((1, 2), dtype=bool))  # both start: a collision
    assert result.starts[0] == 2
    for _ in range(config.tau_steps + 3):
        obs = core.observe()
        rule.act(obs)
        core.step(np.zeros((1, 2), dtype=bool))
    assert core.observe()[0, 0, 4] > config.tau  # nothing arrived since the start
    np.testing.assert_allclose(rule._uncorrected[0], before, rtol=1e-6)
    rule.act(core.observe())
    core.step(np.array([[True, False]]))  # one sender: delivered τ later
    for _ in range(config.tau_steps + 1):
        rule.act(core.observe())
        core.step(np.zeros((1, 2), dtype=bool))
    assert np.all(rule._uncorrected == 0.0)


def test_json_round_trip_and_bad_input():
    rule = ShapedThreshold(-0.3, np.arange(len(DEFAULT_KNOTS_TAU)) * 0.01, lost_log_factor=-0.1, carry=0.5,
                           backoff=0.02)
    back = ShapedThreshold.from_json(rule.to_json())
    np.testing.assert_array_equal(back.vector(), rule.vector())
    assert back.backoff == rule.backoff
    with pytest.raises(ValueError, match="finite"):
        ShapedThreshold(float("nan"))
    with pytest.raises(ValueError, match="knots_tau"):
        ShapedThreshold(0.0, knots_tau=(0.5, 1.0))
    with pytest.raises(ValueError, match="params must have shape"):
        ShapedThreshold.population(np.zeros((2, 3)), 4)
    with pytest.raises(ValueError, match="copies_per_candidate"):
        ShapedThreshold.population(np.zeros((2, rule.n_params)), 0)
    population = ShapedThreshold.population(np.zeros((2, rule.n_params)), 4)
    with pytest.raises(ValueError, match="n_copies must be P·C"):
        population.reset(ConsensusConfig(n_agents=2), 6, 0)
    with pytest.raises(ValueError, match="not a shaped_threshold rule"):
        ShapedThreshold.from_json({"rule": "other"})


@pytest.mark.parametrize(("kwargs", "error", "named"), [
    ({"log_factors": np.zeros(len(DEFAULT_KNOTS_TAU) - 1)}, ValueError, "one value per knot"),
    ({"log_factors": np.zeros(len(DEFAULT_KNOTS_TAU) + 1)}, ValueError, "one value per knot"),
    ({"log_factors": np.zeros(len(DEFAULT_KNOTS_TAU)), "knots_tau": DEFAULT_KNOTS_TAU[:-1]}, ValueError,
     "one value per knot"),
    ({"log_delta": 1e6}, ValueError, r"log_delta must be in \[-700, 700\]"),
    ({"log_delta": True}, TypeError, "log_delta must be a real number"),
    ({"log_factors": [True] + [0.0] * (len(DEFAULT_KNOTS_TAU) - 1)}, TypeError, r"log_factors\[0\]"),
    ({"knots_tau": np.array([False, True])}, TypeError, r"knots_tau\[0\]"),
    ({"carry": float("inf")}, ValueError, "carry must be finite"),
    ({"lost_log_factor": "0.1"}, TypeError, "lost_log_factor must be a real number"),
])
def test_the_rule_refuses_parameters_that_are_not_its_own(kwargs, error, named):
    """One log-factor per knot (fewer gave an IndexError at the first step, more were ignored), a log_delta whose
    exp is a finite threshold (1e6 raised OverflowError), no bools for numbers (true was read as 1.0)."""
    with pytest.raises(error, match=named):
        ShapedThreshold(**{"log_delta": 0.0, **kwargs})
    data = {**ShapedThreshold(0.0).to_json(), **{key: np.asarray(value).tolist() if isinstance(value, np.ndarray)
                                                 else value for key, value in kwargs.items()}}
    with pytest.raises(error, match=named):
        ShapedThreshold.from_json(data)


def test_per_copy_seeds_give_common_random_numbers():
    """The search's common random numbers: copies given equal per-copy seeds see equal noise (silent copies keep
    equal states, bit for bit), different seeds different noise; a malformed list is refused."""
    config = ConsensusConfig(n_agents=3, mac="aloha")
    base = np.random.SeedSequence(5).spawn(2)
    core = ConsensusCore(config, 4)
    core.reset(seed=[base[0], base[1], base[0], base[1]])
    for _ in range(100):
        core.step(np.zeros((4, 3), dtype=bool))
    np.testing.assert_array_equal(core.x[0], core.x[2])
    np.testing.assert_array_equal(core.x[1], core.x[3])
    assert not np.array_equal(core.x[0], core.x[1])
    with pytest.raises(TypeError, match="per-copy seeds"):
        core.reset(seed=[base[0]] * 3)


def test_population_scores_shape_and_ranking():
    """Each candidate gets its own J, load and error; a much lower threshold sends far more (load ∝ Δ^-2)."""
    config = ConsensusConfig(n_agents=2, mac="aloha")
    low, high = np.zeros(ShapedThreshold(0.0).n_params), np.zeros(ShapedThreshold(0.0).n_params)
    low[0], high[0] = math.log(0.5), math.log(1.0)
    scores = population_scores(config, np.stack([low, high]), 0.0, copies=16, warmup_steps=200, measure_steps=1000,
                               seed=3)
    assert scores.cost.shape == scores.load.shape == scores.stderr.shape == (2,)
    assert scores.copy_cost.shape == scores.copy_load.shape == (2, 16)
    np.testing.assert_allclose(scores.copy_cost.mean(axis=1), scores.cost, rtol=1e-12)
    assert scores.load[0] > 2.5 * scores.load[1] > 0 and np.all(scores.stderr > 0)
    np.testing.assert_array_equal(scores.log_delta, [low[0], high[0]])  # no target load: nothing calibrated


def test_the_warm_up_calibrates_every_candidate_to_the_target_load():
    """Candidates whose thresholds send at loads 0.11 to 0.75 all end within 0.03 of the target 0.3 once the
    warm-up calibrates them. The tolerance: the calibration's last Newton steps average parts of ~380 starts per
    candidate (load noise ~5 %, ~2 % after the decreasing gains) and the measured load has ~5800 starts (1.3 %):
    together about 0.007 at load 0.3, so 0.03 is over 4 standard deviations."""
    config = ConsensusConfig(n_agents=2, mac="aloha")
    params = np.zeros((3, ShapedThreshold(0.0).n_params))
    params[:, 0] = np.log([0.45, 0.7, 1.3])
    plain = population_scores(config, params, 0.05, copies=64, warmup_steps=2000, measure_steps=3000, seed=4)
    assert plain.load.max() > 0.6 and plain.load.min() < 0.15  # far from the target without the calibration
    scores = population_scores(config, params, 0.05, copies=64, warmup_steps=2000, measure_steps=3000, seed=4,
                               target_load=0.3)
    assert np.all(np.abs(scores.load - 0.3) < 0.03), scores.load
    assert np.ptp(scores.log_delta) < 0.1  # the same rule shape lands at about the same threshold
    with pytest.raises(ValueError, match="warmup_steps must be >= calibration_rounds"):
        population_scores(config, params, 0.05, copies=4, warmup_steps=9, measure_steps=10, seed=4, target_load=0.3)
    with pytest.raises(ValueError, match="log_delta must hold 2 finite"):
        ShapedThreshold.population(params[:2], 4, 0.0).set_log_delta(np.zeros(3))


def test_knots_reach_the_mean_gap_at_low_budgets():
    """Beyond the default knots (up to 5τ), two more at 1.5 and 2.5 mean gaps τ/L where those pass 6.25τ."""
    assert knots_for_budget(None) == knots_for_budget(0.6) == knots_for_budget(0.8) == DEFAULT_KNOTS_TAU
    assert knots_for_budget(0.2) == (*DEFAULT_KNOTS_TAU, 7.5, 12.5)
    assert knots_for_budget(0.3) == (*DEFAULT_KNOTS_TAU, 8.333333)  # 1.5/0.3 = 5 is not beyond 6.25
    assert knots_for_budget(0.4) == DEFAULT_KNOTS_TAU  # 2.5/0.4 = 6.25 is not beyond either
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="target_load"):
            knots_for_budget(bad)


def test_the_bridge_test_with_a_threshold_per_element_is_the_exact_series():
    """The per-element bridge exit probability equals cnet_env.theory's exact image series to 1e-15, for thresholds
    where four terms suffice (Δ² >= 4.5·dt) and for narrower ones (the whole series)."""
    from cnet_env import theory
    from cnet_env.policies import bridge_exit_prob_small_step

    rng = np.random.default_rng(0)
    delta = rng.uniform(0.05, 1.0, 4000)
    a, b = rng.uniform(-1, 1, 4000) * delta, rng.uniform(-1, 1, 4000) * delta
    assert (delta**2 < 4.5 * 0.01).sum() > 300  # both regimes are exercised
    np.testing.assert_allclose(bridge_exit_prob_small_step(a, b, delta, 0.01),
                               theory.bridge_exit_prob(a, b, delta, 0.01), rtol=0, atol=1e-15)


def test_the_final_check_keeps_the_search_mean_only_when_it_is_clearly_better():
    """The mean replaces the start only when lower by more than 2 standard errors of the paired difference: the
    same per-copy costs shifted by 1.5 and by 3 paired standard errors give 'start' and 'mean'."""
    from training.search import FINAL_CHECK_Z, Scores, keep_search_mean

    rng = np.random.default_rng(0)
    start = 2.0 + rng.normal(scale=0.1, size=256)
    noise = rng.normal(scale=0.02, size=256)  # the paired difference's own noise (common random numbers)
    stderr = noise.std(ddof=1) / math.sqrt(256)
    load = np.full((2, 256), 0.4)
    for shift, kept in ((1.5, 1), (3.0, 0)):
        mean = start + noise - noise.mean() - shift * stderr
        costs = np.stack([mean, start])
        scores = Scores(costs.mean(axis=1), load.mean(axis=1), costs.std(axis=1) / 16, np.zeros(2), costs, load)
        chosen, se = keep_search_mean(scores, scores.cost, slope=-3.0, budget=0.4)
        assert chosen == kept and se == pytest.approx(stderr, rel=1e-9)
    assert FINAL_CHECK_Z == 2.0


def test_the_default_knots_resolve_the_first_tau():
    """The shape has a knot every quarter τ up to 1.5τ: it can raise the threshold while the last packet is in flight
    (the first τ after a start) and drop it within a quarter τ after the packet is due."""
    assert {0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5} <= set(DEFAULT_KNOTS_TAU)
    assert ShapedThreshold(0.0).n_params == len(DEFAULT_KNOTS_TAU) + 3 == 13
    assert set(FIRST_KNOTS_TAU) < set(DEFAULT_KNOTS_TAU)


#: models/n2_aloha_load0.4/final/trigger.json as shipped before the quarter-τ knots (8 knots)
_FIRST_N2_LOAD04 = {
    "rule": "shaped_threshold", "log_delta": -0.31388546353232055,
    "log_factors": [-0.30301593235671714, 0.3070094731178543, 0.2200998641784226, -0.21364747157024563,
                    -0.16762926865424027, -0.08633983026646933, -0.1753936298050813, -0.19628887408554238],
    "lost_log_factor": 0.1495320520905429, "carry": -0.08528765845194473, "backoff": 0.0,
    "knots_tau": [0.0, 0.5, 1.0, 1.25, 1.5, 2.0, 3.0, 5.0]}


def _shipped_rules() -> list[tuple[str, dict]]:
    from cnet_env.experiments import files
    from training.manifest import MODELS_DIR

    shipped = [(path.parent.parent.name, files.read_json(path))
               for path in sorted(MODELS_DIR.glob("*/final/trigger.json"))]
    return [*shipped, ("first_n2_aloha_load0.4", _FIRST_N2_LOAD04)]


@pytest.mark.parametrize(("name", "data"), _shipped_rules(), ids=[name for name, _ in _shipped_rules()])
def test_a_stored_rule_keeps_its_own_knots(name, data):
    """Every shipped trigger.json (those of 8 knots, written before the quarter-τ knots, and the others) reads back as
    the rule it stores: the same knots and parameters, written back to the same JSON, and the threshold at any time
    since the last start the piecewise-linear interpolation between its own knots (numpy's interp, not the rule's
    code), flat beyond the last, times exp(lost_log_factor) while the packet is missing."""
    rule = ShapedThreshold.from_json(data)
    assert rule.to_json() == data
    assert rule.knots.tolist() == data["knots_tau"] and rule.n_params == len(data["knots_tau"]) + 3
    config = ConsensusConfig(n_agents=3, mac="aloha")
    rule.reset(config, 1, 0)
    tau, knots = config.tau, np.asarray(data["knots_tau"])
    since_start = np.linspace(0.0, 1.2 * knots[-1], 999).astype(np.float32) * np.float32(tau)
    for lost in (False, True):
        since_arrival = since_start + np.float32(tau) if lost else np.maximum(since_start - np.float32(tau), 0.0)
        obs = np.zeros((1, since_start.size, 9), dtype=np.float32)
        obs[0, :, OBS_TIME_SINCE_START], obs[0, :, OBS_TIME_SINCE_ARRIVAL] = since_start, since_arrival
        flag = lost & (since_start >= tau - 0.005)
        expected = np.exp(data["log_delta"] + np.interp(since_start.astype(np.float64) / tau, knots,
                                                        data["log_factors"]) + data["lost_log_factor"] * flag)
        np.testing.assert_allclose(rule.thresholds(obs)[0], expected, rtol=1e-14, atol=0)
    if len(data["knots_tau"]) == len(FIRST_KNOTS_TAU):  # the knots of the first searches, not today's default
        assert tuple(data["knots_tau"]) == FIRST_KNOTS_TAU


def _decisions_under_sign_flips(carry: float, flips: str) -> tuple[np.ndarray, np.ndarray]:
    """Actions of two copies of one rule (same seeds) over 1500 steps of N = 3 on ALOHA: one sees the core's
    observations, the other the same with e and noise_at_step_start negated, ``flips``: ``"piece"``, a sign per
    agent and inter-start interval, drawn anew at every start (the flips the sign-symmetrised estimator averages
    over); ``"copy"``: one sign per copy for the whole run."""
    config = ConsensusConfig(n_agents=3, mac="aloha")
    copies = 64
    rule = dict(log_delta=math.log(0.6), log_factors=np.linspace(0.4, -0.3, len(DEFAULT_KNOTS_TAU)),
                lost_log_factor=-0.3, carry=carry, backoff=0.02)
    plain, flipped = ShapedThreshold(**rule), ShapedThreshold(**rule)
    plain.reset(config, copies, 5)
    flipped.reset(config, copies, 5)
    core = ConsensusCore(config, copies)
    obs = core.reset(seed=2)
    rng = np.random.default_rng(9)
    signs = np.where(rng.random((copies, 1)) < 0.5, -1.0, 1.0).astype(np.float32) * np.ones((1, 3), np.float32)
    seen, other = [], []
    for _ in range(1500):
        if flips == "piece":  # e restarts at a start: a new piece for every agent of that copy
            started = obs[:, 0, OBS_TIME_SINCE_START] < 1.5 * config.dt
            signs[started] = np.where(rng.random((int(started.sum()), 3)) < 0.5, -1.0, 1.0)
        negated = obs.copy()
        negated[:, :, OBS_E] *= signs
        negated[:, :, OBS_E_STEP_START] *= signs
        actions = plain.act(obs)
        seen.append(actions)
        other.append(flipped.act(negated))
        core.step(actions)
        obs = core.observe()
    return np.array(seen), np.array(other)


def test_sign_symmetrised_estimator_only_without_carry():
    """The sign-symmetrised estimator needs decisions that stay the same when any one agent's noise piece (since a
    start) is negated. Without carry the rule reads |e_i|: every decision stays. With carry it reads
    |e_i + β·c_i|, and c_i holds earlier pieces: flipping pieces one by one changes decisions (flipping a whole
    copy does not, but that is not the estimator's premise), so the rule falls back to the plain estimator
    wherever a candidate carries noise."""
    seen, other = _decisions_under_sign_flips(0.0, "piece")
    assert seen.sum() > 500
    np.testing.assert_array_equal(seen, other)
    seen, other = _decisions_under_sign_flips(0.8, "copy")
    np.testing.assert_array_equal(seen, other)
    seen, other = _decisions_under_sign_flips(0.8, "piece")
    assert (seen != other).any()

    aloha = ConsensusConfig(n_agents=3, mac="aloha")
    assert contract_of(ShapedThreshold(0.0)) == EstimatorContract(noise_sign_invariant=True)
    assert choose_estimator(ShapedThreshold(0.0), aloha) == "symmetrized"
    assert contract_of(ShapedThreshold(0.0, carry=1e-9)) == PLAIN_CONTRACT
    assert choose_estimator(ShapedThreshold(0.0, carry=-0.1), aloha) == "plain"
    with pytest.raises(ValueError, match="noise_sign_invariant"):
        choose_estimator(ShapedThreshold(0.0, carry=0.1), aloha, "symmetrized")
    params = np.zeros((2, ShapedThreshold(0.0).n_params))
    assert contract_of(ShapedThreshold.population(params, 4)) == EstimatorContract(noise_sign_invariant=True)
    params[1, -1] = 0.2  # one candidate of the population carries noise: the whole run is averaged plainly
    assert contract_of(ShapedThreshold.population(params, 4)) == PLAIN_CONTRACT
    assert ShapedThreshold.estimator_contract == EstimatorContract(noise_sign_invariant=True)  # the class's own


def test_a_carrying_rule_is_evaluated_plainly():
    """evaluate() takes the fallback: a rule with carry reports the plain estimate as its estimate."""
    from cnet_env.evaluation import evaluate

    config = ConsensusConfig(n_agents=2, mac="aloha")
    for carry, estimator in ((0.0, "symmetrized"), (0.3, "plain")):
        result = evaluate(ShapedThreshold(math.log(0.7), carry=carry), config, n_copies=8, max_steps=400,
                          target_rel_stderr=0.5, warmup_steps=100, seed=3)
        assert result.estimator == estimator
