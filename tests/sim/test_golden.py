"""The architecture rework changed no behaviour: every old channel reproduces its pinned trajectories.

``tests/sim/golden/trajectories.npz`` was written by ``tests/sim/golden/make_golden.py`` on the commit before the
channel interface, the recorders and the topology seam existed. Here the same seeds and actions run on the current
code: observations, global states, costs, rewards, counters, per-agent masks, the estimator's records (now from
:class:`~cnet_env.evaluation.estimators.SymmetrizedRecorder`) and the PettingZoo infos must match them.

What "match" means (:func:`assert_matches_golden`):

* discrete arrays (counters, flags, masks, gaps: integer and boolean dtypes) are pinned **exactly**: a flipped
  counter or one decision taken differently is a change of behaviour;
* floating-point arrays are pinned to :data:`FLOAT_ULPS` units in the last place. The file was written on one CPU;
  numpy picks its summation kernels (SSE, AVX2, AVX-512: pairwise blocks of different widths) by the CPU it runs
  on, so a sum such as xᵀLx can differ in the last bits between an Intel Xeon and an AMD EPYC (seen: 1.4e-17 on a
  step cost of 0.06, 2-4 ulps) while every decision, and so every discrete array, stays the same. The bound is
  ``FLOAT_ULPS`` ulps of the entry itself plus ``FLOAT_ULPS`` ulps of the array's largest entry: a reordered sum
  errs relative to the size of its terms, not of its result, which matters where terms cancel (a cost near
  consensus). Anything a change of behaviour does (one more jump, another noise draw) moves values by many
  orders of magnitude more than that.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from cnet_env import ConsensusConfig, ConsensusCore
from cnet_env.evaluation.estimators import SymmetrizedRecorder

GOLDEN = Path(__file__).with_name("golden")
_spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)  # type: ignore[union-attr]
REFERENCE = np.load(GOLDEN / "trajectories.npz")

#: Units in the last place a pinned float may move by (module docstring): 4 ulps were seen between two CPUs.
FLOAT_ULPS = 16


def assert_matches_golden(actual: np.ndarray, expected: np.ndarray, err_msg: str) -> None:
    """Discrete arrays exactly; floating-point arrays to :data:`FLOAT_ULPS` ulps (entry's own plus array's largest).

    :param actual: the array the current code computed
    :param expected: the pinned array
    :param err_msg: what to name in the failure
    """
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, (
        f"{err_msg}: {actual.dtype}{actual.shape} against pinned {expected.dtype}{expected.shape}")
    if expected.dtype.kind != "f":
        np.testing.assert_array_equal(actual, expected, err_msg=err_msg)
        return
    assert np.array_equal(np.isfinite(actual), np.isfinite(expected)), f"{err_msg}: non-finite entries moved"
    finite = np.isfinite(expected)
    np.testing.assert_array_equal(actual[~finite], expected[~finite], err_msg=err_msg)
    magnitude = np.abs(expected[finite])
    scale = magnitude.max(initial=0.0)
    bound = FLOAT_ULPS * (np.spacing(magnitude) + np.spacing(expected.dtype.type(scale)))
    excess = np.abs(actual[finite] - expected[finite]) - bound
    assert not (excess > 0).any(), (
        f"{err_msg}: {(excess > 0).sum()} entries beyond {FLOAT_ULPS} ulps, the largest by {excess.max():.3g}")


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
def test_core_and_records_match_the_pinned_run(mac: str) -> None:
    run = core_run(mac)
    for key, value in run.items():
        group = "sym" if key in make_golden.RECORD_FIELDS + ("backlog",) else "core"
        assert_matches_golden(value, REFERENCE[f"{mac}/{group}/{key}"], err_msg=f"{mac}: {key}")
    # the pinned run exercised the channel (starts, losses or refusals all happen in it)
    assert run["starts"].sum() > 0 and (run["losses"].sum() > 0 or mac in ("ideal", "tdma"))


@pytest.mark.parametrize("mac", sorted(make_golden.CHANNELS))
def test_pettingzoo_episode_matches_the_pinned_run(mac: str) -> None:
    run = make_golden.env_run(mac)
    assert set(run) == {key.split("/")[-1] for key in REFERENCE if key.startswith(f"{mac}/env/")}
    for key, value in run.items():
        assert_matches_golden(value, REFERENCE[f"{mac}/env/{key}"], err_msg=f"{mac}: {key}")


# The comparison itself must be able to fail where behaviour changed, and pass where only the last bits moved.

def _pinned_floats() -> list[str]:
    return [key for key in REFERENCE if REFERENCE[key].dtype.kind == "f" and np.abs(REFERENCE[key]).max() > 0]


@pytest.mark.parametrize("key", ["aloha/env/reward", "tdma/core/cost", "bernoulli/core/obs", "ideal/sym/backlog"])
def test_a_float_one_ulp_off_still_matches(key: str) -> None:
    expected = REFERENCE[key]
    for direction in (np.inf, -np.inf):
        moved = np.nextafter(expected, expected.dtype.type(direction))  # every entry one ulp away
        assert_matches_golden(moved, expected, err_msg=key)


def test_every_pinned_float_array_tolerates_a_few_ulps_and_refuses_more() -> None:
    for key in _pinned_floats():
        expected = REFERENCE[key]
        assert_matches_golden(expected + 4 * np.spacing(expected), expected, err_msg=key)
        largest = np.unravel_index(np.argmax(np.abs(expected)), expected.shape)
        changed = expected.copy()
        # 1000 ulps (2e-13 relative in float64): far below any behavioural change, far above the bound (32 ulps there)
        changed[largest] += 1000 * np.spacing(changed[largest])
        with pytest.raises(AssertionError):
            assert_matches_golden(changed, expected, err_msg=key)


@pytest.mark.parametrize("key", ["aloha/core/collisions", "tdma/core/refusals", "slotted_aloha/env/info_losses",
                                 "bernoulli/core/lost", "aloha/sym/start_gap"])
def test_a_flipped_discrete_entry_fails(key: str) -> None:
    expected = REFERENCE[key]
    changed = expected.copy()
    flat = changed.reshape(-1)
    flat[flat.size // 2] = ~flat[flat.size // 2] if changed.dtype == bool else flat[flat.size // 2] + 1
    with pytest.raises(AssertionError):
        assert_matches_golden(changed, expected, err_msg=key)
