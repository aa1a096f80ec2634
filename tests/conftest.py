"""Shared settings and helpers of the test suite: the channel configurations, the strict warning filter of the API
checkers, the determinism helpers, the hand-built channel scenarios' driver and per-copy counts of a policy.

Test files import them by name (``from conftest import drive``): pytest puts ``tests/`` on ``sys.path``, and the
module is the one pytest loaded, so there is one copy of each.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import cnet_env
from cnet_env import ConsensusConfig, ConsensusCore, StepResult

# Channel configurations that make every channel do its characteristic thing under random actions in a few
# hundred steps: τ = 3 steps so that ALOHA packets overlap and collisions, deferrals and refusals all happen; a
# TDMA slot of 5 steps, longer than τ (load 3/5); iid loss; a CSMA backoff of 2 steps.
CHANNEL_CONFIGS: dict[str, dict[str, Any]] = {
    "tdma": {"mac": "tdma", "tau": 0.03, "dt": 0.01, "slot": 0.05},
    "aloha": {"mac": "aloha", "tau": 0.03, "dt": 0.01},
    "slotted_aloha": {"mac": "slotted_aloha", "tau": 0.03, "dt": 0.01},
    "bernoulli": {"mac": "bernoulli", "tau": 0.03, "dt": 0.01, "loss_prob": 0.4},
    "ideal": {"mac": "ideal", "tau": 0.03, "dt": 0.01},
    "csma": {"mac": "csma", "tau": 0.03, "dt": 0.01, "backoff": 0.02},
}

# ------------------------------------------------------------------------------------------ the API checkers
# Warnings the checkers raise for the deliberately unbounded observation entries: the noise entries (e_i, e_i at
# step start) and the times since the last start/arrival have ±inf Box bounds, "probably too low/high".
EXPECTED_WARNINGS = (
    r".*m(in|ax)imum observation space value is -?infinity",
    r".*Box observation space m(in|ax)imum value is -?infinity",
)


@contextlib.contextmanager
def strict_warnings() -> Iterator[None]:
    """Turn every UserWarning (how the API checkers report problems) into an error, except the expected ones."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        for pattern in EXPECTED_WARNINGS:
            warnings.filterwarnings("ignore", message=pattern)
        # matplotlib's own warnings (rgb_array rendering imports it) are no checker's report: the oldest allowed
        # matplotlib (3.7) warns about pyparsing >= 3.3's renamed functions when it first draws text
        warnings.filterwarnings("ignore", module=r"matplotlib(\.|$)")
        yield


# ------------------------------------------------------------------------------------------------ determinism
def action_sequence(n_steps: int, n_agents: int, seed: int, prob: float = 0.2) -> np.ndarray:
    return np.random.default_rng(seed).random((n_steps, n_agents)) < prob


def run_parallel(env: cnet_env.ConsensusParallelEnv, actions: np.ndarray, seed: int | None) -> list[Any]:
    """One episode of the PettingZoo env driven by ``actions``; returns everything it handed out, in order."""
    record: list[Any] = []
    obs, infos = env.reset(seed=seed)
    record.append((obs, infos, env.state()))
    for step_actions in actions:
        out = env.step({agent: int(a) for agent, a in zip(env.possible_agents, step_actions, strict=True)})
        record.append((*out, env.state()))
        if not env.agents:
            break
    return record


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Exact (bitwise for arrays) equality of nested tuples/lists/dicts of arrays and scalars."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert type(a) is type(b) and a == b, f"{path}: {a!r} != {b!r}"


def rewards_of(record: list[Any]) -> np.ndarray:
    return np.array([entry[1]["agent_0"] for entry in record[1:]])


def run_copies(config: ConsensusConfig, n_copies: int, copy_actions: np.ndarray) -> tuple[Any, Any, Any, Any]:
    """Run ``n_copies`` copies; the first ones get ``copy_actions[:, i]``, the rest random requests.

    :return: costs ``(steps, m)``, observations ``(steps, m, N, D)``, final x ``(m, N)`` of the first m copies,
        and the noise stream's block length (internal; ``None`` if the core no longer has one)
    """
    n_steps, compared, n_agents = copy_actions.shape
    m = min(n_copies, compared)
    # whatever the other copies do must not matter
    actions = np.random.default_rng(n_copies).random((n_steps, n_copies, n_agents)) < 0.5
    actions[:, :m] = copy_actions[:, :m]
    core = ConsensusCore(config, n_copies=n_copies)
    core.reset(seed=123)
    block = getattr(getattr(core, "_noise", None), "_block", None)
    costs, observations = [], []
    for k in range(n_steps):
        result = core.step(actions[k])
        costs.append(result.cost[:m].copy())
        observations.append(core.observe()[:m])
    return np.array(costs), np.array(observations), core.x[:m].copy(), block


def assert_same_copies(a: tuple[Any, ...], b: tuple[Any, ...], m: int) -> None:
    """States and observations bitwise; costs to round-off (their row sums are BLAS products, whose rounding
    may depend on the number of rows)."""
    for i in range(m):
        np.testing.assert_allclose(a[0][:, i], b[0][:, i], rtol=1e-12, atol=0)
        np.testing.assert_array_equal(a[1][:, i], b[1][:, i])
        np.testing.assert_array_equal(a[2][i], b[2][i])


# ----------------------------------------------------------------------------- hand-built channel scenarios
Schedule = dict[int, list[int]] | Callable[[int], np.ndarray]


@dataclass
class Trace:
    """Everything recorded while driving a core; index k is step k (``obs`` has one more entry, index n_steps)."""

    results: list[StepResult] = field(default_factory=list)
    x_before: list[np.ndarray] = field(default_factory=list)
    x_after: list[np.ndarray] = field(default_factory=list)
    e_before: list[np.ndarray] = field(default_factory=list)
    increments: list[np.ndarray] = field(default_factory=list)
    obs: list[np.ndarray] = field(default_factory=list)

    def series(self, name: str) -> np.ndarray:
        """``(n_steps, R)`` (or ``(n_steps, R, N)``) array of one StepResult field over the run."""
        return np.array([getattr(r, name) for r in self.results])


def drive(core: ConsensusCore, schedule: Schedule, n_steps: int, seed: int = 0) -> Trace:
    """Reset ``core`` and step it ``n_steps`` times.

    :param core: the simulator
    :param schedule: ``{step: [agents requesting]}`` (same in every copy), or a function of the step returning
        the ``(R, N)`` request mask
    :param n_steps: number of steps
    :param seed: seed of the run
    :return: the trace
    """
    trace = Trace()
    trace.obs.append(core.reset(seed=seed))
    for k in range(n_steps):
        if callable(schedule):
            actions = np.asarray(schedule(k), dtype=bool)
        else:
            actions = np.zeros((core.n_copies, core.n_agents), dtype=bool)
            actions[:, schedule.get(k, [])] = True
        trace.x_before.append(core.x.copy())
        trace.e_before.append(core.e.copy())
        trace.results.append(core.step(actions))
        trace.increments.append(core.last_increment.copy())
        trace.x_after.append(core.x.copy())
        trace.obs.append(core.observe())
    return trace


def make_core(n_copies: int = 1, **config) -> ConsensusCore:
    defaults = {"n_agents": 3, "tau": 3.0, "dt": 1.0}
    return ConsensusCore(ConsensusConfig(**{**defaults, **config}), n_copies=n_copies)


def agents_mask(n_agents: int, *agents: int) -> np.ndarray:
    mask = np.zeros(n_agents, dtype=bool)
    mask[list(agents)] = True
    return mask


def assert_no_jump(trace: Trace, steps: range) -> None:
    """No packet arrived in ``steps``: the state moved by exactly the step's noise."""
    for k in steps:
        np.testing.assert_array_equal(trace.x_after[k], trace.x_before[k] + trace.increments[k], err_msg=f"step {k}")


def counts(trace: Trace, name: str) -> list[int]:
    return trace.series(name)[:, 0].tolist()


def events(n_steps: int, at: dict[int, int]) -> list[int]:
    """The per-step count list that is ``at[k]`` at the steps named and 0 elsewhere."""
    return [at.get(k, 0) for k in range(n_steps)]


# The scenarios start after W silent steps: x(0) = 0, so a packet sent at time 0 carries the consensus value and
# its arrival would not move anyone; after W steps of noise a (wrong) arrival would show as a jump.
W = 4


# ------------------------------------------------------------------------------------------ per-copy counts
def per_copy_counts(policy, config: ConsensusConfig, n_copies: int, warmup: int, steps: int, seed: int):
    """Run ``policy`` on the core; return per-copy (starts, deliveries, losses) after the warm-up."""
    core = ConsensusCore(config, n_copies)
    obs = core.reset(seed=seed)
    policy.reset(config, n_copies, seed + 1)
    starts = np.zeros(n_copies)
    deliveries = np.zeros(n_copies)
    losses = np.zeros(n_copies)
    for k in range(warmup + steps):
        result = core.step(policy.act(obs))
        obs = core.observe()
        if k >= warmup:
            starts += result.starts
            deliveries += result.deliveries
            losses += result.losses
    return starts, deliveries, losses
