"""Section ``search``: the search's agent-steps/s (``training.train --algo search``) beside the core's own rate,
and PPO's learning throughput beside both.

Subject: one generation's scoring, :func:`training.search.population_scores`: a population of P candidate
:class:`~cnet_env.policies.shaped.ShapedThreshold` rules, C copies each, on one
:class:`~cnet_env.sim.core.ConsensusCore` of P·C copies (the rule's thresholds, bridge tests and carrier-sense memory
per copy, common random numbers).

Reference: the same core, the same P·C copies and steps, with the paper's ET-CS (one scalar Δ) deciding: what the
rule's per-copy parameters cost on top of the cheapest threshold rule. Beside them, PPO's agent-steps/s on the
same system (SB3 on :class:`~cnet_env.envs.vec_env.ConsensusVecEnv`, rollout and update, the training defaults): the
throughput a learner gets from the same core when it must also run a network and its gradient.
Goal: the search's rate at least half the reference's (the population costs about one core run). Also: the same
generation cut into 2 slices on 2 local worker processes against 1 (``--search-workers``; the ratio is the speedup,
at most the cores free), with generations 4× longer so that the workers' start is a small part of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from benchmarks.batched_core import et_cs_workload
from benchmarks.common import Figure, Section, Settings, Workload, compare, module_available, torch_threads
from benchmarks.learner import sb3_ppo_workload
from cnet_env.policies.shaped import ShapedThreshold
from cnet_env.sim.config import ConsensusConfig

NAME = "search"
TITLE = "Search: population scoring agent-steps/s vs the core under ET-CS; PPO's learning rate beside it"

GOAL_RATIO = 0.5


@dataclass(frozen=True)
class SearchBenchConfig:
    """System and population of the search benchmark (the search's defaults)."""

    n_agents: int = 6
    """Agents N."""
    population: int = 16
    """Candidates P."""
    copies_per_candidate: int = 32
    """Copies C per candidate."""
    steps: int = 200
    """Steps per timed iteration (of the whole population)."""
    ppo_copies: int = 64
    """PPO's copies (training.train's default)."""


def run(settings: Settings) -> Section:
    """Measure the section (see the module docstring)."""
    section = Section(NAME, TITLE)
    if section.skipped_without("cma", extra="train"):
        return section
    from training.search import population_scores

    bench = SearchBenchConfig(steps=20, population=4, copies_per_candidate=4) if settings.quick else SearchBenchConfig()
    config = ConsensusConfig(n_agents=bench.n_agents, mac="aloha")
    n_copies = bench.population * bench.copies_per_candidate
    rng = np.random.default_rng(0)
    params = rng.normal(scale=0.1, size=(bench.population, ShapedThreshold(0.0).n_params))
    params[:, 0] += math.log(0.75)
    agent_steps = n_copies * bench.n_agents * bench.steps
    repeats = 1 if settings.quick else 3

    def search_generation(iterations: int) -> None:
        for i in range(iterations):
            population_scores(config, params, 0.02, copies=bench.copies_per_candidate, warmup_steps=0,
                              measure_steps=bench.steps, seed=i)

    subject, reference = compare(Workload("search generation (ShapedThreshold population)", agent_steps,
                                          search_generation),
                                 et_cs_workload("same core, ET-CS deciding", config, n_copies, bench.steps, 0.02),
                                 "agent-steps/s", settings, repeats=repeats)
    shape = f"N={bench.n_agents}, {bench.population}x{bench.copies_per_candidate} copies"
    section.figures.append(Figure(f"search scoring vs the core ({shape})", subject, reference).ratio_goal(GOAL_RATIO))

    # the population in 2 slices on 2 local worker processes against the same 2 slices in this process: what
    # --search-workers 2 buys (the same answer; tests/experiments/test_ray_backends.py)
    from training.search import sharded_scores

    def sliced(workers: int) -> Workload:
        def body(iterations: int) -> None:
            for i in range(iterations):
                sharded_scores(config, params, 0.02, shards=2, workers=workers, copies=bench.copies_per_candidate,
                               warmup_steps=0, measure_steps=bench.steps * 4, seed=i)
        return Workload(f"search generation, 2 slices, {workers} worker process{'es' if workers > 1 else ''}",
                        4 * agent_steps, body)

    two, one = compare(sliced(2), sliced(1), "agent-steps/s", settings, repeats=repeats)
    section.figures.append(Figure("search on 2 local workers vs 1 (--search-workers)", two, one))

    if module_available("stable_baselines3") and module_available("torch"):
        with torch_threads(1):
            ppo = sb3_ppo_workload(config, bench.ppo_copies, settings.quick).timing("agent-steps/s", repeats,
                                                                                    "SB3 PPO on ConsensusVecEnv")
        section.figures.append(Figure(f"PPO learning (N={bench.n_agents}, {bench.ppo_copies} copies, rollout + update)",
                                      ppo))
        section.notes.append(f"search / PPO agent-steps/s: {subject.median / ppo.median:.1f}x")
    return section
