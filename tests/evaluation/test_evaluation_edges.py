"""Edges of the one evaluation function (issue 10, items 13, 14 and 21).

* A load so low that one event takes longer than any run is refused at the point's construction with an error
  naming ``rho``, before anything is allocated (it used to ask numpy for 209 GiB).
* ``max_steps`` is exact, also where a chunk of the stopping rule is longer.
* A policy that never transmits: the run stops at its cap with a warning saying the target was missed, and the
  result's rates with nothing counted are ``None`` in ``as_dict`` (JSON ``null``), never NaN.
* ``evaluate("et", config)``: a ``TypeError`` that says what a policy is and how to score a baseline by name.
* ``progress=True`` draws a bar for a run that looks long, and calls a callable after every block.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cnet_env.evaluation import evaluate, evaluate_on_grid
from cnet_env.experiments.sweeps import MAX_STEPS_PER_EVENT, build_point
from cnet_env.policies import EventTriggered
from cnet_env.sim.config import ConsensusConfig


class Silent:
    """A policy that never transmits (e.g. a learned one after a too-short training run)."""

    def reset(self, config, n_copies, seed=None):
        self.shape = (n_copies, config.n_agents)

    def act(self, obs):
        return np.zeros(self.shape, dtype=bool)


def test_a_load_too_low_for_any_run_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"rho=1e-09 .*MAX_STEPS_PER_EVENT"):
        build_point("et", "aloha", 3, 1e-9)
    with pytest.raises(ValueError, match="rho="):
        build_point("et", "aloha", 3, 1e-9, grid=True)
    assert MAX_STEPS_PER_EVENT == 10**6
    build_point("et", "aloha", 3, 0.01)  # a low but feasible load is fine


def test_max_steps_is_exact_even_below_one_chunk() -> None:
    config = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.01)
    with pytest.warns(RuntimeWarning, match="not reached"):
        result = evaluate_on_grid(EventTriggered(0.5), config, n_copies=4, max_steps=123, chunk_steps=1000,
                                  target_rel_stderr=1e-9)
    assert result.steps == 123
    with pytest.warns(RuntimeWarning):
        result = evaluate_on_grid(EventTriggered(0.5), config, n_copies=4, max_steps=250, chunk_steps=100,
                                  target_rel_stderr=1e-9)
    assert result.steps == 250  # two whole chunks and a part


def test_a_silent_policy_stops_at_its_cap_with_a_warning_and_null_rates() -> None:
    config = ConsensusConfig(n_agents=3, mac="aloha", tau=0.1, dt=0.01)
    with pytest.warns(RuntimeWarning, match=r"not reached within max_steps=2000 .*load 0"):
        result = evaluate(Silent(), config, n_copies=8, max_steps=2000, target_rel_stderr=1e-6)
    assert result.steps == 2000 and result.load == 0.0
    assert math.isnan(result.loss_rate)  # nothing came due: no rate
    as_dict = result.as_dict()
    assert as_dict["loss_rate"] is None and as_dict["collision_rate"] is None
    json.dumps(as_dict, allow_nan=False)  # strict JSON


def test_a_baseline_name_is_not_a_policy() -> None:
    config = ConsensusConfig(n_agents=3, mac="aloha")
    with pytest.raises(TypeError, match=r"policy must be a BatchedPolicy .*'et'.*build_point"):
        evaluate("et", config)
    with pytest.raises(TypeError, match="config must be a ConsensusConfig"):
        evaluate(EventTriggered(1.0), {"n_agents": 3}, grid=True)


def test_progress_callable_is_called_after_every_block_and_true_is_accepted() -> None:
    config = ConsensusConfig(n_agents=2, mac="aloha", tau=0.1, dt=0.01)
    seen: list[int] = []
    with pytest.warns(RuntimeWarning):
        evaluate_on_grid(EventTriggered(0.5), config, n_copies=4, max_steps=300, chunk_steps=100,
                         target_rel_stderr=1e-9, progress=seen.append)
    assert seen == [100, 200, 300]
    with pytest.warns(RuntimeWarning):
        evaluate_on_grid(EventTriggered(0.5), config, n_copies=4, max_steps=300, chunk_steps=100,
                         target_rel_stderr=1e-9, progress=True)
