"""The slow tests' comparison of an event-by-event answer with the grids (tests/evaluation/test_event_carrier_sense.py,
tests/evaluation/test_event_csma.py, tests/evaluation/test_event_slotted.py): a helper module, not a test file."""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

from cnet_env.evaluation import ScheduleHint, evaluate
from cnet_env.evaluation.modes import evaluate_extrapolated
from cnet_env.sim.config import ConsensusConfig

#: the grids of the ET-CS and ET/CSMA cross-checks: a coarse base dt (about 24 steps per mean gap; τ a multiple of 4
#: steps) keeps the three grids and the grids at dt/4 and dt/8 cheap; their error bars carry their own bias
SLOW_STEPS_PER_EVENT = 24
#: their relative error targets. The Richardson answer's (statistical and discretisation; 0.6 % is 0.27 % a grid)
#: gives the power: its error of 0.6–1.7 % (the discretisation estimate included) lets a bias of about 2–5 % of the
#: cost fail. The grids' at dt/4 and dt/8 stays above their first-order bias: on CSMA the grid at dt/8 is 0.5–1.8 %
#: above the limit ((J(2dt) − J(dt))/8), and at a much smaller error the distance to dt/4, noisy, can miss it
#: (a z of +2.8 at N = 12 with 0.5 %), so the dt/8 check, an independent one, detects a bias of about 6 %
RICHARDSON_TARGET, GRID_TARGET = 0.006, 0.015


def grid_answers(policy: Any, config: ConsensusConfig, schedule: ScheduleHint, *, richardson_target: float,
                 grid_target: float, grid_copies: int = 256, richardson_max_steps: int = 1_000_000,
                 grid_max_steps: int = 1_000_000) -> tuple[Any, Any, Any]:
    """``(Richardson answer over dt, 2dt, 4dt, grid answer at dt/4, grid answer at dt/8)`` of ``policy`` (a rule
    with ``time_model = "extrapolate"``), each from its own seed, with the same estimators.

    Every grid run warms up as the package's evaluation of a point does (``schedule``: the point's
    :func:`~cnet_env.experiments.sweeps.schedule_hint`, a first estimate that the run extends, as measured, until at
    most 1 % of the copies remember the start) and checks its stopping rule every 4 mean gaps: without a hint a
    run warms up for 1000·τ and measures at least 1000 steps, which at dt/8 (32 steps per τ) was 97 % of a
    cross-check's CPU time and left its standard error wherever those 1000 steps put it. Here each run stops at its
    target, so the targets set the checks' power.

    :param policy: the rule on the grids
    :param config: the system on the base grid dt
    :param schedule: what is known of the rule's timing (the warm-up's first estimate and the checks' spacing)
    :param richardson_target: the extrapolated answer's relative error target (statistical and discretisation)
    :param grid_target: the relative standard error target of the grids at dt/4 and dt/8
    :param grid_copies: copies of the grids at dt/4 and dt/8
    :param richardson_max_steps: the extrapolation's cap on steps per copy and grid
    :param grid_max_steps: the cap on steps per copy at dt (k times it at dt/k)
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the extrapolated error may exceed its target
        richardson = evaluate_extrapolated(policy, config, n_copies=256, seed=2, target_rel_stderr=richardson_target,
                                            max_steps=richardson_max_steps, schedule=schedule)
        fine, finer = (evaluate(policy, dataclasses.replace(config, dt=config.dt / k), grid=True, n_copies=grid_copies,
                                seed=k, target_rel_stderr=grid_target, max_steps=k * grid_max_steps,
                                schedule=schedule) for k in (4, 8))
    assert richardson.time_model == "extrapolated"
    return richardson, fine, finer


def against_grids(default: Any, richardson: Any, fine: Any, finer: Any) -> tuple[float, float, float]:
    """``(z against the Richardson answer, z against the grid at dt/8, that grid's error)``: combined standard errors,
    the dt/8 grid's error including its own first-order bias, estimated by its distance to the grid at dt/4.

    :param default: the event-by-event answer (an :class:`~cnet_env.evaluation.EvaluationResult`)
    :param richardson: the extrapolated answer
    :param fine: the grid answer at dt/4
    :param finer: the grid answer at dt/8
    """
    value, error = default.normalized_cost, default.stderr
    finer_error = math.hypot(finer.stderr, abs(finer.normalized_cost - fine.normalized_cost))
    z_richardson = (richardson.normalized_cost - value) / math.hypot(richardson.stderr, error)
    z_finer = (finer.normalized_cost - value) / math.hypot(finer_error, error)
    return z_richardson, z_finer, finer_error
