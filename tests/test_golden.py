"""The architecture rework changed no behaviour: every old channel reproduces its pinned trajectories bit for bit.

``tests/golden/trajectories.npz`` was written by ``tests/golden/make_golden.py`` on the commit before the channel
interface, the recorders and the topology seam existed. Here the same seeds and actions run on the current
code: observations, global states, costs, rewards, counters, per-agent masks, the estimator's records (now from
:class:`~cnet_env.estimators.SymmetrizedRecorder`) and the PettingZoo infos must be identical (exact equality,
not a tolerance: the same float operations in the same order).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from cnet_env import ConsensusConfig, ConsensusCore
from cnet_env.estimators import SymmetrizedRecorder

GOLDEN = Path(__file__).with_name("golden")
_spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)  # type: ignore[union-attr]
REFERENCE = np.load(GOLDEN / "trajectories.npz")


def core_run(mac: str) -> dict[str, np.ndarray]:
    """The generator's core run, with the estimator records taken from an attached recorder."""
    recorder = SymmetrizedRecorder()
    config = ConsensusConfig(n_agents=make_golden.N_AGENTS, comm_cost=0.3, **make_golden.CHANNELS[mac])
    core = ConsensusCore(config, make_golden.N_COPIES, recorders=[recorder])
    out: dict[str, list] = {"obs": [core.reset(seed=123)], "state": [core.state()]}
    for actions in make_golden.core_actions(mac):
        result = core.step(actions)
        out["obs"].append(core.observe())
        out["state"].append(core.state())
        for name in make_golden.CORE_FIELDS:
            out.setdefault(name, []).append(np.array(getattr(result, name)))
        for name in make_golden.RECORD_FIELDS:
            out.setdefault(name, []).append(np.array(getattr(recorder.last, name)))
        out.setdefault("backlog", []).append(recorder.backlog.copy())
    return {key: np.stack(values) for key, values in out.items()}


@pytest.mark.parametrize("mac", sorted(make_golden.CHANNELS))
def test_core_and_records_are_bit_identical(mac: str) -> None:
    run = core_run(mac)
    for key, value in run.items():
        group = "sym" if key in make_golden.RECORD_FIELDS + ("backlog",) else "core"
        expected = REFERENCE[f"{mac}/{group}/{key}"]
        assert value.dtype == expected.dtype and value.shape == expected.shape, key
        np.testing.assert_array_equal(value, expected, err_msg=f"{mac}: {key}")
    # the pinned run exercised the channel (starts, losses or refusals all happen in it)
    assert run["starts"].sum() > 0 and (run["losses"].sum() > 0 or mac in ("ideal", "tdma"))


@pytest.mark.parametrize("mac", sorted(make_golden.CHANNELS))
def test_pettingzoo_episode_is_bit_identical(mac: str) -> None:
    run = make_golden.env_run(mac)
    for key, value in run.items():
        np.testing.assert_array_equal(value, REFERENCE[f"{mac}/env/{key}"], err_msg=f"{mac}: {key}")
