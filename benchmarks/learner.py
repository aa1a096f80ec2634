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

from benchmarks.common import Figure, Goal, Section, Settings, Workload, compare, module_available
from cnet_env.experiments.cli import config_kwargs
from cnet_env.policies import EventTriggeredCarrierSense
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore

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
    if not (module_available("torchrl") and module_available("tensordict") and module_available("cma")):
        section.status = "skipped: torchrl, tensordict or cma is not installed (pip install -e '.[train]')"
        return section
    import torch

    from training.batched_ppo import BatchedPPO, LearnerOptions

    bench = LearnerBenchConfig(copies=16, steps=8) if settings.quick else LearnerBenchConfig()
    config = ConsensusConfig(n_agents=bench.n_agents, mac="aloha")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # training.train's default --torch-threads
    try:
        # the price is given: its measurements (a calibration and two short runs, at the start and twice more)
        # are a fixed cost per run, not the learner's rate
        learner = BatchedPPO(config, LearnerOptions(copies=bench.copies, steps=bench.steps, price=1.0), 0.6, 0,
                             10_000)
        learner.iterate()  # warm-up
        agent_steps = learner.agent_steps_per_iteration

        def learn(iterations: int) -> None:
            for _ in range(iterations):
                learner.iterate()

        def core_under_et_cs(iterations: int) -> None:
            for i in range(iterations):
                policy = EventTriggeredCarrierSense(0.75, 0.0)
                core = ConsensusCore(config, bench.copies)
                obs = core.reset(seed=i)
                policy.reset(config, bench.copies, i)
                for _ in range(bench.steps):
                    core.step(policy.act(obs))
                    obs = core.observe()

        subject, core = compare(Workload("batched PPO (rollout + update)", agent_steps, learn),
                                Workload("same core and copies, ET-CS deciding", agent_steps, core_under_et_cs),
                                "agent-steps/s", settings, repeats=3 if not settings.quick else 1)
    finally:
        torch.set_num_threads(threads)
    shape = f"N={bench.n_agents}, {bench.copies} copies x {bench.steps} steps"
    figure = Figure(f"batched PPO vs the core ({shape})", subject, core)
    assert figure.ratio is not None
    figure.goal = Goal("ratio_at_least", GOAL_CORE, figure.ratio >= GOAL_CORE)
    section.figures.append(figure)
    if module_available("stable_baselines3"):
        sb3 = _sb3_workload(config, bench, settings)
        torch.set_num_threads(1)
        try:
            subject2, sb3_timing = compare(Workload("batched PPO (rollout + update)", agent_steps, learn), sb3,
                                           "agent-steps/s", settings, repeats=3 if not settings.quick else 1)
        finally:
            torch.set_num_threads(threads)
        assert sb3_timing is not None
        versus = Figure(f"batched PPO vs SB3 PPO (N={bench.n_agents}, {bench.ppo_copies} copies for SB3)", subject2,
                        sb3_timing)
        assert versus.ratio is not None
        versus.goal = Goal("ratio_at_least", GOAL_SB3, versus.ratio >= GOAL_SB3)
        section.figures.append(versus)
    return section


def _sb3_workload(config: object, bench: LearnerBenchConfig, settings: Settings) -> Workload:
    """SB3 PPO on ConsensusVecEnv with training.train's --algo sb3_ppo defaults: one rollout and update per
    iteration (timed alternately with the learner, so that both see the same load on the machine)."""
    from stable_baselines3 import PPO

    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(bench.ppo_copies if not settings.quick else 4, **config_kwargs(config))  # type: ignore[arg-type]
    n_steps = 64 if not settings.quick else 8
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=2048 if not settings.quick else 64, n_epochs=4,
                device="cpu", seed=0, verbose=0)
    rollout = n_steps * env.num_envs
    model.learn(rollout)  # warm-up

    def learn(iterations: int) -> None:
        for _ in range(iterations):
            model.learn(rollout, reset_num_timesteps=False)

    return Workload("SB3 PPO on ConsensusVecEnv (rollout + update)", rollout, learn)
