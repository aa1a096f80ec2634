"""The slow tests' comparison of an event-by-event answer with the grids (tests/evaluation/test_event_carrier_sense.py,
tests/evaluation/test_event_csma.py): a helper module, not a test file."""

from __future__ import annotations

import math
from typing import Any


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
