"""Section ``learner``: the batched PPO's learning throughput (``training.train --algo ppo``) beside the core's own
rate and SB3 PPO's, in the same process, at N = 6.

Subject: :meth:`training.batched_ppo.BatchedPPO.iterate` with ``training.train``'s defaults (512 copies, 64 steps
per rollout, 4 epochs): one rollout of the relaxed rule on the core and one update (GAE, the clipped surrogate of
TorchRL's ClipPPOLoss on the decisions that matter, the critic's fit), counted in agent-steps per second of wall
time, updates included. References: the same core and copies stepped with the paper's ET-CS deciding (the cheapest
threshold rule: the core's own rate, as the ``search`` section measures it), and SB3 PPO on
:class:`~cnet_env.envs.vec_env.ConsensusVecEnv` with its training defaults (64 copies, rollout and update).
Goals: the learner at least 0.1× the core, and at least 10× SB3 PPO.
"""

from __future__ import annotations

from dataclasses import dataclass

from benchmarks.batched_core import et_cs_workload
from benchmarks.common import Figure, Section, Settings, Workload, compare, module_available, torch_threads
from cnet_env.experiments.cli import config_kwargs
from cnet_env.sim.config import ConsensusConfig

NAME = "learner"
TITLE = "Learner: batched PPO's agent-steps/s (updates included) vs the core and vs SB3 PPO"

#: The learner's rate over the core's, at least.
GOAL_CORE = 0.1
#: The learner's rate over SB3 PPO's, at least.
GOAL_SB3 = 10.0


@dataclass(frozen=True)
class LearnerBenchConfig:
    """The system and the learner's sizes (training.train's defaults for --algo ppo)."""

    n_agents: int = 6
    """Agents N."""
    copies: int = 512
    """Copies R (--ppo-copies)."""
    steps: int = 64
    """Steps per rollout (--ppo-steps)."""
    ppo_copies: int = 64
    """SB3 PPO's copies (--n-copies)."""


def run(settings: Settings) -> Section:
    """Measure the section (see the module docstring)."""
    section = Section(NAME, TITLE)
    if section.skipped_without("torchrl", "tensordict", "cma", extra="train"):
        return section
    from training.batched_ppo import BatchedPPO, LearnerOptions

    bench = LearnerBenchConfig(copies=16, steps=8) if settings.quick else LearnerBenchConfig()
    config = ConsensusConfig(n_agents=bench.n_agents, mac="aloha")
    repeats = 1 if settings.quick else 3
    with torch_threads(1):  # training.train's default --torch-threads
        # the price is given: its measurements (a calibration and two short runs, at the start and twice more)
        # are a fixed cost per run, not the learner's rate
        learner = BatchedPPO(config, LearnerOptions(copies=bench.copies, steps=bench.steps, price=1.0), 0.6, 0,
                             10_000)
        learner.iterate()  # warm-up

        def learn(iterations: int) -> None:
            for _ in range(iterations):
                learner.iterate()

        ppo = Workload("batched PPO (rollout + update)", learner.agent_steps_per_iteration, learn)
        core = et_cs_workload("same core and copies, ET-CS deciding", config, bench.copies, bench.steps, 0.0)
        subject, core_timing = compare(ppo, core, "agent-steps/s", settings, repeats=repeats)
    shape = f"N={bench.n_agents}, {bench.copies} copies x {bench.steps} steps"
    section.figures.append(Figure(f"batched PPO vs the core ({shape})", subject, core_timing).ratio_goal(GOAL_CORE))
    if module_available("stable_baselines3"):
        sb3 = sb3_ppo_workload(config, bench.ppo_copies, settings.quick)
        with torch_threads(1):
            subject2, sb3_timing = compare(ppo, sb3, "agent-steps/s", settings, repeats=repeats)
        name = f"batched PPO vs SB3 PPO (N={bench.n_agents}, {bench.ppo_copies} copies for SB3)"
        section.figures.append(Figure(name, subject2, sb3_timing).ratio_goal(GOAL_SB3))
    return section


def sb3_ppo_workload(config: ConsensusConfig, copies: int, quick: bool) -> Workload:
    """SB3 PPO on ConsensusVecEnv with training.train's --algo sb3_ppo defaults: one rollout and update per
    iteration, after a warm-up one (timed alternately with the learner, so that both see the same load).

    :param config: the system
    :param copies: the VecEnv's copies (4 when quick)
    :param quick: tiny sizes
    """
    from stable_baselines3 import PPO

    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(4 if quick else copies, **config_kwargs(config))
    n_steps = 8 if quick else 64
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=64 if quick else 2048, n_epochs=4, device="cpu", seed=0,
                verbose=0)
    rollout = n_steps * env.num_envs
    model.learn(rollout)  # warm-up

    def learn(iterations: int) -> None:
        for _ in range(iterations):
            model.learn(rollout, reset_num_timesteps=False)

    return Workload("SB3 PPO on ConsensusVecEnv (rollout + update)", rollout, learn)
