"""The evaluation on the decision grid: one long run of ``n_copies`` copies of the batched core.

:func:`evaluate_on_grid` runs the policy on the core until the normalised cost's standard error (between copies)
reaches its target, averaged by the estimator :func:`choose_estimator` picks (:mod:`cnet_env.evaluation.estimators`),
and returns an :class:`EvaluationResult`. Part of :mod:`cnet_env.evaluation` (which re-exports these names);
:func:`cnet_env.evaluation.evaluate` calls it for the grid answer and for each grid of an extrapolation.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cnet_env.evaluation.estimators import ESTIMATORS, CostEstimator, SymmetrizedRecorder, contract_of
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.evaluation.protocol import BatchedPolicy, as_policy, policy_name
from cnet_env.evaluation.schedule import (
    MEASURED_WARMUP_MAX_GAPS,
    WARMUP_UNFORGOTTEN,
    DriftCheck,
    ScheduleHint,
    StartMemory,
    cost_normalization,
    drift_message,
    quiet_window,
    run_schedule,
    schedule_measures_warmup,
)
from cnet_env.sim.channels import CHANNELS
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import COUNTER_KEYS, ConsensusCore
from cnet_env.sim.streams import SeedLike, seed_sequence

#: The stopping rule's margin under control variates: the estimate before the drain of the last intervals
#: must be within this fraction of the target (the drain typically moves the standard error by < 10 %).
_DRAIN_MARGIN = 0.9

#: Values of :func:`evaluate`'s ``variance_reduction``.
VARIANCE_REDUCTION: tuple[str, ...] = ("auto",) + ESTIMATORS

#: The words of :func:`evaluate_on_grid`'s warning when a run stops at ``max_steps`` before its target.
MISSED_TARGET = "was not reached within"
#: ... and where no copy started a transmission for :func:`quiet_window` steps (passed on by extrapolated answers).
NEVER_SENDS = "(almost) never sends"

#: Evaluations that have run longer than this (seconds) show a progress bar
#: when ``progress=True``.
PROGRESS_AFTER_SECONDS = 3.0


def _decider(policy: BatchedPolicy, core: ConsensusCore) -> Callable[[np.ndarray], np.ndarray]:
    """``policy.act`` as :func:`evaluate` calls it: ``act(obs, state)`` with ``state`` the true states ``x``
    ``(R, N)`` of every copy for a policy that declares ``observes_state`` (a centralised reference such as
    :class:`cnet_env.policies.CentralizedScheduler`, not a decentralised trigger), ``None`` for any other."""
    observes_state = policy.observes_state
    return lambda obs: policy.act(obs, core.x if observes_state else None)


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`; costs are time averages after the warm-up."""

    normalized_cost: float
    """J / (τ N (N−1)), mean over copies, from ``estimator``."""
    stderr: float
    """Standard error of ``normalized_cost`` (standard deviation between copies / √R)."""
    estimator: str
    """How the step costs were averaged (:data:`cnet_env.evaluation.estimators.ESTIMATORS`)."""
    normalized_cost_plain: float
    """The plain time average of the same run (equal to ``normalized_cost`` for ``plain``)."""
    stderr_plain: float
    """Its standard error."""
    cost: float
    """J, the time-averaged ∫ xᵀLx per unit time."""
    load: float
    """Achieved network load: transmissions started per unit time × τ."""
    attempt_load: float
    """Requests (actions = 1) per unit time × τ (differs from ``load`` on TDMA and slotted ALOHA)."""
    loss_rate: float
    """Fraction of the packets that came due and were lost."""
    collision_rate: float
    """Fraction of the packets that came due and were lost by collision (on a general graph, where collisions
    are counted per reception: fraction of the receptions that came due and were lost by interference)."""
    n_copies: int
    steps: int
    """Steps per copy after the warm-up."""
    sim_time: float
    """Simulated time per copy after the warm-up."""
    wall_time: float
    """Seconds spent."""
    stderr_statistical: float = math.nan
    """The Monte Carlo part of ``stderr`` (equal to it on the grid)."""
    discretization_error: float = 0.0
    """Estimated error left by the extrapolation to dt → 0 (0 for a grid answer, and where the grid is exact; for
    an ``"event"`` answer, which has no grid, the bound on its tables' interpolation error)."""
    time_model: str = "grid"
    """``"grid"``: the system on its decision grid (a learned policy, or ``grid=True``); ``"exact"``: a rule whose
    events all fall on the grid, so the grid answer is the continuous-time one; ``"event"``: the continuous-time
    system simulated event by event, no grid (:mod:`cnet_env.evaluation.continuous`); ``"extrapolated"``: the limit
    dt → 0 from three grids (:func:`extrapolate_levels`)."""
    events: int = 0
    """Gaps between transmission starts measured per copy by an ``"event"`` answer (0 otherwise; ``steps`` is 0
    there)."""
    levels: list[dict[str, Any]] = field(default_factory=list)
    """The grid answers behind an extrapolated one: ``dt``, ``normalized_cost``, ``stderr``, ``load``,
    ``steps`` per level, finest first."""
    warmup_steps: int = 0
    """Steps per copy discarded before the measured window (measured or by the rule, :func:`run_schedule`; the
    finest grid's for an extrapolated answer; 0 for an ``"event"`` answer)."""
    drift: float | None = None
    """The drift check (:func:`drift_statistic`): cost of the second half of the measured window over the first
    (``None`` where not checked: an ``"event"`` answer, a renewal process stationary by construction; fewer than
    :data:`DRIFT_MIN_COPIES` copies; a window of one block)."""
    drift_z: float | None = None
    """Its z-score between copies (an extrapolated answer: the grid with the largest ``|z|``)."""
    drift_detected: bool | None = None
    """``True``: the run is not stationary (its disagreement grows, or its warm-up was too short), and a warning
    said so; the cost then describes this window only."""
    reception_loss_rate: float = math.nan
    """Fraction of the receptions (packet, receiver) that came due and were missed: a grid answer's count (equal to
    ``loss_rate`` on the complete graph, where a packet's receptions share its fate); NaN for the other answers."""
    copy_costs: np.ndarray | None = field(default=None, repr=False, compare=False)
    """``(n_copies,)``: each copy's value of ``normalized_cost`` (their mean; their spread between copies gives
    ``stderr``), so that runs on the same copies' noise are compared copy by copy
    (:func:`cnet_env.evaluation.paired.paired_difference`); a grid answer's only (``None`` for the others). Left
    out of :meth:`as_dict`."""
    copy_loads: np.ndarray | None = field(default=None, repr=False, compare=False)
    """``(n_copies,)``: each copy's load (``load`` is their mean), beside ``copy_costs`` and where it is: what
    :func:`cnet_env.evaluation.paired.paired_difference` needs to compare two runs at one load. Left out of
    :meth:`as_dict`."""

    def as_dict(self) -> dict[str, Any]:
        """The result as a plain dict for JSON: non-finite numbers (a rate with nothing counted) become ``None``;
        the per-copy costs and loads are left out."""
        return {key: None if isinstance(value, float) and not math.isfinite(value) else value
                for key, value in asdict(self).items() if key not in ("copy_costs", "copy_loads")}


def check_grid_arguments(config: ConsensusConfig, n_copies: Any, max_steps: Any, target_rel_stderr: Any) -> None:
    """The argument checks every evaluation shares (errors name the parameter and its range)."""
    if not isinstance(config, ConsensusConfig):
        raise TypeError(f"config must be a ConsensusConfig, got {type(config).__name__}")
    if isinstance(n_copies, bool) or not isinstance(n_copies, (int, np.integer)):
        raise TypeError(f"n_copies must be an int, got {type(n_copies).__name__}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if n_copies < 2:
        raise ValueError(f"n_copies must be >= 2 to estimate a standard error, got {n_copies}")
    if not target_rel_stderr > 0:
        raise ValueError(f"target_rel_stderr must be > 0, got {target_rel_stderr}")


def evaluate_on_grid(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    n_copies: int = 128,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    chunk_steps: int | None = None,
    warmup_steps: int | None = None,
    max_steps: int = 1_000_000,
    min_steps: int | None = None,
    progress: bool | Callable[[int], None] | None = None,
    variance_reduction: str = "auto",
    schedule: ScheduleHint | None = None,
) -> EvaluationResult:
    """Simulate ``policy`` on its decision grid, ``n_copies`` copies, until the normalised cost is known to
    ``target_rel_stderr``.

    :param policy: the triggering policy
    :param config: the system; its ``max_cycles`` is ignored (the evaluation is one long run)
    :param n_copies: independent copies (the standard error is estimated between them; use >= 32)
    :param seed: seed of the simulator (the policy gets an independent child of it)
    :param target_rel_stderr: stop once stderr <= target × normalised cost
    :param chunk_steps: steps between checks of the stopping rule (default: :func:`run_schedule`)
    :param warmup_steps: steps discarded first, exactly (default: :func:`run_schedule`'s, extended as measured
        for a ``schedule`` with a period or a mean gap, :func:`schedule_measures_warmup`)
    :param max_steps: stop after exactly this many measured steps per copy if the target is not reached first
        (a warning says so); earlier, with a warning, where no copy started a transmission for
        :func:`quiet_window` steps (a policy that never sends)
    :param min_steps: run at least this many steps (default: one chunk)
    :param progress: ``True``: a progress bar on stderr once the run has taken longer than
        :data:`PROGRESS_AFTER_SECONDS`; a callable: called with the number of steps done after each chunk
    :param variance_reduction: how to average the run (:mod:`cnet_env.evaluation.estimators`): ``"plain"``;
        ``"symmetrized"`` (needs a policy contract with ``noise_sign_invariant``); ``"symmetrized+controls"``
        (also needs ``renews_at_starts`` and a channel that admits every request at once); ``"auto"``: the
        most reduced one the policy and channel allow (plain for a policy that declares nothing, e.g. a learned
        one)
    :param schedule: what is known of the policy's timing, for the default warm-up and chunk
        (:func:`run_schedule`)
    :return: the evaluation result; its ``drift`` fields compare the two halves of the measured window
        (:func:`drift_statistic`), and a run found not stationary gets a warning
    """
    policy = as_policy(policy)
    check_grid_arguments(config, n_copies, max_steps, target_rel_stderr)
    estimator = choose_estimator(policy, config, variance_reduction)
    quiet_limit = quiet_window(n_copies, max_steps)
    started_at = time.perf_counter()
    sim_seed, policy_seed = seed_sequence(seed).spawn(2)
    core = ConsensusCore(config, n_copies=n_copies,
                         recorders=[] if estimator == "plain" else [SymmetrizedRecorder()])
    obs = core.reset(seed=sim_seed)
    policy.reset(config, n_copies, policy_seed)
    memory = StartMemory(config, n_copies) if warmup_steps is None and schedule_measures_warmup(schedule) else None
    default_warmup, default_chunk = run_schedule(config, schedule)
    warmup_steps = default_warmup if warmup_steps is None else warmup_steps
    chunk_steps = min(default_chunk if chunk_steps is None else chunk_steps, max_steps)
    min_steps = chunk_steps if min_steps is None else min(min_steps, max_steps)

    averager = CostEstimator(core, estimator, cost_normalization(config),
                             policy.gap_survival(config) if estimator == "symmetrized+controls" else None)
    callback = progress if callable(progress) else None
    bar = ProgressBar(max_steps, "evaluate", delay=PROGRESS_AFTER_SECONDS, disable=progress is not True)
    act = _decider(policy, core)

    def warm_up(n_steps: int) -> None:
        nonlocal obs
        for _ in range(n_steps):
            result = core.step(act(obs))
            averager.warmup_step(result)
            obs = core.observe()
            if memory is not None:
                memory.update(result)

    warm_up(warmup_steps)
    if memory is not None:
        assert schedule is not None
        gap = max(1, math.ceil((schedule.period or schedule.mean_gap or 0.0) / config.dt))
        extra = 0
        while memory.remembering > WARMUP_UNFORGOTTEN and extra < MEASURED_WARMUP_MAX_GAPS * gap:
            warm_up(gap)  # whole mean gaps, so that the window does not open at one copy's delivery
            extra += gap
        warmup_steps += extra
        if memory.remembering > WARMUP_UNFORGOTTEN:
            warnings.warn(
                f"evaluate: after a warm-up of {warmup_steps} steps ({MEASURED_WARMUP_MAX_GAPS} mean gaps) "
                f"{memory.remembering:.1%} of the copies have delivered no packet sent after the start (the rule "
                f"allows {WARMUP_UNFORGOTTEN:.0%}): almost every packet is lost, and the cost measured from here "
                "may be biased low; pass warmup_steps to choose the warm-up yourself",
                RuntimeWarning,
                stacklevel=2,
            )
    drift = DriftCheck(n_copies)

    counts = {key: np.zeros(n_copies, dtype=np.int64) for key in COUNTER_KEYS}
    steps = 0
    quiet = 0  # measured steps since the last block in which some copy started a transmission
    while True:
        block = min(chunk_steps, max_steps - steps)
        starts_before = int(counts["starts"].sum())
        for _ in range(block):
            result = core.step(act(obs))
            obs = core.observe()
            averager.step(result)
            drift.step(result.cost)
            for key, total in counts.items():
                total += getattr(result, key)
        steps += block
        quiet = quiet + block if int(counts["starts"].sum()) == starts_before else 0
        averager.end_block()
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr
        if callback is not None:
            callback(steps)
        bar(steps, f"rel. stderr {stderr / mean if mean > 0 else math.inf:.2%}")
        # with controls, closing the last intervals (below) moves the error a little: stop with a margin
        margin = _DRAIN_MARGIN if estimate.estimator == "symmetrized+controls" else 1.0
        if steps >= min_steps and (stderr <= margin * target_rel_stderr * mean or steps >= max_steps):
            break
        if quiet >= quiet_limit:
            break
    bar.close()

    silent = quiet >= quiet_limit
    if silent:
        averager.drop_controls()  # no interval would close: no drain
    if averager.draining:
        # close the intervals that started inside the window (the controls need their lengths); a rule with
        # renews_at_starts starts again within a few mean intervals, the cap is only a guard
        for _ in range(max(100 * chunk_steps, 100_000)):
            averager.drain_step(core.step(act(obs)))
            obs = core.observe()
            if not averager.draining:
                break
        else:
            averager.drop_controls()  # some copy stopped sending: its interval's length is unknown
        averager.finish()
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr

    if silent or not stderr <= target_rel_stderr * mean:
        where = (f"max_steps={max_steps} steps per copy" if steps >= max_steps else
                 f"{steps} steps per copy (the stopping rule met it; closing the last inter-event intervals "
                 "moved the estimate)")
        advice = "raise max_steps or n_copies, or accept the larger error"
        if silent:  # said whether or not the error target was met: the cost of such a run grows without bound
            where = ((f"max_steps={max_steps} steps per copy" if steps >= max_steps else
                      f"{steps} steps per copy, where the run stopped early (max_steps={max_steps})")
                     + f": no copy started a transmission in the last {quiet} steps ({quiet * config.dt:g} time "
                     f"units in each of {n_copies} copies), so the policy {NEVER_SENDS}")
            advice = "its cost grows without bound: the numbers describe this window only"
        warnings.warn(
            f"evaluate: the target relative standard error {target_rel_stderr:g} {MISSED_TARGET} {where} (reached "
            f"{stderr / mean if mean > 0 else math.inf:.3g}, load "
            f"{counts['starts'].sum() / (n_copies * steps * config.dt) * config.tau:.3g}); {advice}",
            RuntimeWarning,
            stacklevel=2,
        )
    checked = drift.result()
    if checked is not None and checked.detected:
        warnings.warn(drift_message(checked, mean, steps), RuntimeWarning, stacklevel=2)
    sim_time = steps * config.dt
    due = counts["deliveries"].sum() + counts["losses"].sum()
    receptions_due = counts["receptions"].sum() + counts["missed_receptions"].sum()
    return EvaluationResult(
        normalized_cost=mean,
        stderr=stderr,
        estimator=estimate.estimator,
        normalized_cost_plain=estimate.plain_mean,
        stderr_plain=estimate.plain_stderr,
        cost=mean * averager.norm,
        load=float(counts["starts"].sum() / (n_copies * sim_time) * config.tau),
        attempt_load=float(counts["attempts"].sum() / (n_copies * sim_time) * config.tau),
        loss_rate=float(counts["losses"].sum() / due) if due else float("nan"),
        # per packet on the complete graph, per reception where interference loses receptions
        collision_rate=config.topology.collision_rate(counts["collisions"].sum(), due, receptions_due),
        n_copies=n_copies,
        steps=steps,
        sim_time=sim_time,
        wall_time=time.perf_counter() - started_at,
        stderr_statistical=stderr,
        warmup_steps=int(warmup_steps),
        drift=None if checked is None else checked.ratio,
        drift_z=None if checked is None else checked.z,
        drift_detected=None if checked is None else checked.detected,
        reception_loss_rate=float(counts["missed_receptions"].sum() / receptions_due) if receptions_due else math.nan,
        copy_costs=None if estimate.per_copy is None else np.array(estimate.per_copy, dtype=np.float64),
        copy_loads=None if estimate.per_copy is None else counts["starts"] * (config.tau / sim_time),
    )


def choose_estimator(policy: BatchedPolicy | Any, config: ConsensusConfig, variance_reduction: str = "auto") -> str:
    """The estimator :func:`evaluate` uses for ``policy`` on ``config`` (see its ``variance_reduction``).

    :raises ValueError: for an unknown name, or an estimator the policy, channel or graph does not allow
    """
    if variance_reduction not in VARIANCE_REDUCTION:
        raise ValueError(f"variance_reduction must be one of {VARIANCE_REDUCTION}, got {variance_reduction!r}")
    if not config.topology.group_reset:  # the reduced estimators are derived for the group reset only
        if variance_reduction not in ("auto", "plain"):
            raise ValueError(
                f"variance_reduction={variance_reduction!r} is not valid here: the sign-symmetrised estimators are "
                f"derived for the complete graph only (mixing=1), got graph={config.graph!r}, "
                f"mixing={config.mixing!r}; use 'plain' or 'auto'"
            )
        return "plain"
    contract = contract_of(policy)
    symmetric = contract.noise_sign_invariant
    renewal = contract.renews_at_starts and config.channel.admits_immediately
    allowed = (["plain"] + (["symmetrized"] if symmetric else [])
               + (["symmetrized+controls"] if symmetric and renewal else []))
    if variance_reduction == "auto":
        return allowed[-1]
    if variance_reduction not in allowed:
        immediate = tuple(name for name, cls in CHANNELS.items() if cls.admits_immediately)
        why = (
            f"{policy_name(policy)} declares no estimator_contract with noise_sign_invariant"
            if not symmetric
            else "it needs a policy whose estimator_contract has renews_at_starts, on a channel that admits "
            f"every request at once {immediate}, got {policy_name(policy)} on {config.mac!r}"
        )
        raise ValueError(f"variance_reduction={variance_reduction!r} is not valid here: {why}")
    return variance_reduction
