"""The variance-reduced cost estimators (:mod:`cnet_env.evaluation.estimators`): exact bookkeeping, no bias, honest
errors.

* Bookkeeping, exactly: the disagreement ``x − x̄·1`` is the sum of the per-agent noise pieces since the start of
  the last delivered packet (recomputed here from the recorded pieces, on every channel), so the backlog and the
  symmetrised step cost follow from them to rounding.
* No bias, statistically (|z| < 4.5, as elsewhere in the suite): on the same runs the plain and the symmetrised
  per-copy averages differ by zero on average; every renewal control has mean zero when its plug-in mean comes
  from an independent run; the reduced estimates match the exact values (Theorem 3 for TT/TDMA, the exact
  step-grid value of Theorem 4's structure for ET/Bernoulli) to their much smaller standard errors.
* Honest errors: across independent seeds the spread of the reduced estimate matches the standard error it
  reports, and the reduction is real (the reported error is several times below the plain one at high load).
* Preconditions: the baselines' decisions do not change when the noise signs are flipped (what makes the
  symmetrisation exact), and an estimator a policy or channel does not allow is refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnet_env import evaluation
from cnet_env.evaluation import choose_estimator
from cnet_env.evaluation.estimators import CostEstimator, SymmetrizedRecorder, contract_of
from cnet_env.evaluation.protocol import PLAIN_CONTRACT, EstimatorContract
from cnet_env.experiments import sweeps
from cnet_env.experiments.sweeps import run_schedule
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, RandomTrigger, TimeTriggered
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_E, OBS_E_STEP_START, ConsensusCore
from cnet_env.sim.streams import seed_sequence

Z_GATE = 4.5


# The estimators average one run on one grid: these tests pin the grid system (its exact step-grid values).
def build_point(*args, **kwargs):
    return sweeps.build_point(*args, grid=True, **kwargs)


def evaluate(*args, **kwargs):
    return evaluation.evaluate(*args, grid=True, **kwargs)


def records(core: ConsensusCore):
    """The last step's records of the core's SymmetrizedRecorder."""
    return core.recorders[0].last


def run_core(policy, config: ConsensusConfig, n_copies: int, n_steps: int, seed: int, record=None):
    """Step a core with a SymmetrizedRecorder under ``policy``; ``record(core, result, e_before)`` is called after
    each step."""
    core = ConsensusCore(config, n_copies, recorders=[SymmetrizedRecorder()])
    sim_seed, policy_seed = seed_sequence(seed).spawn(2)
    obs = core.reset(seed=sim_seed)
    policy.reset(config, n_copies, policy_seed)
    for _ in range(n_steps):
        e_before = core.e.copy()
        result = core.step(policy.act(obs))
        obs = core.observe()
        if record is not None:
            record(core, result, e_before)
    return core


# ------------------------------------------------------------------------------------------------------------
# exact bookkeeping
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mac", ["aloha", "bernoulli", "ideal", "tdma", "slotted_aloha"])
def test_disagreement_is_the_sum_of_pieces_since_the_last_delivered_start(mac: str) -> None:
    """Recompute, from the pieces recorded at every start, the disagreement and the backlog at every step."""
    kwargs = {"loss_prob": 0.3} if mac == "bernoulli" else {}
    if mac == "tdma":
        kwargs["slot"] = 0.4
    config = ConsensusConfig(n_agents=3, mac=mac, tau=0.3, dt=0.1, **kwargs)
    r = 6
    policy = TimeTriggered() if mac == "tdma" else RandomTrigger(rate=1.5)
    pieces: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(r)]  # (start step, piece vector)
    base = [0] * r  # start step of the last delivered packet
    checked = {"arrivals": 0, "pieces": 0}

    def record(core: ConsensusCore, result, e_before: np.ndarray) -> None:
        k = core.step_count - 1
        for c in range(r):
            if result.starts[c]:
                pieces[c].append((k, e_before[c].copy()))
                assert records(core).start_gap[c] == k - (pieces[c][-2][0] if len(pieces[c]) > 1 else 0)
                np.testing.assert_allclose(records(core).start_piece[c], e_before[c] @ e_before[c], rtol=1e-12)
            if result.delivered[c].any():
                base[c] = k + 1 - config.tau_steps
                checked["arrivals"] += 1
            since = [p for s, p in pieces[c] if s > base[c]]  # pieces completed after the base start
            checked["pieces"] += len(since)
            disagreement = sum(since, np.zeros(3)) + core.e[c]
            centred = core.x[c] - core.x[c].mean()
            np.testing.assert_allclose(centred, disagreement - disagreement.mean(), atol=1e-10)
            backlog = sum(float(p @ p) for p in since)
            np.testing.assert_allclose(core.recorders[0].backlog[c], backlog, rtol=1e-10, atol=1e-12)

    run_core(policy, config, r, 300, seed=3, record=record)
    assert checked["arrivals"] > 50 and checked["pieces"] > 100  # the checks were not vacuous


def test_symmetrized_step_cost_formula() -> None:
    """cost_symmetrized = (N − 1)·(dt·B + Σᵢ [dt/3·(aᵢ² + aᵢbᵢ + bᵢ²) + dt²/6]) with a, b the step's e ends."""
    config = ConsensusConfig(n_agents=4, mac="aloha", tau=0.2, dt=0.05)
    checked = []

    def record(core: ConsensusCore, result, e_before: np.ndarray) -> None:
        a, b, dt = core.e_step_start, core.e, config.dt
        # the backlog during the step is the one before this step's arrivals
        backlog = np.where(result.starts > 0, records(core).start_backlog, record.previous)
        expected = 3 * (dt * backlog + (dt / 3 * (a * a + a * b + b * b)).sum(axis=1) + 4 * dt * dt / 6)
        np.testing.assert_allclose(records(core).cost_symmetrized, expected, rtol=1e-12)
        record.previous = core.recorders[0].backlog.copy()
        checked.append(1)

    record.previous = np.zeros(5)
    run_core(RandomTrigger(rate=2.0), config, 5, 200, seed=1, record=record)
    assert len(checked) == 200


def test_symmetrized_core_changes_no_physics() -> None:
    """The symmetrised core draws nothing extra: same seed, same trajectory and plain cost, bit for bit."""
    point = build_point("et", "aloha", 3, 0.5, steps_per_event=20)
    runs = [
        evaluate(point.make_policy(), point.config, n_copies=16, seed=4, chunk_steps=50, warmup_steps=50,
                 max_steps=1000, target_rel_stderr=1e-9, variance_reduction=vr)
        for vr in ("plain", "symmetrized")
    ]
    assert runs[0].normalized_cost == runs[1].normalized_cost_plain
    assert runs[0].load == runs[1].load and runs[0].loss_rate == runs[1].loss_rate
    assert runs[1].estimator == "symmetrized" and runs[1].normalized_cost != runs[1].normalized_cost_plain


# ------------------------------------------------------------------------------------------------------------
# no bias
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("policy", "mac", "n_agents", "rho"),
    # ET on bernoulli checks the identity fast; the other three are slow
    [pytest.param("et", "aloha", 2, 0.6, marks=pytest.mark.slow), ("et", "bernoulli", 3, 0.8),
     pytest.param("tt", "tdma", 3, 0.5, marks=pytest.mark.slow),
     pytest.param("et_cs", "aloha", 2, 0.5, marks=pytest.mark.slow)],
)
def test_symmetrized_and_plain_agree_on_the_same_runs(policy: str, mac: str, n_agents: int, rho: float) -> None:
    """Per copy, plain − symmetrised time averages have mean zero (a paired z-test: both see the same paths)."""
    point = build_point(policy, mac, n_agents, rho, steps_per_event=25)
    warmup, _ = run_schedule(point)
    r, steps = 1024, 12000
    plain, sym = np.zeros(r), np.zeros(r)

    def record(core, result, e_before):
        if core.step_count > warmup:
            plain[:] += result.cost
            sym[:] += records(core).cost_symmetrized

    run_core(point.make_policy(), point.config, r, warmup + steps, seed=11, record=record)
    diff = (plain - sym) / plain.mean()
    z = diff.mean() / (diff.std(ddof=1) / math.sqrt(r))
    assert abs(z) < Z_GATE
    # not vacuous: the two differ copy by copy, and a 3 % bias would show (the exact-value tests below gate
    # the symmetrised estimate far tighter, on TDMA, Bernoulli and ideal channels)
    assert diff.std(ddof=1) > 0 and diff.std(ddof=1) / math.sqrt(r) < 0.0065


def measured_controls(point, n_copies: int, n_chunks: int, seed: int):
    """Run ``point`` through a CostEstimator with controls; return it (drained and finished)."""
    warmup, chunk = run_schedule(point)
    core = ConsensusCore(point.config, n_copies, recorders=[SymmetrizedRecorder()])
    policy = point.make_policy()
    a, b = seed_sequence(seed).spawn(2)
    obs = core.reset(seed=a)
    policy.reset(point.config, n_copies, b)
    est = CostEstimator(core, "symmetrized+controls", 1.0, policy.gap_survival(point.config))
    for _ in range(warmup):
        est.warmup_step(core.step(policy.act(obs)))
        obs = core.observe()
    for _ in range(n_chunks):
        for _ in range(chunk):
            est.step(core.step(policy.act(obs)))
            obs = core.observe()
        est.end_block()
    while est.draining:
        est.drain_step(core.step(policy.act(obs)))
        obs = core.observe()
    est.finish()
    return est


@pytest.mark.parametrize(
    ("policy", "mac", "n_agents", "rho"),
    [("et", "aloha", 2, 0.8), ("et", "bernoulli", 3, 0.8), ("et", "ideal", 6, 0.9), ("random", "aloha", 3, 0.5)],
)
def test_exact_interval_means_match_the_simulated_intervals(policy, mac, n_agents, rho) -> None:
    """The exact E[length], P(length >= τ), E[piece] = N·E[length] and E[length·1[length >= τ]] from the
    policy's gap law agree with the intervals the simulator produced (per-copy ratio estimates, z-gated)."""
    point = build_point(policy, mac, n_agents, rho, steps_per_event=25)
    ctl = measured_controls(point, 256, 12, seed=5).controls
    assert ctl.count > 256 * 30
    exact = ctl.exact_means
    n_mean = ctl.count_copy.mean()
    per_copy = (ctl.phi_copy[:, :4] - np.outer(ctl.count_copy, exact)) / n_mean  # mean 0 if exact is right
    z = per_copy.mean(axis=0) / (per_copy.std(axis=0, ddof=1) / math.sqrt(per_copy.shape[0]))
    assert np.abs(z).max() < Z_GATE, (z, exact, ctl.phi_copy[:, :4].sum(0) / ctl.count)
    assert 0.05 < exact[1] < 0.95  # both kinds of interval occur: the P(length >= τ) check is not vacuous


@pytest.mark.parametrize(("mac", "n_agents", "rho"), [("aloha", 2, 0.8), ("bernoulli", 3, 0.8)])
def test_renewal_controls_have_mean_zero(mac: str, n_agents: int, rho: float) -> None:
    """Each control Σ g·(φ − E φ), with the exact E φ, has mean zero across copies."""
    point = build_point("et", mac, n_agents, rho, steps_per_event=25)
    est = measured_controls(point, 256, 10, seed=2)
    ctl = est.controls
    gphi = sum(blk[3] for blk in est._blocks)
    g = sum(blk[4] for blk in est._blocks)
    values = (gphi - g[:, :, None] * ctl.phi_means()).reshape(256, -1)
    assert ctl.count > 256 * 30 and ctl.n_short > 1000  # many intervals, many short ones: not vacuous
    assert not ctl.estimated_phi().any()  # every mean exact: nothing estimated
    spread = values.std(axis=0, ddof=1)
    live = spread > 0
    assert live.sum() >= 16
    z = values.mean(axis=0)[live] / (spread[live] / math.sqrt(values.shape[0]))
    assert np.abs(z).max() < Z_GATE, z


@pytest.mark.parametrize(
    ("policy", "mac", "n_agents", "rho", "steps"),
    # the two bernoulli cases are slow (the longest runs): TT and ET on the ideal channel are checked fast
    [("tt", "tdma", 6, 0.77, 20000), pytest.param("et", "bernoulli", 2, 0.77, 30000, marks=pytest.mark.slow),
     pytest.param("et", "bernoulli", 6, 0.5, 12000, marks=pytest.mark.slow), ("et", "ideal", 3, 0.6, 8000)],
)
def test_reduced_estimates_match_exact_values(policy: str, mac: str, n_agents: int, rho: float, steps: int) -> None:
    """TT/TDMA against Theorem 3, ET/Bernoulli and ET/ideal against the exact step-grid value of Theorem 4's
    structure, at the reduced estimators' own (small) standard errors."""
    point = build_point(policy, mac, n_agents, rho)
    warmup, chunk = run_schedule(point)
    result = evaluate(point.make_policy(), point.config, n_copies=128, seed=7, chunk_steps=chunk,
                      warmup_steps=warmup, max_steps=steps, min_steps=steps, target_rel_stderr=1e-9)
    exact = point.theory_discrete if point.theory_discrete is not None else point.theory
    assert result.estimator == ("symmetrized" if policy == "tt" else "symmetrized+controls")
    z = (result.normalized_cost - exact) / result.stderr
    assert abs(z) < Z_GATE, (result, exact)
    assert result.stderr < 0.004 * exact  # the gate resolves a 2 % error


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_reduction_is_real_and_its_error_honest() -> None:
    """ET on pure ALOHA at high load, 10 seeds: the reduced estimates spread as much as the errors they report
    (the ratio's 99.9 % range for 10 samples is about 0.45–1.6), those errors are several times below the plain
    ones, and the reduced and plain means agree."""
    point = build_point("et", "aloha", 2, 0.77, steps_per_event=50)
    warmup, chunk = run_schedule(point)
    runs = [
        evaluate(point.make_policy(), point.config, n_copies=128, seed=100 + s, chunk_steps=chunk,
                 warmup_steps=warmup, max_steps=8000, min_steps=8000, target_rel_stderr=1e-9)
        for s in range(10)
    ]
    reduced = np.array([r.normalized_cost for r in runs])
    reported = np.sqrt(np.mean([r.stderr**2 for r in runs]))
    assert all(r.estimator == "symmetrized+controls" for r in runs)
    assert 0.45 < reduced.std(ddof=1) / reported < 1.6
    assert np.median([r.stderr_plain / r.stderr for r in runs]) > 3.0
    plain = np.array([r.normalized_cost_plain for r in runs])
    se_diff = math.sqrt(np.var(plain - reduced, ddof=1) / len(runs))
    assert abs(plain.mean() - reduced.mean()) / se_diff < Z_GATE


def test_short_runs_fall_back_to_symmetrized() -> None:
    """With few intervals per copy the controls are not used (their slopes would be noise)."""
    point = build_point("et", "bernoulli", 3, 0.1, steps_per_event=100)
    result = evaluate(point.make_policy(), point.config, n_copies=64, seed=0, chunk_steps=400, warmup_steps=400,
                      max_steps=400, target_rel_stderr=1e-9)
    assert result.estimator == "symmetrized"


# ------------------------------------------------------------------------------------------------------------
# preconditions
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make",
    [lambda: EventTriggered(0.6), lambda: EventTriggered(0.6, bridge_correction=False),
     lambda: EventTriggeredCarrierSense(0.6), lambda: RandomTrigger(3.0), lambda: TimeTriggered(0.3)],
)
def test_baselines_ignore_the_noise_signs(make) -> None:
    """Same seed, observations with e and noise_at_step_start negated for random agents: the same decisions."""
    config = ConsensusConfig(n_agents=4, mac="aloha", tau=0.1, dt=0.05)
    core = ConsensusCore(config, 64)
    obs = core.reset(seed=2)
    flip_rng = np.random.default_rng(9)
    a, b = make(), make()
    a.reset(config, 64, 5)
    b.reset(config, 64, 5)
    sent = 0
    for _ in range(400):
        flipped = obs.copy()
        signs = np.where(flip_rng.random((64, 4)) < 0.5, -1.0, 1.0).astype(np.float32)
        flipped[:, :, OBS_E] *= signs
        flipped[:, :, OBS_E_STEP_START] *= signs
        actions = a.act(obs)
        np.testing.assert_array_equal(actions, b.act(flipped))
        sent += int(actions.sum())
        core.step(actions)
        obs = core.observe()
    assert sent > 100


def test_estimator_choice_and_refusals() -> None:
    """auto picks the most reduced estimator allowed; an explicit one that is not allowed is refused."""
    aloha = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.05)
    tdma = ConsensusConfig(n_agents=2, mac="tdma", tau=0.1, dt=0.05)

    class Learned:  # declares nothing, like a trained network
        def reset(self, config, n_copies, seed=None): ...
        def act(self, obs): return np.zeros(obs.shape[:2], dtype=bool)

    assert choose_estimator(EventTriggered(1.0), aloha) == "symmetrized+controls"
    assert choose_estimator(EventTriggeredCarrierSense(1.0), aloha) == "symmetrized"
    assert choose_estimator(TimeTriggered(), tdma) == "symmetrized"
    assert choose_estimator(EventTriggered(1.0), tdma) == "symmetrized"
    assert choose_estimator(Learned(), aloha) == "plain"
    assert choose_estimator(Learned(), aloha, "plain") == "plain"
    with pytest.raises(ValueError, match="variance_reduction"):
        choose_estimator(EventTriggered(1.0), aloha, "fast")
    with pytest.raises(ValueError, match="noise_sign_invariant"):
        choose_estimator(Learned(), aloha, "symmetrized")
    with pytest.raises(ValueError, match="renews_at_starts"):
        choose_estimator(TimeTriggered(), tdma, "symmetrized+controls")
    with pytest.raises(ValueError, match="SymmetrizedRecorder"):
        CostEstimator(ConsensusCore(aloha, 4), "symmetrized", 1.0)
    with pytest.raises(TypeError, match="symmetrized"):
        ConsensusCore(aloha, 4, symmetrized=True)  # the core reports physics only


@pytest.mark.parametrize(
    ("policy", "contract"),
    [
        (TimeTriggered(), EstimatorContract(noise_sign_invariant=True)),
        (EventTriggered(1.0), EstimatorContract(noise_sign_invariant=True, renews_at_starts=True)),
        (EventTriggeredCarrierSense(1.0), EstimatorContract(noise_sign_invariant=True)),
        (RandomTrigger(1.0), EstimatorContract(noise_sign_invariant=True, renews_at_starts=True)),
    ],
    ids=["tt", "et", "et_cs", "random"],
)
def test_each_baseline_declares_its_own_contract(policy, contract) -> None:
    """Every baseline class states its estimator contract in its own body (ET-CS does not inherit ET's)."""
    assert "estimator_contract" in type(policy).__dict__
    assert contract_of(policy) == contract


def test_a_subclass_that_declares_nothing_is_averaged_plainly() -> None:
    """A subclass may change what the contract relies on; without its own declaration it gets the plain one."""

    class PeekingEventTrigger(EventTriggered):  # e.g. a rule that also looks at the sign of e
        pass

    policy = PeekingEventTrigger(1.0)
    assert contract_of(policy) == PLAIN_CONTRACT
    aloha = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.05)
    assert choose_estimator(policy, aloha) == "plain"
    with pytest.raises(ValueError, match="estimator_contract"):
        choose_estimator(policy, aloha, "symmetrized")
