"""Section ``core``: agent-steps per second of :class:`~cnet_env.sim.core.ConsensusCore` against the arithmetic floor.

The subject is one batched step of R copies × N agents on pure ALOHA, observations (``observe()``) and
rewards included, with pre-drawn sparse random actions (1 % transmit probability per agent and step, cycled).

The reference is the floor of any simulator of this model: drawing the same number of Gaussian increments
with one ``numpy.random.Generator.standard_normal`` call into a preallocated buffer, adding them to the states
and computing the centred quadratic form xᵀLx of every copy. The core additionally keeps per-copy random
streams, the channel, the packets in flight, the bridge cost and nine observation entries, so it cannot
reach the floor; the goal is at least 0.25x of it.

The helpers here are shared with the ``scaling`` section and the profiler.
"""

from __future__ import annotations

import numpy as np

from benchmarks.common import Figure, Section, Settings, Workload, compare
from cnet_env.policies import EventTriggeredCarrierSense
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore

NAME = "core"
TITLE = "Batched core: agent-steps/s of ConsensusCore (aloha, observe + rewards) vs the noise + xᵀLx floor"

SHAPES: tuple[tuple[int, int], ...] = ((4096, 12), (256, 72))
QUICK_SHAPES: tuple[tuple[int, int], ...] = ((32, 12), (8, 72))
GOAL_RATIO = 0.25
TRANSMIT_PROBABILITY = 0.01
#: pre-drawn action arrays are cycled; capped in bytes so R = 4096, N = 72 stays small
_PREDRAWN_BYTES = 8 << 20
_MAX_PREDRAWN = 64


def predrawn_actions(n_copies: int, n_agents: int, seed: int) -> np.ndarray:
    """``(P, R, N)`` bool actions, 1 % transmit probability, drawn before timing (P up to 64, ≤ 8 MiB)."""
    count = int(max(1, min(_MAX_PREDRAWN, _PREDRAWN_BYTES // (n_copies * n_agents))))
    return np.random.default_rng(seed).random((count, n_copies, n_agents)) < TRANSMIT_PROBABILITY


def core_workload(n_copies: int, n_agents: int, mac: str = "aloha", seed: int = 0) -> Workload:
    """One iteration = ``step(actions)`` + ``observe()`` of a fresh core, rewards read from the step result."""
    return config_workload(ConsensusConfig(n_agents=n_agents, mac=mac), n_copies,
                           f"ConsensusCore({n_copies}x{n_agents}, {mac})", seed)


def config_workload(config: ConsensusConfig, n_copies: int, label: str, seed: int = 0) -> Workload:
    """:func:`core_workload` for any system (e.g. one on a general graph), named ``label``."""
    n_agents = config.n_agents
    core = ConsensusCore(config, n_copies)
    core.reset(seed=seed)
    actions = predrawn_actions(n_copies, n_agents, seed + 1)
    cursor = [0]

    def run(iterations: int) -> None:
        step, observe = core.step, core.observe
        position = cursor[0]
        for _ in range(iterations):
            result = step(actions[position])
            observe()
            _ = result.reward
            position = (position + 1) % len(actions)
        cursor[0] = position

    return Workload(label, float(n_copies * n_agents), run)


def floor_workload(n_copies: int, n_agents: int, dt: float = 0.01, seed: int = 0) -> Workload:
    """One iteration = draw R×N standard normals (one Generator call), x += √dt·noise, centred xᵀLx per copy."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n_copies, n_agents))
    noise = np.empty((n_copies, n_agents))
    sqrt_dt = float(np.sqrt(dt))

    def run(iterations: int) -> None:
        for _ in range(iterations):
            rng.standard_normal(out=noise)
            np.multiply(noise, sqrt_dt, out=noise)
            np.add(x, noise, out=x)
            centred = x - x.mean(axis=1, keepdims=True)
            _ = n_agents * np.einsum("ij,ij->i", centred, centred)  # xᵀLx = N·|x − x̄|²

    return Workload(f"floor: normals + xᵀLx ({n_copies}x{n_agents})", float(n_copies * n_agents), run)


def et_cs_workload(label: str, config: ConsensusConfig, n_copies: int, steps: int, backoff: float) -> Workload:
    """One iteration = a fresh core of ``n_copies`` copies stepped ``steps`` times with ET-CS (Δ = 0.75) deciding,
    seeded by the iteration's index: the cheapest threshold rule's cost on the core (``search``, ``learner``)."""

    def run(iterations: int) -> None:
        for i in range(iterations):
            policy = EventTriggeredCarrierSense(0.75, backoff)
            core = ConsensusCore(config, n_copies)
            obs = core.reset(seed=i)
            policy.reset(config, n_copies, i)
            for _ in range(steps):
                core.step(policy.act(obs))
                obs = core.observe()

    return Workload(label, n_copies * config.n_agents * steps, run)


def run(settings: Settings) -> Section:
    """Measure the core against the floor at each shape of :data:`SHAPES`."""
    section = Section(NAME, TITLE)
    for n_copies, n_agents in QUICK_SHAPES if settings.quick else SHAPES:
        subject, reference = compare(core_workload(n_copies, n_agents), floor_workload(n_copies, n_agents),
                                     "agent-steps/s", settings)
        figure = Figure(f"core, copies = {n_copies}, N = {n_agents}", subject, reference).ratio_goal(GOAL_RATIO)
        us_per_step = 1e6 * n_copies * n_agents / subject.median
        figure.extra.update(n_copies=n_copies, n_agents=n_agents, us_per_step=us_per_step)
        section.figures.append(figure)
    return section
