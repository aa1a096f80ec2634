"""Section ``torchrl``: agent-steps per second of the batched TorchRL env against the core's own rate.

The subject is :class:`~cnet_env.envs.torchrl_env.ConsensusTorchRLEnv` (R copies × N agents, pure ALOHA,
float32, every info entry on) stepped the way TorchRL's ``rollout`` and collectors step it:
``env.step_and_maybe_reset(td)`` with the actions written into the tensordict each step, so the TensorDict
traffic, ``step_mdp`` and the automatic reset at the horizon (every 1000 steps) are counted. The reference is
the ``core`` section's workload at the same shape in the same process (``ConsensusCore.step`` + ``observe()``,
rewards read). Both get the same pre-drawn sparse random actions (1 % transmit probability per agent and step,
cycled; torch tensors for the env). Goal: at least 0.5x the core at N = 6 with 1024 copies.

Needs the ``[torchrl]`` extra (skipped without it). Run alone with ``python -m benchmarks --only torchrl``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from benchmarks.batched_core import core_workload, predrawn_actions
from benchmarks.common import Figure, Section, Settings, Workload, compare

NAME = "torchrl"
TITLE = "TorchRL face: agent-steps/s of ConsensusTorchRLEnv (step_and_maybe_reset) vs the core's own"

#: (copies, N); the goal applies at the first
SHAPES: tuple[tuple[int, int], ...] = ((1024, 6), (4096, 12))
QUICK_SHAPES: tuple[tuple[int, int], ...] = ((16, 6),)
GOAL_SHAPE = (1024, 6)
GOAL_RATIO = 0.5


def torchrl_workload(n_copies: int, n_agents: int, mac: str = "aloha", seed: int = 0) -> Workload:
    """One iteration = ``step_and_maybe_reset`` of the env with the next pre-drawn actions."""
    import torch

    from cnet_env.envs.torchrl_env import GROUP, ConsensusTorchRLEnv

    env = ConsensusTorchRLEnv(n_copies, n_agents=n_agents, mac=mac)
    env.set_seed(seed)
    state: list[Any] = [env.reset(), 0]
    actions = [torch.from_numpy(a.astype(np.int64)) for a in predrawn_actions(n_copies, n_agents, seed + 1)]
    key = (GROUP, "action")

    def run(iterations: int) -> None:
        td, position = state[0], int(state[1])
        step = env.step_and_maybe_reset
        for _ in range(iterations):
            td.set(key, actions[position])
            _, td = step(td)
            position = (position + 1) % len(actions)
        state[:] = [td, position]

    return Workload(f"ConsensusTorchRLEnv({n_copies}x{n_agents}, {mac})", float(n_copies * n_agents), run)


def run(settings: Settings) -> Section:
    """Measure the env against the core at each shape of :data:`SHAPES`."""
    section = Section(NAME, TITLE)
    if section.skipped_without("torchrl", extra="torchrl"):
        return section
    for n_copies, n_agents in QUICK_SHAPES if settings.quick else SHAPES:
        subject, reference = compare(torchrl_workload(n_copies, n_agents), core_workload(n_copies, n_agents),
                                     "agent-steps/s", settings)
        figure = Figure(f"torchrl env vs core, copies = {n_copies}, N = {n_agents}", subject, reference)
        if (n_copies, n_agents) == GOAL_SHAPE:
            figure.ratio_goal(GOAL_RATIO)
        figure.extra.update(n_copies=n_copies, n_agents=n_agents,
                            us_per_step=1e6 * n_copies * n_agents / subject.median,
                            core_us_per_step=1e6 * n_copies * n_agents / reference.median)  # type: ignore[union-attr]
        section.figures.append(figure)
    return section
