"""Which answer :func:`evaluate` gives: the grid's, the event-by-event continuous-time one, or the extrapolation.

:func:`evaluate` reads the policy's ``time_model`` (:mod:`cnet_env.evaluation.protocol`) and
:func:`continuous_mode` picks the answer: the grid run (:mod:`cnet_env.evaluation.grid`), the continuous-time system
simulated event by event (:mod:`cnet_env.evaluation.continuous`), or the limit dt → 0 by Richardson extrapolation
over the grids of :func:`level_configs` (:func:`extrapolate_levels`). Part of :mod:`cnet_env.evaluation` (which
re-exports these names).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from cnet_env.evaluation import continuous, continuous_cs, continuous_csma, continuous_graph, continuous_slotted
from cnet_env.evaluation.grid import (
    MISSED_TARGET,
    NEVER_SENDS,
    EvaluationResult,
    check_grid_arguments,
    evaluate_on_grid,
)
from cnet_env.evaluation.protocol import BatchedPolicy, as_policy
from cnet_env.evaluation.schedule import ScheduleHint, cost_normalization
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import SeedLike, seed_sequence


def evaluate(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    grid: bool = False,
    **kwargs: Any,
) -> EvaluationResult:
    """Score ``policy`` on ``config``: the paper's continuous-time answer by default, or the grid system's.

    Which answer (:func:`continuous_mode`; the table of docs/continuous-time.md, "Which method answers which
    rule"): with ``grid=True``, or for a policy that declares no ``time_model`` (a learned one), the time average
    on the decision grid (:func:`evaluate_on_grid`, ``discretization_error`` 0); for ``time_model == "exact"`` on
    a channel without grid timing the same grid answer, which is the continuous one; for a renewing rule
    (``"event"``) where one of :data:`EVENT_FORMS` applies, the continuous-time system simulated event by event
    (:mod:`cnet_env.evaluation.continuous` and its siblings; ``config.dt`` plays no part, ``max_steps`` caps the
    simulated time per copy at ``max_steps·dt``, ``discretization_error`` is the tables' bound
    :data:`cnet_env.evaluation.continuous.TABLE_RTOL`, and where packets are almost never delivered the run stops
    with a :class:`cnet_env.evaluation.continuous.DrainBudgetError`); otherwise the limit dt → 0 by Richardson
    extrapolation over independent runs on grids h, 2h, 4h (:func:`level_configs`, :func:`extrapolate_levels`),
    ``stderr`` covering the Monte Carlo error and the estimated remaining discretisation error.

    :param policy: the triggering policy
    :param config: the system; its ``max_cycles`` is ignored (the evaluation is one long run)
    :param grid: keep the fixed-grid answer
    :param kwargs: as :func:`evaluate_on_grid` (``n_copies``, ``seed``, ``target_rel_stderr``, ``max_steps``,
        ``progress``, ``variance_reduction``, ``schedule``, ...); ``target_rel_stderr`` is on the total error
    :return: the evaluation result
    """
    policy = as_policy(policy)
    mode = "grid" if grid else continuous_mode(policy, config)
    if mode == "event":
        return _evaluate_event(policy, config, **kwargs)
    if mode != "extrapolated":
        result = evaluate_on_grid(policy, config, **kwargs)
        result.time_model = mode
        return result
    return evaluate_extrapolated(policy, config, **kwargs)


#: The event forms, in the order :func:`evaluate` tries them: ``(supports(policy, config), run(law, config,
#: options))``, ``options`` the :class:`~cnet_env.evaluation.continuous.RunSettings` of the call.
EVENT_FORMS: tuple[tuple[Callable[[object, ConsensusConfig], bool],
                         Callable[[Any, ConsensusConfig, dict[str, Any]], continuous.EventRun]], ...] = (
    (continuous_graph.supports,
     lambda law, c, options: continuous_graph.simulate(law, c.topology, c.tau, c.mac, **options)),
    (continuous_cs.supports, lambda law, c, options: continuous_cs.simulate(law, c.n_agents, c.tau, c.mac,
                                                                           loss_prob=c.loss_prob, **options)),
    (continuous_csma.supports,
     lambda law, c, options: continuous_csma.simulate(law, c.n_agents, c.tau, c.backoff, **options)),
    (continuous_slotted.supports,
     lambda law, c, options: continuous_slotted.simulate(law, c.n_agents, c.tau, c.mac, **options)),
    (continuous.supports, lambda law, c, options: continuous.simulate(law, c.n_agents, c.tau, c.mac,
                                                                     loss_prob=c.loss_prob, **options)),
)


def continuous_mode(policy: BatchedPolicy | Any, config: ConsensusConfig) -> str:
    """How :func:`evaluate` answers for ``policy`` on ``config`` by default: ``"grid"``, ``"exact"``, ``"event"``
    or ``"extrapolated"`` (see :func:`evaluate`). A policy states its ``time_model`` (``"exact"``, ``"event"`` or
    ``"extrapolate"``); the channel's ``grid_timing`` (its own delays drawn in steps) makes ``"exact"``
    extrapolated; ``"event"`` holds where the ``supports`` of one of :data:`EVENT_FORMS` says so, and is
    extrapolated elsewhere."""
    policy = as_policy(policy)
    declared = policy.time_model
    if declared is None:
        return "grid"
    if declared == "event":
        return "event" if any(supports(policy, config) for supports, _ in EVENT_FORMS) else "extrapolated"
    if declared == "exact" and not config.channel.grid_timing:
        return "exact"
    return "extrapolated"


#: Ratios of the three grids of an extrapolated answer to the finest one.
LEVEL_RATIOS: tuple[int, ...] = (1, 2, 4)


def level_configs(policy: BatchedPolicy, config: ConsensusConfig) -> list[ConsensusConfig]:
    """The three systems of an extrapolated answer, finest first: ``config`` and the same system on grids 2·dt and
    4·dt if τ, the slot, the backoff and the policy's own times are whole steps there; else ``config.dt``
    becomes the coarsest grid and the others refine it (dt/2, dt/4: always possible, but 7× the steps).

    :raises ValueError: where neither works (a policy time that is not a whole number of steps of dt/4)
    """
    def system(dt: float) -> ConsensusConfig | None:
        try:
            candidate = dataclasses.replace(config, dt=dt)
            policy.reset(candidate, 1, 0)  # validates the policy's own times on this grid
        except ValueError:
            return None
        return candidate

    for ratios in ((1, 2, 4), (0.25, 0.5, 1)):
        levels = [level for ratio in ratios if (level := system(config.dt * ratio)) is not None]
        if len(levels) == len(ratios):
            return sorted(levels, key=lambda c: c.dt)
    raise ValueError(
        f"no three grids dt, 2dt, 4dt or dt/4, dt/2, dt carry this system (tau={config.tau!r}, dt={config.dt!r})"
        " and the policy's times as whole steps; pass grid=True for the fixed-grid answer"
    )


#: Weights of the first-order Richardson extrapolation J(h) = J₀ + a·h + O(h²) on grids h, 2h, 4h: the answer.
RICHARDSON_1 = np.array([2.0, -1.0, 0.0])
#: Weights of the second-order one (J₀ + O(h³)); its distance to the first-order one estimates the latter's error.
RICHARDSON_2 = np.array([8.0, -6.0, 1.0]) / 3.0


def extrapolate_levels(values: np.ndarray, stderrs: np.ndarray) -> tuple[float, float, float]:
    """The limit dt → 0 from independent grid answers on h, 2h, 4h (finest first).

    With J(h) = J₀ + a·h + b·h² + O(h³) (the bridge-corrected trigger fires O(dt) late; pure ALOHA's collision
    window and CSMA's backoff are quantised by dt), the first-order extrapolation ``2J(h) − J(2h)`` is
    J₀ − 2b·h² + O(h³), and the second-order one ``(8J(h) − 6J(2h) + J(4h))/3`` is J₀ + O(h³). The answer is the
    first-order one; its remaining error is estimated by its distance to the second-order one,
    ``|2J(h) − 3J(2h) + J(4h)|/3`` (the usual estimate from successive extrapolations; it carries the runs'
    noise too, which only makes it larger on average). The runs are independent, so the statistical error is
    ``√Σ wᵢ²·seᵢ²`` with the first-order weights (2, −1).

    :param values: the three grid answers, finest first
    :param stderrs: their standard errors
    :return: ``(extrapolated value, statistical standard error, discretisation error estimate)``
    """
    values, stderrs = np.asarray(values, float), np.asarray(stderrs, float)
    value = float(RICHARDSON_1 @ values)
    statistical = float(np.sqrt((RICHARDSON_1**2) @ (stderrs**2)))
    discretization = abs(float(RICHARDSON_2 @ values) - value)
    return value, statistical, discretization


def evaluate_extrapolated(policy: BatchedPolicy, config: ConsensusConfig, **kwargs: Any) -> EvaluationResult:
    """The continuous-time answer by Richardson extrapolation over the grids of :func:`level_configs` (what
    :func:`cnet_env.evaluation.evaluate` runs for ``time_model="extrapolate"``; the benchmarks time it directly).

    :param policy: the rule
    :param config: the system at its finest grid
    :param kwargs: :func:`cnet_env.evaluation.evaluate`'s options (``target_rel_stderr``, ``seed``, ...)
    :return: the extrapolated result
    """
    started_at = time.perf_counter()
    configs = level_configs(policy, config)
    target = kwargs.pop("target_rel_stderr", 0.005)
    seeds = seed_sequence(kwargs.pop("seed", 0)).spawn(len(configs))
    schedule = kwargs.pop("schedule", None)
    for key in ("warmup_steps", "chunk_steps", "min_steps"):
        if kwargs.get(key) is not None:
            raise ValueError(f"{key} is per grid: pass it with grid=True, or leave it to the schedule")
    # each grid's share of the statistical error: equal relative errors meet the target through the weights
    # (2, −1); the coarsest grid, which only enters the error estimate, is the cheapest and gets the same (the
    # discretisation error, not known in advance, comes on top)
    level_target = target / float(np.sqrt((RICHARDSON_1**2).sum()))
    results = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for level, seed in zip(configs, seeds, strict=True):
            results.append(evaluate_on_grid(policy, level, seed=seed, target_rel_stderr=level_target,
                                            schedule=schedule, **kwargs))
    for caught_warning in caught:
        # a grid's own missed target is summed up in the total below (not a policy that never sent); anything else
        # is passed on as it came
        text = str(caught_warning.message)
        missed = (issubclass(caught_warning.category, RuntimeWarning) and MISSED_TARGET in text
                  and NEVER_SENDS not in text)
        if not missed:
            warnings.warn_explicit(caught_warning.message, caught_warning.category, caught_warning.filename,
                                   caught_warning.lineno)

    def combine(name: str) -> float:
        return float(RICHARDSON_1 @ np.array([getattr(r, name) for r in results], dtype=float))

    value, statistical, discretization = extrapolate_levels(
        np.array([r.normalized_cost for r in results]), np.array([r.stderr for r in results]))
    plain, plain_se, _ = extrapolate_levels(
        np.array([r.normalized_cost_plain for r in results]), np.array([r.stderr_plain for r in results]))
    total = math.hypot(statistical, discretization)
    if not total <= target * value:
        warnings.warn(
            f"evaluate: the continuous-time answer {value:.5g} has a relative error {total / value:.3g} "
            f"(statistical {statistical / value:.3g}, discretisation {discretization / value:.3g}) above the target "
            f"{target:g}; a finer dt lowers the discretisation part, max_steps or n_copies the statistical one",
            RuntimeWarning,
            stacklevel=3,
        )
    fine = results[0]
    # the drift check per grid: flagged where any grid was; its numbers from the grid with the largest |z|
    worst = max((r for r in results if r.drift_z is not None), key=lambda r: abs(r.drift_z or 0.0), default=None)
    return EvaluationResult(
        normalized_cost=value,
        stderr=total,
        estimator=fine.estimator,
        normalized_cost_plain=plain,
        stderr_plain=plain_se,
        cost=value * cost_normalization(config),
        load=combine("load"),
        attempt_load=combine("attempt_load"),
        loss_rate=combine("loss_rate"),
        collision_rate=combine("collision_rate"),
        n_copies=fine.n_copies,
        steps=fine.steps,
        sim_time=fine.sim_time,
        wall_time=time.perf_counter() - started_at,
        stderr_statistical=statistical,
        discretization_error=discretization,
        time_model="extrapolated",
        levels=[{"dt": c.dt, "normalized_cost": r.normalized_cost, "stderr": r.stderr, "load": r.load,
                 "steps": r.steps} for c, r in zip(configs, results, strict=True)],
        warmup_steps=fine.warmup_steps,
        drift=None if worst is None else worst.drift,
        drift_z=None if worst is None else worst.drift_z,
        drift_detected=None if worst is None else any(bool(r.drift_detected) for r in results),
    )


def _evaluate_event(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    n_copies: int = 128,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    max_steps: int = 1_000_000,
    progress: bool | Callable[[int], None] | None = None,
    variance_reduction: str = "auto",
    schedule: ScheduleHint | None = None,
    min_gaps: int | None = None,
    chunk_gaps: int | None = None,
    **grid_only: Any,
) -> EvaluationResult:
    """:func:`evaluate`'s continuous-time answer by :func:`cnet_env.evaluation.continuous.simulate` (``progress`` and
    ``schedule`` concern grid runs and are not needed: such a run takes well under a second). ``min_gaps`` and
    ``chunk_gaps`` (gaps per copy: the least measured, and those between checks of the stopping rule; ``None``:
    each simulation's default) are this answer's own settings, passed to the simulation."""
    for key, value in grid_only.items():
        if value is not None:
            raise ValueError(f"{key} is a grid setting: pass it with grid=True (the event-by-event answer has no "
                             "steps)")
    if variance_reduction != "auto":
        raise ValueError(
            f"variance_reduction={variance_reduction!r} chooses a grid estimator; the event-by-event answer has "
            "its own (cnet_env.evaluation.continuous): pass grid=True to average a grid run that way")
    check_grid_arguments(config, n_copies, max_steps, target_rel_stderr)
    options = {"rng": np.random.default_rng(seed_sequence(seed)), "n_copies": int(n_copies),
               "target_rel_stderr": target_rel_stderr, "max_time": max_steps * config.dt, "min_gaps": min_gaps,
               "chunk_gaps": chunk_gaps}
    run = next(form for supports, form in EVENT_FORMS if supports(policy, config))(
        continuous.gap_law_of(policy), config, options)
    table = continuous.TABLE_RTOL * run.normalized_cost
    total = math.hypot(run.stderr, table)
    if not total <= target_rel_stderr * run.normalized_cost:
        warnings.warn(
            f"evaluate: the target relative standard error {target_rel_stderr:g} {MISSED_TARGET} "
            f"max_steps·dt = {max_steps * config.dt:g} of simulated time per copy (reached "
            f"{total / run.normalized_cost:.3g}, load {run.load:.3g}); raise max_steps or n_copies, or accept "
            "the larger error",
            RuntimeWarning,
            stacklevel=3,
        )
    norm = cost_normalization(config)
    return EvaluationResult(
        normalized_cost=run.normalized_cost,
        stderr=total,
        estimator="event",
        normalized_cost_plain=run.normalized_cost,
        stderr_plain=run.stderr,
        cost=run.normalized_cost * norm,
        load=run.load,
        attempt_load=run.load,
        loss_rate=run.loss_rate,
        collision_rate=run.loss_rate if config.channel.collides else 0.0,
        n_copies=run.n_copies,
        steps=0,
        sim_time=run.sim_time,
        wall_time=run.wall_time,
        stderr_statistical=run.stderr,
        discretization_error=table,
        time_model="event",
        events=run.gaps,
    )
