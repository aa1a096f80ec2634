"""One evaluation loop for every policy (baselines and learned), on the batched core.

A policy is a :class:`~cnet_env.evaluation.protocol.BatchedPolicy` (:mod:`cnet_env.evaluation.protocol`: its methods,
and the declarations read here: ``time_model``, ``estimator_contract``, ``observes_state``, ``continuous_gap_law``,
``gap_survival``); an object with only ``reset`` and ``act(obs)`` is scored as a grid policy that declares
nothing (:func:`~cnet_env.evaluation.protocol.as_policy`). :func:`evaluate` runs ``n_copies`` independent
copies side by side until the normalised cost's standard error (between copies) falls below a target, and
reports the quantities of the paper's cost-versus-load plane, so baseline and learned numbers come out of the
same code and are comparable to the digit. Its warm-up and the length of its blocks come from one rule,
:func:`run_schedule`, fed with what is known of the policy's timing (:class:`ScheduleHint`); the baselines'
points (:mod:`cnet_env.experiments.sweeps`) pass theirs, a learned policy gets the generic one.

The package, by module (this ``__init__`` is the public entry point: ``cnet_env.evaluation.evaluate`` and every
name below import from here):

* :mod:`cnet_env.evaluation.protocol`: :class:`BatchedPolicy`, what a policy declares and the evaluation reads;
* :mod:`cnet_env.evaluation.schedule`: the warm-up and block rule, the quiet window, the drift check;
* :mod:`cnet_env.evaluation.grid`: the run on the decision grid (:func:`evaluate_on_grid`, :class:`EvaluationResult`);
* :mod:`cnet_env.evaluation.estimators`: the variance-reduced cost estimators and their contracts;
* :mod:`cnet_env.evaluation.continuous`: the continuous-time system simulated event by event;
* :mod:`cnet_env.evaluation.continuous_slotted`: ET on slotted ALOHA simulated slot by slot (on the former);
* :mod:`cnet_env.evaluation.continuous_cs`: ET with carrier sense simulated event by event, and its exact cost;
* :mod:`cnet_env.evaluation.continuous_csma`: ET on non-persistent CSMA simulated event by event;
* :mod:`cnet_env.evaluation.modes`: :func:`evaluate`, which picks the grid, event or extrapolated answer.

Layer: above :mod:`cnet_env.sim` (and :mod:`cnet_env.theory`), below :mod:`cnet_env.policies` and
:mod:`cnet_env.experiments`; it imports neither of those nor :mod:`cnet_env.envs`.
"""

from __future__ import annotations

from cnet_env.evaluation import continuous, continuous_cs, continuous_csma, continuous_slotted, estimators, protocol
from cnet_env.evaluation.grid import (
    PROGRESS_AFTER_SECONDS,
    VARIANCE_REDUCTION,
    EvaluationResult,
    choose_estimator,
    evaluate_on_grid,
)
from cnet_env.evaluation.modes import (
    LEVEL_RATIOS,
    RICHARDSON_1,
    RICHARDSON_2,
    continuous_mode,
    evaluate,
    extrapolate_levels,
    level_configs,
)
from cnet_env.evaluation.protocol import (
    BatchedPolicy,
    as_policy,
    policy_name,
)
from cnet_env.evaluation.schedule import (
    DRIFT_MIN_CHANGE,
    DRIFT_MIN_COPIES,
    DRIFT_Z,
    MEASURED_WARMUP_MAX_GAPS,
    WARMUP_UNFORGOTTEN,
    Drift,
    ScheduleHint,
    cost_normalization,
    drift_statistic,
    quiet_window,
    run_schedule,
    schedule_measures_warmup,
)

__all__ = [
    "continuous",
    "continuous_cs",
    "continuous_csma",
    "continuous_slotted",
    "estimators",
    "protocol",
    "PROGRESS_AFTER_SECONDS",
    "VARIANCE_REDUCTION",
    "EvaluationResult",
    "choose_estimator",
    "evaluate_on_grid",
    "LEVEL_RATIOS",
    "RICHARDSON_1",
    "RICHARDSON_2",
    "continuous_mode",
    "evaluate",
    "extrapolate_levels",
    "level_configs",
    "BatchedPolicy",
    "as_policy",
    "policy_name",
    "DRIFT_MIN_CHANGE",
    "DRIFT_MIN_COPIES",
    "DRIFT_Z",
    "MEASURED_WARMUP_MAX_GAPS",
    "WARMUP_UNFORGOTTEN",
    "Drift",
    "ScheduleHint",
    "cost_normalization",
    "drift_statistic",
    "quiet_window",
    "run_schedule",
    "schedule_measures_warmup",
]
