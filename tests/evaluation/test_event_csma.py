"""ET on non-persistent CSMA in continuous time, event by event (cnet_env.evaluation.continuous_csma).

Stochastic checks use fixed seeds and |z| < Z_TOL = 4.5 against the Monte Carlo standard error between copies (a
false alarm per check below 1e-5).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from grid_checks import GRID_TARGET, RICHARDSON_TARGET, SLOW_STEPS_PER_EVENT, against_grids, grid_answers

from cnet_env import theory
from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import continuous_csma as cm
from cnet_env.evaluation import evaluate
from cnet_env.evaluation.modes import continuous_mode
from cnet_env.experiments.sweeps import build_point, run_point, schedule_hint
from cnet_env.policies import EventTriggered, RandomTrigger, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig

Z_TOL = 4.5


def test_gaps_keep_the_channel_rules_and_the_state_means_obey_optional_stopping() -> None:
    """Over the chain's gaps: every gap is at least τ (nobody starts on a busy channel), at most N − 1 requests wait
    at a start and every retry lies ahead of it, within (0, τ + W]; and the conditional means of the state at the
    gaps' ends satisfy E[Σeᵢ(T)²] = N·E[T] (optional stopping at each gap, every e restarting at its start), a
    check the simulation does not use (paired per copy, z-test between copies)."""
    n, rho, tau, window = 6, 0.9, 1.0, 0.5
    delta = et_delta_for_load(rho, n, tau)
    copies = cm._Csma(256, n, delta, tau, window)
    rng = np.random.default_rng(5)
    total_gap, total_piece = np.zeros(256), np.zeros(256)
    for _ in range(1500):
        gap, piece, _ = copies.gap(rng)
        assert gap.min() >= copies.slot
        pending = np.isfinite(copies.retry)
        assert pending.sum(axis=1).max() <= n - 1
        assert (copies.retry[pending] > 0).all() and (copies.retry[pending] <= copies.slot + copies.window).all()
        total_gap += gap
        total_piece += piece
    diff = total_piece - n * total_gap
    z = diff.mean() / (diff.std(ddof=1) / math.sqrt(diff.size))
    assert abs(z) < Z_TOL, z
    assert np.isfinite(copies.retry).any()  # not vacuous: requests do wait


@pytest.mark.parametrize(("n", "rho"), [(3, 0.1), (12, 0.3)])
def test_low_load_meets_theorem_4_on_the_ideal_channel(n: int, rho: float) -> None:
    """Deferrals need an exit within τ of a start, exponentially rare at low load (as for carrier sense,
    docs/theory-notes.md), so the answer meets ET's exact cost on the ideal channel (Theorem 4 with p = 0) within
    Z_TOL standard errors there; nothing is lost."""
    delta = et_delta_for_load(rho, n, 1.0)
    run = cm.simulate(ct.ThresholdExit(delta), n, 1.0, n_copies=256, rng=np.random.default_rng(2),
                      target_rel_stderr=0.004)
    ideal = float(theory.et_cost_normalized(rho, n, 0.0))
    assert abs(run.normalized_cost - ideal) < Z_TOL * run.stderr, (run, ideal)
    assert run.loss_rate == 0.0 and run.load == pytest.approx(rho, rel=0.02)


def test_evaluate_answers_et_on_csma_event_by_event() -> None:
    """ET on csma of the complete graph is answered event by event (no steps, nothing lost); random sending, a
    general graph and mixing < 1 stay extrapolated; the run's answer at high load lies below ET's on pure ALOHA
    (sensing spares the collisions)."""
    config = ConsensusConfig(n_agents=3, mac="csma", tau=0.04, dt=0.01)
    assert continuous_mode(EventTriggered(1.0), config) == "event"
    assert continuous_mode(RandomTrigger(1.0), config) == "extrapolated"
    assert continuous_mode(EventTriggered(1.0), dataclasses.replace(config, n_agents=4, graph="ring")) == "extrapolated"
    assert continuous_mode(EventTriggered(1.0), dataclasses.replace(config, mixing=0.5)) == "extrapolated"
    record = run_point(build_point("et", "csma", 6, 0.8), seed=0, n_copies=128, target_rel_stderr=0.02)
    assert record["time_model"] == "event" and record["steps"] == 0 and record["loss_rate"] == 0.0
    assert record["normalized_cost"] < float(theory.et_aloha_cost_exact(0.8, 6))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = evaluate(EventTriggered(1.0), config, n_copies=16, seed=0, target_rel_stderr=0.05)
    assert result.time_model == "event" and result.collision_rate == 0.0


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="law"):
        cm.simulate(ct.PoissonStarts(1.0), 3, 1.0, rng=np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backoff"):
        cm.simulate(ct.ThresholdExit(1.0), 3, 1.0, 0.0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="n_agents"):
        cm.simulate(ct.ThresholdExit(1.0), 1, 1.0, rng=np.random.default_rng(0))


# --------------------------------------------------------------------------- against the grids (slow)
class _EtOnTheGrids(EventTriggered):
    """The same trigger, answered by the extrapolation over three grids (the answer before)."""

    time_model = "extrapolate"
    estimator_contract = EventTriggered.estimator_contract


@pytest.mark.slow  # about 10 CPU-seconds a point: `pytest -m "not slow"` leaves it out
@pytest.mark.parametrize(("n_agents", "rho"), [(2, 0.3), (2, 0.9), (3, 0.6), (6, 0.5), (12, 0.7), (72, 0.4)])
def test_event_answer_agrees_with_richardson_and_a_grid_eight_times_finer(n_agents: int, rho: float) -> None:
    """The default answer (event by event) against (a) the Richardson extrapolation over dt, 2dt, 4dt (dt of about
    SLOW_STEPS_PER_EVENT steps per mean gap) and (b) an independent grid answer at dt/8 whose error includes its own
    first-order discretisation error (the distance to a grid answer at dt/4), within 3 combined standard errors; the
    grid trigger is the package's for this channel (``build_point("et", "csma", …)``: no same-step tie-break), with the
    same estimators and the point's warm-up (grid_checks.grid_answers). Power: see RICHARDSON_TARGET and
    GRID_TARGET (a bias of about 2–5 % of the cost fails the Richardson check, of about 6 % the dt/8 one)."""
    point = build_point("et", "csma", n_agents, rho, steps_per_event=SLOW_STEPS_PER_EVENT)
    config, delta = point.config, point.params["delta"]
    default = evaluate(point.make_policy(), config, n_copies=256, seed=1, target_rel_stderr=0.003)
    assert default.time_model == "event"
    grid_policy = _EtOnTheGrids(delta, one_sender_per_step=point.params["one_sender_per_step"])
    richardson, fine, finer = grid_answers(grid_policy, config, schedule_hint(point),
                                           richardson_target=RICHARDSON_TARGET, grid_target=GRID_TARGET,
                                           richardson_max_steps=60_000, grid_max_steps=15_000)
    value, error = default.normalized_cost, default.stderr
    z_richardson, z_finer, finer_error = against_grids(default, richardson, fine, finer)
    levels = [level["normalized_cost"] for level in richardson.levels or []]
    print(f"ET/CSMA N={n_agents} rho={rho} (dt={config.dt:.4g}): event {value:.4f}±{error:.4f}, Richardson "
          f"{richardson.normalized_cost:.4f}±{richardson.stderr:.4f} (z={z_richardson:+.2f}), dt/8 "
          f"{finer.normalized_cost:.4f}±{finer_error:.4f} (z={z_finer:+.2f}; its first-order bias from the "
          f"Richardson levels, (J(2dt) - J(dt))/8, {(levels[1] - levels[0]) / 8 / richardson.normalized_cost:+.2%})")
    assert abs(z_richardson) < 3.0, (richardson.normalized_cost, richardson.stderr, value, error)
    assert abs(z_finer) < 3.0, (finer.normalized_cost, finer_error, value, error)


def test_a_csma_subclass_with_its_own_admission_is_not_answered_as_non_persistent_csma() -> None:
    """p-persistent CSMA (docs/examples/p_persistent_csma.py) subclasses CsmaChannel but admits otherwise: the
    event form of non-persistent CSMA must not claim it (it stays on the grid / extrapolated)."""
    import runpy
    from pathlib import Path

    from cnet_env.evaluation import continuous_csma
    from cnet_env.sim import channels

    policy = EventTriggered(0.5)
    assert continuous_csma.supports(policy, ConsensusConfig(n_agents=3, mac="csma", tau=0.05, dt=0.01))
    before = dict(channels.CHANNELS)
    try:  # registered as a user's file would; the registry is per process, so restored afterwards
        runpy.run_path(str(Path(__file__).resolve().parents[2] / "docs" / "examples" / "p_persistent_csma.py"))
        config = ConsensusConfig(n_agents=3, mac="p_csma", mac_params={"p": 0.2}, tau=0.05, dt=0.01)
        assert not continuous_csma.supports(policy, config)
    finally:
        channels.CHANNELS.clear()
        channels.CHANNELS.update(before)
