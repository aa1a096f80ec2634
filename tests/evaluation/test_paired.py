"""Paired comparisons on common random numbers (cnet_env.evaluation.paired) and where they are reported
(cnet_env.experiments.references.pair_with_references, training.evaluate --compare, training.plane)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnet_env.evaluation import evaluate_on_grid
from cnet_env.evaluation.paired import Contender, common_window, evaluate_paired, paired_difference
from cnet_env.experiments import references
from cnet_env.policies import EventTriggered
from cnet_env.sim.config import ConsensusConfig

CONFIG = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.01)
#: a fixed window (warm-up time, measured time): every run below measures exactly these steps
WINDOW = (2.0, 20.0)


def _et(name: str, delta: float, variance_reduction: str = "auto") -> Contender:
    return Contender(name, lambda: EventTriggered(delta), CONFIG, variance_reduction=variance_reduction)


def test_a_policy_against_itself_differs_by_exactly_zero():
    """The same rule on the same copies' noise makes the same decisions: every per-copy difference is 0."""
    results, differences = evaluate_paired([_et("a", 0.5), _et("b", 0.5)], n_copies=16, seed=4, window=WINDOW)
    assert np.array_equal(results["a"].copy_costs, results["b"].copy_costs)
    paired = differences["b"]
    assert paired.difference == 0.0 and paired.stderr == 0.0
    assert paired.unpaired_stderr == pytest.approx(math.sqrt(2) * results["a"].stderr, rel=1e-12)
    assert math.isnan(paired.z)  # 0/0: no difference, no spread


@pytest.mark.parametrize("variance_reduction", ["plain", "symmetrized+controls"])
def test_paired_difference_is_the_difference_of_the_reported_costs(variance_reduction):
    """Each copy's cost is what the estimator averages, so the mean of the per-copy differences is the difference
    of the two reported costs (to rounding: a mean of differences against a difference of means), and both runs
    measure the window asked, on the same copies."""
    results, differences = evaluate_paired([_et("a", 0.45, variance_reduction), _et("b", 0.55, variance_reduction)],
                                           n_copies=32, seed=5, window=WINDOW)
    a, b = results["a"], results["b"]
    assert a.estimator == b.estimator == variance_reduction
    assert (a.warmup_steps, a.steps) == (b.warmup_steps, b.steps) == (200, 2000)
    for result in (a, b):
        assert result.copy_costs is not None and result.copy_costs.shape == (32,)
        assert result.copy_costs.mean() == pytest.approx(result.normalized_cost, rel=4e-16, abs=0)
        assert result.copy_costs.std(ddof=1) / math.sqrt(32) == pytest.approx(result.stderr, rel=1e-14)
    paired = differences["b"]
    assert paired.difference == pytest.approx(b.normalized_cost - a.normalized_cost,
                                              abs=8 * np.spacing(max(a.normalized_cost, b.normalized_cost)))
    per_copy = b.copy_costs - a.copy_costs
    assert paired.stderr == pytest.approx(per_copy.std(ddof=1) / math.sqrt(32), rel=1e-14)
    assert paired.z == pytest.approx(paired.difference / paired.stderr, rel=1e-14)
    assert paired.n_copies == 32 and "copy_costs" not in a.as_dict()


def test_paired_stderr_is_smaller_for_rules_that_share_the_noise():
    """Two close thresholds on the same copies (plain averages): a copy whose noise happens to run wide costs both
    more, so their per-copy costs are correlated (ρ ≈ 0.66 here; the rules' decisions part after a first
    difference, and a collision then sends the copies' paths apart, so not 1) and the spread of the differences is
    smaller than the unpaired error: se_paired² = se_a² + se_b² − 2ρ·se_a·se_b. The same two on independent seeds
    share nothing: their paired figure is the unpaired one up to noise. Bounds: the sample correlation of 64 pairs
    has a standard deviation of about (1 − ρ²)/8 ≤ 1/8, and every bound below is 3.5 or more of those away."""
    _, common = evaluate_paired([_et("a", 0.7, "plain"), _et("b", 0.72, "plain")], n_copies=64, seed=6,
                                window=WINDOW)
    paired = common["b"]
    assert paired.correlation > 0.4
    assert paired.stderr < 0.8 * paired.unpaired_stderr
    apart = paired_difference(*(evaluate_on_grid(EventTriggered(delta), CONFIG, n_copies=64, seed=seed,
                                                 warmup_steps=200, min_steps=2000, max_steps=2000,
                                                 variance_reduction="plain")
                                for delta, seed in ((0.7, 6), (0.72, 7))))
    assert abs(apart.correlation) < 0.5
    assert apart.stderr > 0.7 * apart.unpaired_stderr


@pytest.mark.slow  # statistical: 24 paired runs
def test_paired_stderr_matches_the_spread_over_seeds():
    """The paired standard error is an honest error bar: over 24 independent seeds the paired differences of two
    rules scatter by what their standard errors say. With 24 seeds the sample standard deviation is within ±15 %
    of the truth (one standard deviation, (2·23)^-1/2), so its ratio to the mean paired standard error (itself
    averaged over the seeds, much tighter) lies in [0.55, 1.6] with |z| < 4 either side."""
    figures = [evaluate_paired([_et("a", 0.45), _et("b", 0.5)], n_copies=16, seed=seed, window=(1.0, 5.0))[1]["b"]
               for seed in range(100, 124)]
    spread = float(np.std([f.difference for f in figures], ddof=1))
    stated = float(np.mean([f.stderr for f in figures]))
    assert 0.55 < spread / stated < 1.6


def test_common_window_takes_the_longest_warmup_and_measurement_in_time():
    assert common_window([(0.01, 1000, 5000), (0.02, 100, 4000)]) == (10.0, 80.0)
    # a first pass to the error target, then every contender on the longest window of that pass
    results, _ = evaluate_paired([_et("a", 0.45), _et("b", 0.6)], n_copies=8, seed=2, target_rel_stderr=0.05,
                                 max_steps=4000)
    assert len({(r.warmup_steps, r.steps) for r in results.values()}) == 1


def test_bad_input_is_refused_before_any_run():
    with pytest.raises(ValueError, match="at least one contender"):
        evaluate_paired([])
    with pytest.raises(ValueError, match="names must differ"):
        evaluate_paired([_et("a", 0.5), _et("a", 0.6)])
    with pytest.raises(ValueError, match="window"):
        evaluate_paired([_et("a", 0.5)], window=(1.0, 0.0))
    result = evaluate_on_grid(EventTriggered(0.5), CONFIG, n_copies=4, seed=0, max_steps=100)
    other = evaluate_on_grid(EventTriggered(0.5), CONFIG, n_copies=6, seed=0, max_steps=100)
    with pytest.raises(ValueError, match="same copies"):
        paired_difference(result, other)


@pytest.mark.slow  # end to end: every reference tuned at the load, then paired (the paired figures' arithmetic:
# test_paired_difference_is_the_difference_of_the_reported_costs; --compare's paired z: the last test)
def test_references_are_paired_with_the_learned_rule():
    """pair_with_references scores the learned rule and each chosen reference on one window and seed, and each
    reference's record gains the paired figures, consistent with its paired run."""
    quick = references.EvalOptions(n_copies=16, rel_stderr=0.05, seed=3, max_steps=4000, progress=False)
    learned = _et("learned", 0.5)
    mine = evaluate_on_grid(learned.make_policy(), CONFIG, n_copies=16, seed=3, target_rel_stderr=0.05,
                            max_steps=4000)
    refs = references.references_at_load(CONFIG, mine.load, paired_with=(learned, (mine.warmup_steps, mine.steps)),
                                         options=quick)
    for name, record in refs.items():
        assert record is not None, name
        assert record["paired_unmoved_difference"] == pytest.approx(
            record["paired_cost"] - record["paired_learned_cost"], abs=1e-14), name
        assert record["z_paired"] == pytest.approx(record["paired_difference"] / record["paired_stderr"]), name
        assert record["paired_measure_time"] >= mine.steps * CONFIG.dt
    # every reference but TT (whose slot fixes its load) moved to the learned load along its own slope
    for name, record in refs.items():
        assert record is not None
        slope = record["paired_load_slope"]
        if name == "tt_tdma":
            assert slope is None and record["paired_difference"] == record["paired_unmoved_difference"]
            continue
        assert slope is not None and math.isfinite(slope), name
        moved = record["paired_unmoved_difference"] - slope * (record["paired_load"] - record["paired_learned_load"])
        assert record["paired_difference"] == pytest.approx(moved, rel=1e-9, abs=1e-12), name
    # one learned run on one window, shared by every reference
    assert len({(r["paired_learned_cost"], r["paired_warmup_time"], r["paired_measure_time"])
                for r in refs.values() if r is not None}) == 1
    point = references.reference_point(CONFIG, "et_cs", refs["et_cs"])
    assert point.params["backoff"] == pytest.approx(refs["et_cs"]["backoff"])
    with pytest.raises(ValueError, match="et_cs"):
        references.reference_point(CONFIG, "nope", refs["et_cs"])


def test_compare_prints_the_paired_z():
    """training.evaluate --compare's text output: each reference's unpaired z and, where its record has it, the
    paired difference and z (the records here stand for what compare_at_load returns)."""
    from training.evaluate import format_references

    learned = {"normalized_cost": 1.50, "stderr": 0.005}
    refs = {"et_cs": {"normalized_cost": 1.52, "stderr": 0.005, "load": 0.6, "backoff": 0.02,
                      "paired_difference": 0.021, "paired_stderr": 0.003, "z_paired": 7.0},
            "centralized": None}
    text = format_references(refs, learned)
    assert f"z {0.02 / math.hypot(0.005, 0.005):+.2f}" in text
    assert "paired: reference − learned +0.0210 ± 0.0030  z +7.00" in text
    assert "centralized  n/a" in text


def test_match_load_finds_the_parameter_of_a_load():
    """match_load's secant on a load that is a power of the parameter (exactly: no noise) reaches the target within
    its tolerance in a few runs, whichever the sign of the dependence, and keeps the closest run where a parameter
    is refused."""
    calls: list[float] = []

    def run_at(parameter: float, power: float = 1.7) -> float:
        calls.append(parameter)
        return 0.3 * parameter ** power

    result, parameter, matched = references.match_load(run_at, lambda load: load, 0.45, 1.0, rtol=1e-3)
    assert matched and abs(result / 0.45 - 1) < 1e-3 and len(calls) <= 4
    assert parameter == pytest.approx((0.45 / 0.3) ** (1 / 1.7), rel=1e-3)
    _, _, matched = references.match_load(lambda p: 2.0 / p, lambda load: load, 0.5, 1.0, exponent=-1.0,
                                          rtol=1e-9)
    assert matched  # 1/p is its own first guess: exact in one step

    def saturating(parameter: float) -> float:
        if parameter > 1.2:
            raise ValueError("cannot send more")
        return 0.5 * parameter

    result, parameter, matched = references.match_load(saturating, lambda load: load, 0.9, 1.0)
    assert (result, parameter, matched) == (0.5, 1.0, False)
    with pytest.raises(ValueError, match="cannot send more"):
        references.match_load(saturating, lambda load: load, 0.9, 2.0)


def test_match_load_stops_within_an_absolute_tolerance():
    """``atol`` (the search's calibration of a rule asks for |load - L| <= tolerance): the first run within it
    ends the search; a load that does not move never gets there and is reported as not matched."""
    calls: list[float] = []

    def run_at(parameter: float) -> float:  # load ∝ Δ^-2, the calibration's first guess: exact in one step
        calls.append(parameter)
        return 0.3 * parameter ** -2.0

    result, parameter, matched = references.match_load(run_at, lambda load: load, 0.5, 1.0, iterations=8,
                                                       exponent=-2.0, atol=1e-9)
    assert matched and abs(result - 0.5) <= 1e-9 and len(calls) == 2
    result, _, matched = references.match_load(run_at, lambda load: load, 0.31, 1.0, exponent=-2.0, atol=0.02)
    assert matched and result == 0.3 and len(calls) == 3  # within 0.02 at the start: no step (rtol would take one)
    _, _, matched = references.match_load(lambda p: 0.3, lambda load: load, 0.5, 1.0, atol=0.01)
    assert not matched


def test_a_rule_moved_to_the_load_of_its_own_family_differs_by_noise_only():
    """ET(0.51) against ET(0.5) on common noise: at their own loads (0.634 against 0.657) the two differ by about
    15 paired standard errors; moved along the family's slope to ET(0.5)'s load (the slope from ET at 0.51 × (1 ±
    0.05), as pair_with_references measures it) they are one rule at one load, and what is left is noise and the
    curvature the linear move ignores (< 1 % of the raw difference here): |z| < 4. Seeds 1-3 gave moved z
    -0.2, -0.6, -1.5 and raw z -17, -14, -16."""
    contenders = [_et("a", 0.5), _et("b", 0.51), _et("low", 0.51 * 0.95), _et("high", 0.51 * 1.05)]
    results, _ = evaluate_paired(contenders, n_copies=64, seed=1, window=(2.0, 40.0))
    low, high = results["low"], results["high"]
    slope = (high.normalized_cost - low.normalized_cost) / (high.load - low.load)
    raw = paired_difference(results["a"], results["b"])
    moved = paired_difference(results["a"], results["b"], slope)
    assert abs(raw.z) > 10
    assert abs(moved.z) < 4
    # copy by copy: the other run's cost moved by the slope times the copies' load gap
    b, a = results["b"], results["a"]
    per_copy = b.copy_costs - slope * (b.copy_loads - a.copy_loads) - a.copy_costs
    assert moved.difference == pytest.approx(per_copy.mean(), rel=1e-12)
    assert b.copy_loads.mean() == pytest.approx(b.load, rel=1e-12)
    with pytest.raises(ValueError, match="load_slope must be finite"):
        paired_difference(a, b, math.nan)
