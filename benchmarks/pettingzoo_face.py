"""Section ``pettingzoo``: parallel steps per second of ``cnet_env.parallel_env`` against a minimal ParallelEnv.

The reference is the cheapest honest PettingZoo environment of the same shape, written here: N agents,
``Discrete(2)`` actions, a ``Box(9,)`` float32 observation each, dicts in and out (observations, rewards,
terminations, truncations, infos), a handful of numpy operations per step and truncation at ``max_cycles``. The
ratio tells how much of a user's step budget the simulator itself costs beyond the unavoidable dict traffic of
the PettingZoo API. Goal: at least 0.5x the minimal env at N = 12 and N = 72.

Both envs get the same pre-drawn random actions (Python ints in dicts, 1 % transmit probability, cycled), and
both are reset when their episode ends, so reset cost is included at the same rate (every ``max_cycles`` steps).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

import cnet_env
from benchmarks.common import Figure, Section, Settings, Workload, compare

NAME = "pettingzoo"
TITLE = "PettingZoo face: parallel steps/s of cnet_env.parallel_env vs a minimal ParallelEnv"

AGENT_COUNTS: tuple[int, ...] = (2, 12, 72)
#: N at which the goal applies (N = 2 is reported for the record: there the per-step constant cost dominates)
GOAL_AGENT_COUNTS: tuple[int, ...] = (12, 72)
GOAL_RATIO = 0.5
TRANSMIT_PROBABILITY = 0.01
N_PREDRAWN = 256
MAX_CYCLES = 1000


class MinimalParallelEnv(ParallelEnv):
    """The least a PettingZoo ParallelEnv of this shape must do per step (the benchmark's reference).

    Random-walk states, an observation built from them, a quadratic team reward, no channel.

    :param n_agents: number of agents
    :param max_cycles: episode length (truncation)
    :param dt: noise scale: increments have variance ``dt``
    """

    metadata = {"name": "minimal_parallel_v0", "render_modes": []}

    def __init__(self, n_agents: int, max_cycles: int = MAX_CYCLES, dt: float = 0.01) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.max_cycles = max_cycles
        self._sqrt_dt = float(np.sqrt(dt))
        self._n = n_agents
        self._rng = np.random.default_rng(0)
        self._x = np.zeros(n_agents)
        self._t = 0

    @functools.cache  # noqa: B019 (one env per benchmark; the cache is the PettingZoo idiom)
    def observation_space(self, agent: str) -> spaces.Box:
        """``Box(9,)`` float32."""
        return spaces.Box(-np.inf, np.inf, (9,), np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        """``Discrete(2)``."""
        return spaces.Discrete(2)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Zero state, all agents alive."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = self.possible_agents[:]
        self._x[:] = 0.0
        self._t = 0
        obs = np.zeros((self._n, 9), dtype=np.float32)
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        """Noise step, an action-dependent jump, observation and reward: a few numpy operations."""
        agents = self.agents
        act = np.fromiter((actions[a] for a in agents), dtype=np.float64, count=self._n)
        self._x += self._rng.standard_normal(self._n) * self._sqrt_dt
        centred = self._x - self._x.mean()
        self._x -= 0.5 * act * centred  # a transmitting agent moves half-way to the mean
        self._t += 1
        obs = np.empty((self._n, 9), dtype=np.float32)
        obs[:, 0] = centred
        obs[:, 1] = act
        obs[:, 2:] = self._t
        reward = -float(centred @ centred)
        truncated = self._t >= self.max_cycles
        observations = {a: obs[i] for i, a in enumerate(agents)}
        rewards = dict.fromkeys(agents, reward)
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, truncated)
        infos: dict[str, dict[str, Any]] = {a: {} for a in agents}
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


def predrawn_actions(agents: list[str], count: int, seed: int) -> list[dict[str, int]]:
    """``count`` joint actions as PettingZoo action dicts (Python ints 0/1), drawn before any timing."""
    rng = np.random.default_rng(seed)
    draws = rng.random((count, len(agents))) < TRANSMIT_PROBABILITY
    return [{a: int(v) for a, v in zip(agents, row, strict=True)} for row in draws]


def stepping_workload(env: ParallelEnv, label: str, actions: list[dict[str, int]]) -> Workload:
    """A workload stepping ``env`` with the cycled ``actions``, resetting it whenever its episode ended."""
    env.reset(seed=0)
    cursor = [0]

    def run(iterations: int) -> None:
        step, reset = env.step, env.reset
        position = cursor[0]
        for _ in range(iterations):
            if not env.agents:
                reset()
            step(actions[position])
            position = (position + 1) % len(actions)
        cursor[0] = position

    return Workload(label, 1.0, run)


def run(settings: Settings) -> Section:
    """Measure steps/s for each N of :data:`AGENT_COUNTS` (N = 2 and 12 only when quick)."""
    section = Section(NAME, TITLE)
    counts = (2, 12) if settings.quick else AGENT_COUNTS
    for n_agents in counts:
        ours = cnet_env.parallel_env(n_agents=n_agents, mac="aloha", max_cycles=MAX_CYCLES)
        minimal = MinimalParallelEnv(n_agents, max_cycles=MAX_CYCLES)
        actions = predrawn_actions(ours.possible_agents, N_PREDRAWN, seed=n_agents)
        subject, reference = compare(stepping_workload(ours, f"cnet_env.parallel_env(N={n_agents}, aloha)", actions),
                                     stepping_workload(minimal, f"minimal ParallelEnv(N={n_agents})", actions),
                                     "steps/s", settings)
        figure = Figure(f"parallel env, N = {n_agents}", subject, reference)
        if n_agents in GOAL_AGENT_COUNTS:
            figure.ratio_goal(GOAL_RATIO)
        figure.extra["n_agents"] = n_agents
        figure.extra["agent_steps_per_s"] = subject.median * n_agents
        section.figures.append(figure)
    return section
