"""The evaluators' limits (issue 22, items 3 and 10): the event-by-event drain is bounded in memory and time and
ends with an error naming what to change; the inputs that were a ZeroDivisionError or an OverflowError are clear
errors (or numbers); ``max_steps`` caps an event-by-event run's simulated time exactly; a grid run of a policy
that never sends stops early, with a warning."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from baselines import evaluate as evaluate_cli
from cnet_env import theory
from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import evaluate, evaluate_on_grid, quiet_window
from cnet_env.evaluation.protocol import GapLaw
from cnet_env.experiments import sweeps
from cnet_env.policies import EventTriggered, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig

Z_TOL = 4.5


class _Recording:
    """A gap law that records the shape of every draw (to check the drain's memory bound)."""

    def __init__(self, law: GapLaw) -> None:
        self.law = law
        self.shapes: list[tuple[int, ...]] = []

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.shapes.append(shape)
        return self.law.draw(rng, shape, n_agents)

    def mean_gap(self, n_agents: int) -> float:
        return self.law.mean_gap(n_agents)


# ---------------------------------------------------------------------------------------------------------------
# the drain: memory, time, and what it says
# ---------------------------------------------------------------------------------------------------------------
def test_drain_draws_at_most_drain_elements_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random sending on bernoulli with p = 0.99: a piece waits ~100 gaps for its delivery, the slowest of 64 copies
    ~400, which the doubling drain (all copies) used to draw as 64 × 512 at once. With DRAIN_ELEMENTS = 4096 no
    draw after the measured ones exceeds 64 × 64 (the floor of 64 gaps per waiting copy), and every piece is
    still followed to its delivery (the run returns)."""
    monkeypatch.setattr(ct, "DRAIN_ELEMENTS", 4096)
    law = _Recording(ct.PoissonStarts(0.5))
    run = ct.simulate(law, 2, 1.0, "bernoulli", loss_prob=0.99, n_copies=64, rng=np.random.default_rng(5),
                      chunk_gaps=64, min_gaps=512, target_rel_stderr=1.0)
    assert run.gaps == 512
    drained = law.shapes[1 + 512 // 64:]  # after the table warm-up draw and the 8 measured chunks
    assert drained and max(rows * m for rows, m in drained) <= 4096
    assert any(rows < 64 for rows, _ in drained)  # the later rounds only draw for the copies still waiting


def test_the_bounded_drain_gives_the_exact_cost(monkeypatch: pytest.MonkeyPatch) -> None:
    """The drain of the copies still waiting only (forced from its first round by a small DRAIN_ELEMENTS) keeps
    the estimate right: Poisson starts at total rate ρ = 1 on bernoulli with p = 0.9 cost exactly
    J̃ = 1/ρ + p/((1 − p)ρ) + 1 = 11 (Lemma 2 with exponential gaps, as tests/evaluation/test_event_driven.py).
    Checked at a 1 % relative standard error within 4.5 standard errors (seeded)."""
    monkeypatch.setattr(ct, "DRAIN_ELEMENTS", 256)
    run = ct.simulate(ct.PoissonStarts(0.5), 2, 1.0, "bernoulli", loss_prob=0.9, n_copies=64,
                      rng=np.random.default_rng(2), target_rel_stderr=0.01)
    assert run.target_reached
    assert abs(run.normalized_cost - 11.0) <= Z_TOL * run.stderr


def test_drain_stops_at_its_time_budget_naming_what_to_change() -> None:
    """A drain that would take longer than drain_seconds (here 0: any drain at all) stops with a
    DrainBudgetError naming the load, the copies and the budget."""
    with pytest.raises(ct.DrainBudgetError, match=r"drain_seconds=0.*rho.*n_copies") as caught:
        ct.simulate(ct.PoissonStarts(0.5), 2, 1.0, "bernoulli", loss_prob=0.999, n_copies=64,
                    rng=np.random.default_rng(0), target_rel_stderr=0.5, drain_seconds=0.0)
    assert isinstance(caught.value, RuntimeError)
    with pytest.raises(ValueError, match="drain_seconds must be >= 0, got -1.0"):
        ct.simulate(ct.PoissonStarts(0.5), 2, 1.0, "ideal", rng=np.random.default_rng(0), drain_seconds=-1.0)


def test_a_hopeless_drain_is_told_during_the_measured_gaps() -> None:
    """ET on pure ALOHA at ρ = 5, N = 2 delivers 1.3e-6 of its packets: following 512 copies' pieces takes ~4e8
    gaps. The delivered fraction measured in the first chunks already says so (at a 5σ bound), so the run stops
    before its drain (the message has no "of drain"), where it used to run to max_time and then drain without
    end (240 s and 8.5 GB, still growing, for the command line's 4096 copies)."""
    law = ct.ThresholdExit(et_delta_for_load(5.0, 2, 1.0))
    with pytest.raises(ct.DrainBudgetError, match=r"at load 5 \(N=2\)") as caught:
        ct.simulate(law, 2, 1.0, "aloha", n_copies=512, rng=np.random.default_rng(0), max_time=1e4,
                    target_rel_stderr=1e-6, drain_seconds=1.0)
    assert "of drain" not in str(caught.value) and "still waiting" not in str(caught.value)


def test_command_line_at_a_load_that_almost_never_delivers_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    """``--policy et --mac aloha --n-agents 2 --rho 50`` (a ZeroDivisionError in the step-grid diagnostic, then
    an endless drain): one error line with the flags to change and the exact cost, no traceback."""
    with pytest.raises(SystemExit) as caught:
        evaluate_cli.main(["--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "50", "--json",
                           "--no-progress"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--rho, --n-copies" in err and "theory_exact" in err
    assert err.startswith("python -m baselines.evaluate: error: continuous-time ThresholdExit on aloha at load 50")



def test_a_grid_of_loads_reports_a_point_too_rare_to_simulate_once(capsys: pytest.CaptureFixture[str]) -> None:
    """In a grid of loads the same point is refused without retries (it would fail the same way on each: before,
    the backend retried it and printed every worker's traceback, exit 1); the other loads are answered, the
    refusal is one error line and the status is 2."""
    status = evaluate_cli.main(["--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5", "50",
                                "--json", "--no-progress", "--workers", "1"])
    out, err = capsys.readouterr()
    assert status == 2
    records = json.loads(out)
    assert [record["rho"] for record in records] == [0.5] and records[0]["point_index"] == 0
    assert "Traceback" not in err and "retrying" not in err
    assert err.count("python -m baselines.evaluate: error: rho=50: continuous-time ThresholdExit") == 1

# ---------------------------------------------------------------------------------------------------------------
# ZeroDivisionError, OverflowError, and a loss_prob nobody gave
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n_agents", "rho"), [(2, 50.0), (200, 5.0), (200, 50.0)])
def test_a_step_grid_that_loses_every_packet_costs_infinity(n_agents: int, rho: float) -> None:
    """Lemma 3 on the step grid rounds to p = 1 at these loads: the diagnostic theory_discrete is infinite (was a
    ZeroDivisionError in build_point)."""
    point = sweeps.build_point("et", "aloha", n_agents, rho)
    assert point.p_discrete == 1.0
    assert point.theory_discrete == math.inf
    assert sweeps.et_discrete_cost_normalized(2, 1.0, 0.01, 1.0, 1.0) == math.inf


@pytest.mark.parametrize("tau", [1e-300, 1e300, 1e-31, 2e30, math.inf, math.nan])
def test_tau_outside_its_range_is_refused(tau: float, capsys: pytest.CaptureFixture[str]) -> None:
    """τ = 1e-300 was a ZeroDivisionError (τ·E[T] underflows), τ = 1e300 an OverflowError (Δ⁴): refused, naming
    tau and the range (continuous.TAU_RANGE), by build_point, the simulation and the command line."""
    with pytest.raises(ValueError, match=r"^tau must be (in \[1e-30, 1e\+30\]|finite), got"):
        sweeps.build_point("et", "aloha", 2, 0.5, tau=tau)
    with pytest.raises(ValueError, match=r"^tau must be (in \[1e-30, 1e\+30\]|finite), got"):
        ct.simulate(ct.PoissonStarts(1.0), 2, tau, "ideal", rng=np.random.default_rng(0))
    if math.isfinite(tau):
        with pytest.raises(SystemExit) as caught:
            evaluate_cli.main(["--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5", "--tau",
                               repr(tau), "--no-progress"])
        assert caught.value.code == 2
        err = capsys.readouterr().err
        assert "error: tau must be in [1e-30, 1e+30], got" in err and "Traceback" not in err


def test_the_ends_of_the_tau_range_give_the_same_normalised_cost() -> None:
    """Brownian scaling: τ = 1e±30 with Δ·√τ draws the same uniforms as τ = 1 with Δ, so the normalised cost and
    its standard error are the same up to rounding (checked to 1e-10 relative: Δ·√τ is rounded, and the sums
    differ in their last bits). The range is usable to its ends."""
    values, stderrs = [], []
    delta = et_delta_for_load(0.5, 3, 1.0)
    for tau in (1.0, 1e-30, 1e30):
        run = ct.simulate(ct.ThresholdExit(delta * math.sqrt(tau)), 3, tau, "aloha", n_copies=16,
                          rng=np.random.default_rng(4), target_rel_stderr=0.05)
        values.append(run.normalized_cost)
        stderrs.append(run.stderr)
    np.testing.assert_allclose(values, values[0], rtol=1e-10)
    np.testing.assert_allclose(stderrs, stderrs[0], rtol=1e-10)


def test_threshold_whose_fourth_power_overflows_is_refused() -> None:
    with pytest.raises(ValueError, match=r"delta must be a number in \(0, 1e75\]"):
        ct.ThresholdExit(1e150)
    with pytest.raises(ValueError, match="rate must be a finite number > 0"):
        ct.PoissonStarts(math.inf)


def test_bernoulli_at_a_load_whose_default_p_is_one_names_rho() -> None:
    """On bernoulli the default p is p_PA(ρ), 1 to double precision at ρ = 50, N = 2: the error names rho (it
    said "loss_prob must be in [0, 1), got 1.0", a loss_prob the user never gave); a given loss_prob works."""
    with pytest.raises(ValueError, match=r"rho=50.0 is too high for bernoulli with N=2") as caught:
        sweeps.build_point("et", "bernoulli", 2, 50.0)
    assert "got 1.0" not in str(caught.value)
    assert sweeps.build_point("et", "bernoulli", 2, 50.0, loss_prob=0.5).config.loss_prob == 0.5


# ---------------------------------------------------------------------------------------------------------------
# max_steps in event mode
# ---------------------------------------------------------------------------------------------------------------
def test_max_steps_caps_the_event_by_event_time_exactly() -> None:
    """ET on ALOHA at ρ = 0.2, N = 2 (mean gap 5), dt = 0.05, max_steps = 1660: 83 time units per copy asked; a
    whole chunk of 64 gaps (~320) used to run. Now each copy stops with the gap in progress at 83, so the mean
    simulated time exceeds 83 by the mean remainder of that gap (below one mean gap, 5: asserted < 10), and the
    estimate stays unbiased: the exact cost within 4.5 standard errors (stopping at the last gap that *ends* by
    83 instead came out 3.5 % high here, z = 9)."""
    config = ConsensusConfig(n_agents=2, mac="aloha", tau=1.0, dt=0.05)
    policy = EventTriggered(et_delta_for_load(0.2, 2, 1.0))
    with pytest.warns(RuntimeWarning, match="was not reached within max_steps"):
        result = evaluate(policy, config, n_copies=4096, max_steps=1660, target_rel_stderr=1e-4)
    assert 83.0 <= result.sim_time < 83.0 + 10.0
    assert 16 <= result.events <= 19
    exact = theory.et_aloha_cost_exact(0.2, 2)
    assert abs(result.normalized_cost - exact) <= Z_TOL * result.stderr


def test_each_copy_measures_the_gaps_that_start_before_max_time() -> None:
    """process_chunk with a max_time: per copy, exactly the gaps that start before max_time are measured (time,
    cost of their pieces, packets), the rest of the chunk and later chunks only resolve waiting pieces; checked
    against a direct loop over the same gaps (to 1e-12 relative: the sums run in another order)."""
    rng = np.random.default_rng(3)
    r, m, tau, max_time = 4, 300, 0.3, 50.0
    gaps = rng.exponential(0.4, (r, m))
    piece, quartic = rng.random((r, m)), rng.random((r, m))
    long = gaps >= tau
    delivered = np.concatenate([np.ones((r, 1), bool), long[:, :-1]], axis=1) & long
    starts = np.concatenate([np.zeros((r, 1)), np.cumsum(gaps, axis=1)], axis=1)
    state = ct.CopySums(r, max_time)
    for lo, hi in ((0, 40), (40, 100), (100, 200), (200, m)):
        ct.process_chunk(state, gaps[:, lo:hi], piece[:, lo:hi], quartic[:, lo:hi], None, tau, "aloha", True)
    assert state.closed.all() and not state.waiting.any()
    for c in range(r):
        count = int(np.searchsorted(starts[c], max_time, side="left"))  # gaps that start before max_time
        assert 0 < count < m and state.measured[c] == count
        assert state.time[c] - gaps[c, count - 1] < max_time <= state.time[c]
        np.testing.assert_allclose(state.time[c], gaps[c, :count].sum(), rtol=1e-12)
        cost = quartic[c, :count].sum()
        for k in range(count):
            j = k + 1 + int(np.argmax(delivered[c, k + 1:]))  # the first delivered start after gap k
            cost += piece[c, k] * (starts[c, j] + tau - starts[c, k + 1])
        np.testing.assert_allclose(state.cost[c], cost, rtol=1e-12)
        assert state.packets[c] == count - 1 and state.lost[c] == (~delivered[c, 1:count]).sum()


# ---------------------------------------------------------------------------------------------------------------
# a policy that never sends, on the grid
# ---------------------------------------------------------------------------------------------------------------
class _Silent:
    """A learned policy that learnt never to send."""

    def reset(self, config: ConsensusConfig, n_copies: int, seed: object = None) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(obs.shape[:2], dtype=bool)


def test_a_grid_run_of_a_policy_that_never_sends_stops_early() -> None:
    """512 copies, max_steps = 10⁵: no start in quiet_window = ⌈30·10⁵/512⌉ = 5860 steps (then at the next block
    end, 6000 steps) stops the run with a warning; it used to run all 10⁵ steps."""
    config = ConsensusConfig(n_agents=2, mac="ideal", tau=0.1, dt=0.1)
    assert quiet_window(512, 100_000) == 5860
    with pytest.warns(RuntimeWarning, match=r"no copy started a transmission in the last 6000 steps"):
        result = evaluate_on_grid(_Silent(), config, n_copies=512, max_steps=100_000)
    assert result.steps == 6000 and result.load == 0.0


def test_the_quiet_window_is_never_longer_than_the_run() -> None:
    assert quiet_window(8, 200) == 200
    assert quiet_window(4096, 10**6) == 7325
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # a policy that sends is never stopped by it
        evaluate_on_grid(EventTriggered(1.0), ConsensusConfig(n_agents=2, mac="ideal", tau=0.1, dt=0.05),
                         n_copies=16, max_steps=2000, target_rel_stderr=1.0)
