"""``run_point``'s ``min_gaps`` and ``chunk_gaps``: the event-by-event answer's own settings (the least gaps measured
per copy, and those between checks of the stopping rule), passed through ``evaluate`` to the simulation; refused
with a clear error for a point answered on grids, and out of range at the call."""

from __future__ import annotations

import pytest

from cnet_env.evaluation import evaluate
from cnet_env.experiments.sweeps import build_point, run_point


@pytest.mark.parametrize(("policy", "mac"), [("et", "aloha"), ("et", "bernoulli"), ("et", "slotted_aloha"),
                                             ("et_cs", "aloha")])
def test_an_event_run_measures_whole_chunks_up_to_its_minimum(policy: str, mac: str) -> None:
    # a target that the first chunk meets: the run stops at the first check at or past min_gaps
    point = build_point(policy, mac, 3, 0.3)
    record = run_point(point, seed=0, n_copies=16, target_rel_stderr=10.0, min_gaps=96, chunk_gaps=32)
    assert record["time_model"] == "event"
    assert record["events"] == 96
    default = run_point(point, seed=0, n_copies=16, target_rel_stderr=10.0, chunk_gaps=32)
    assert default["events"] > 96  # the simulation's own minimum is larger


def test_gap_settings_are_refused_for_a_point_on_grids() -> None:
    for point in (build_point("tt", "tdma", 3, 0.3), build_point("et", "aloha", 3, 0.3, grid=True)):
        with pytest.raises(ValueError, match="min_gaps is a setting of an event-by-event answer"):
            run_point(point, seed=0, n_copies=16, min_gaps=64)
        with pytest.raises(ValueError, match="chunk_gaps is a setting of an event-by-event answer"):
            run_point(point, seed=0, n_copies=16, chunk_gaps=64)


@pytest.mark.parametrize(("key", "value", "error"), [("min_gaps", 0, ValueError), ("chunk_gaps", -3, ValueError),
                                                     ("min_gaps", 2.5, TypeError), ("chunk_gaps", True, TypeError)])
def test_gap_settings_out_of_range_name_the_parameter(key: str, value: object, error: type[Exception]) -> None:
    point = build_point("et", "aloha", 3, 0.3)
    with pytest.raises(error, match=key):
        evaluate(point.make_policy(), point.config, n_copies=16, **{key: value})
